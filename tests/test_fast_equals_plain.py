"""Fast equals plain: every fast execution plan gives the plain update's values and gradients
(`mqncqr.fast`). First the whole update under the `cpu` plan against the `plain` one, for
each critic option, penalty and risk measure; then each fast piece against the plain
expression it replaces (`fast.mqn_cqr`), in blocks of a tiny batch (the block rules' row
minimums lowered to 1 for it). The reads themselves: tests/test_networks.py."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_mqn_cqr_update import (
    ACT_DIM,
    BATCH,
    OBS_DIM,
    RELEASED,
    _batch,
    _config,
    _initial_state,
    _leaves,
)

from mqncqr.algos import mqn_cqr
from mqncqr.algos.mqn_cqr import Batch
from mqncqr.fast import CPU, PLAIN, ExecutionPlan, reads
from mqncqr.fast import mqn_cqr as fast_mqn_cqr
from mqncqr.losses import conservative_term, cql_gap, quantile_huber_loss
from mqncqr.risk import estimate_risk


def _plan(**fields) -> ExecutionPlan:
    """The `cpu` plan with some of its fields changed."""
    return dataclasses.replace(CPU, name="test", **fields)


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of the tiny batch: the block rules' minimums (rows, activations) lowered to 1."""
    monkeypatch.setattr(reads, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(reads, "BLOCK_MIN_ELEMENTS", 1)


# every critic option, penalty and risk measure at least once; each case compiles the update
# twice (about 10 s on one core)
UPDATE_CASES = {
    "default": dict(),
    "released": dict(RELEASED),
    "released-paper": dict(RELEASED, penalty="paper"),
    "median-count-location-wang": dict(anchor="median", gap_weight="count",
                                       penalty="location", risk="wang:-0.75"),
    "width-paper-cvar-uniform": dict(penalty="paper", risk="cvar:0.1",
                                     fraction_scheme="uniform"),
    "iqn-cpw-per-state": dict(critic="iqn", risk="cpw:0.71", penalty_fraction_per_state=True),
    "iqn-paper-pow": dict(critic="iqn", penalty="paper", risk="pow:-0.5"),
    "none-fixed-target-policy": dict(penalty="none", fraction_scheme="fixed",
                                     target_policy=True, n_target_quantiles=12),
}


@pytest.mark.parametrize("name", list(UPDATE_CASES))
def test_the_cpu_plan_gives_the_plain_update(name, small_blocks):
    """One update under `cpu` (every shortcut on, the tiny batch in 4 blocks) and under
    `plain`: the same metrics and the same new parameters (to float rounding: Adam's first
    step divides by the gradient's own size, so a gradient that is ~0 may flip a step of one
    learning rate; the gradients themselves: the tests below)."""
    config = _config(**UPDATE_CASES[name])
    state = _initial_state(config.critic)
    batch, key = _batch(7), jax.random.PRNGKey(8)
    plans = (PLAIN, _plan(critic_batch_blocks=4, penalty_batch_blocks=4))
    updates = [functools.partial(mqn_cqr.update, config, plan=plan) for plan in plans]
    # the fast plan does run its blocks (a scan over them), the plain one reads whole
    plain_scans, fast_scans = (str(jax.make_jaxpr(u)(state, batch, key)).count(" scan[")
                               for u in updates)
    assert fast_scans > plain_scans
    (s_plain, m_plain), (s_fast, m_fast) = [jax.jit(u)(state, batch, key) for u in updates]
    for metric, value in m_plain.items():
        assert float(m_fast[metric]) == pytest.approx(float(value), rel=1e-5, abs=1e-5), metric
    for params in ("critic_params", "actor_params", "target_critic_params"):
        lr = config.critic_lr if params != "actor_params" else config.actor_lr
        for a, b in zip(_leaves(getattr(s_plain, params)), _leaves(getattr(s_fast, params)),
                        strict=True):
            np.testing.assert_allclose(b, a, atol=3 * lr)


def test_auto_is_the_cpu_plan_on_a_cpu_and_plain_is_plain():
    from mqncqr.fast import execution_plan

    assert jax.default_backend() == "cpu"  # the suite runs on CPUs
    assert execution_plan("auto") == CPU and not CPU.plain
    assert execution_plan("plain").plain and PLAIN.plain
    assert execution_plan("cpu-bf16").matmul_dtype == "bfloat16"
    with pytest.raises(ValueError, match="execution"):
        execution_plan("gpu-fast")


def _prediction_problem(config, seed=21):
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    obs, act = f32(rng.standard_normal((BATCH, OBS_DIM))), f32(rng.uniform(-1, 1, (BATCH, ACT_DIM)))
    pred = mqn_cqr.sample_fractions(config.fraction_scheme, jax.random.PRNGKey(seed), BATCH,
                                    config.n_quantiles)
    targ = mqn_cqr.sample_fractions(config.fraction_scheme, jax.random.PRNGKey(seed + 1), BATCH,
                                    config.n_target_quantiles)
    target = f32(rng.standard_normal((BATCH, config.n_target_quantiles)))
    return obs, act, pred, targ, target


@pytest.mark.parametrize("overrides", [dict(), RELEASED])
def test_prediction_terms_in_blocks_equal_the_plain_loss(overrides, small_blocks):
    """`prediction_terms` (whole batch, and 4 blocks with the gradient computed block by
    block) against the loss written out directly: sum_k quantile_huber_loss(Z_k) - w sum_k
    mean(Z_k); the same value, qr, data terms and gradient of a nonlinear function of it."""
    state = _initial_state("mqn")
    weight = jnp.asarray(0.7)

    def reference(config, params):
        obs, act, pred, targ, target = _prediction_problem(config)
        z = config.critic_net.quantiles(params, obs, act, pred)  # [E, B, N]
        qr = jnp.stack([quantile_huber_loss(z[e], pred.tau, target, targ.weights, config.kappa)
                        for e in range(2)])
        data = jnp.mean(z, axis=(1, 2))
        return jnp.sum(qr) - weight * jnp.sum(data), qr, data

    def terms(config, params, plan=CPU):
        obs, act, pred, targ, target = _prediction_problem(config)
        return fast_mqn_cqr.prediction_terms(config, plan, config.critic_net, params, obs,
                                             act, pred, target, targ.weights, weight)[:3]

    def run(fn, config):
        def f(params):
            value, qr, data = fn(config, params)
            return jnp.sin(value), (value, qr, data)
        (_, aux), grads = jax.jit(jax.value_and_grad(f, has_aux=True))(state.critic_params)
        return [np.asarray(x) for x in aux], _leaves(grads)

    config = _config(**overrides)
    aux_ref, g_ref = run(reference, config)
    for blocks in (1, 4):
        assert reads.block_count(BATCH, config.n_quantiles, blocks,
                                 width=config.hidden) == blocks
        aux, g = run(functools.partial(terms, plan=_plan(critic_batch_blocks=blocks)), config)
        for a, b in zip(aux_ref, aux, strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
        for a, b in zip(g_ref, g, strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("overrides", [
    dict(), dict(RELEASED, lagrange_threshold=-1.0), dict(RELEASED, penalty="paper"),
    dict(RELEASED, penalty="paper", lagrange_lr=1e-4),  # (a field aside: its own case)
    dict(n_target_quantiles=12, fraction_scheme="fixed", penalty="none"),
    dict(critic="iqn", n_target_quantiles=12)])
def test_critic_loss_equals_the_loss_written_out(overrides, small_blocks):
    """`mqn_cqr.critic_loss` under the plain plan and `fast.mqn_cqr.critic_loss` (the
    prediction and the penalty read in blocks or not, the `paper` penalty in the prediction's
    pass or alone) against sum_k quantile_huber_loss(Z_k) + conservative_term(cql_gap(...))
    (or w sum_k mean Z_k of the `paper` penalty) on the whole set written out here,
    differentiated straight through: the same loss, qr, gaps and critic gradient."""
    state = _initial_state(overrides.get("critic", "mqn"))
    whole = _config(**overrides)
    obs, act, pred, targ, target = _prediction_problem(whole)
    rng = np.random.default_rng(8)
    ood_action = jnp.asarray(rng.uniform(-1, 1, (BATCH, 6, ACT_DIM)), jnp.float32)
    ood_logq = jnp.asarray(rng.normal(size=(BATCH, 6)), jnp.float32)
    fractions, index = mqn_cqr.penalty_fraction(whole, jax.random.PRNGKey(2), pred, (BATCH, 6))
    batch = Batch(obs=obs, actions=act, rewards=None, next_obs=None, dones=None)
    log_alpha_prime = jnp.asarray(0.4)

    def reference(params):
        z = whole.critic_net.quantiles(params, obs, act, pred)  # [E, B, N]
        z_ood = whole.critic_net.quantiles(params, obs[:, None, :], ood_action,
                                           fractions)[..., index]  # [E, B, M]
        qr = [quantile_huber_loss(z[e], pred.tau, target, targ.weights) for e in range(2)]
        if whole.penalty == "cql":
            gaps = jnp.stack([cql_gap(z_ood[e], ood_logq, z[e]) for e in range(2)])
            penalty = conservative_term(gaps, log_alpha_prime, whole.min_z_weight,
                                        whole.lagrange_threshold)
        elif whole.penalty == "none":
            gaps, penalty = jnp.zeros(2), 0.0
        else:
            gaps = jnp.mean(z_ood, axis=(1, 2))
            penalty = whole.min_z_weight * jnp.sum(gaps)
        return sum(qr) + penalty, (sum(qr) / 2, gaps)

    def run(fn):
        return jax.jit(jax.value_and_grad(fn, has_aux=True))(state.critic_params)

    (loss_ref, (qr_ref, gaps_ref)), g_ref = run(reference)
    plans = [PLAIN] + [_plan(critic_batch_blocks=b, penalty_batch_blocks=b) for b in (1, 4)]
    plans += [_plan(penalty_in_prediction=False, critic_batch_blocks=4, penalty_batch_blocks=4)]
    for plan in plans:
        (loss, (qr, gaps)), g = run(lambda p, plan=plan: mqn_cqr.critic_loss(
            p, whole, plan, batch, pred, target, targ.weights,
            (ood_action, ood_logq, fractions, index), log_alpha_prime))
        np.testing.assert_allclose(loss, loss_ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(qr, qr_ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(gaps, gaps_ref, rtol=1e-5, atol=1e-5)
        for a, b in zip(_leaves(g_ref), _leaves(g), strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("overrides", [dict(risk="wang:-0.75"), RELEASED])
def test_actor_risk_sum_in_blocks_equals_estimate_risk(overrides, small_blocks):
    """`mqn_cqr.actor_risk` under the plain plan and the fast ones (whole batch, and 4 blocks
    with its action gradient computed block by block; reading the whole set, and for a
    low-tail risk only the window its weights need)
    against sum_s min_k sum_j weights_j Z_k(s, a, tau_j) of the whole set: the same value and
    action gradient."""
    state = _initial_state("mqn")
    rng = np.random.default_rng(4)
    obs = jnp.asarray(rng.standard_normal((BATCH, OBS_DIM)), jnp.float32)
    action = jnp.asarray(rng.uniform(-1, 1, (BATCH, ACT_DIM)), jnp.float32)
    key = jax.random.PRNGKey(9)

    def per_state(config, action):  # [B]
        risk = mqn_cqr.RiskMeasure.parse(config.risk)
        values = estimate_risk(config.critic_net, state.critic_params, obs, action, risk, key,
                               config.n_risk_quantiles, config.fraction_scheme,
                               config.released_cvar_clip)  # [E, B]
        return jnp.min(values, axis=0)

    def reference(config, action):  # the whole set: sum_k weights_k Z(s, a, tau_k)
        risk = mqn_cqr.RiskMeasure.parse(config.risk)
        fractions, weights = mqn_cqr.risk_fractions(
            config.critic_net, risk, key, BATCH, config.n_risk_quantiles,
            config.fraction_scheme, config.released_cvar_clip)
        z = config.critic_net.quantiles(state.critic_params, obs, action, fractions)
        return jnp.sum(jnp.min(jnp.sum(z * weights, axis=-1), axis=0))

    def under(plan, config, action):
        risk = mqn_cqr.RiskMeasure.parse(config.risk)
        fractions, weights = mqn_cqr.risk_fractions(
            config.critic_net, risk, key, BATCH, config.n_risk_quantiles,
            config.fraction_scheme, config.released_cvar_clip)
        return BATCH * mqn_cqr.actor_risk(config, plan, config.critic_net, state.critic_params,
                                          obs, action, fractions, weights)

    def run(fn, config):
        return jax.jit(jax.value_and_grad(lambda a: jnp.sin(fn(config, a))))(action)

    v_ref, g_ref = run(reference, _config(**overrides))
    # the sum of B values can nearly cancel: its rounding scales with the values, not the sum
    scale = float(jnp.sum(jnp.abs(per_state(_config(**overrides), action))))
    plans = [PLAIN] + [_plan(critic_batch_blocks=b, actor_window=w) for b in (1, 4)
                       for w in (False, True)]
    for plan in plans:
        v, g = run(functools.partial(under, plan), _config(**overrides))
        np.testing.assert_allclose(v, v_ref, rtol=1e-5, atol=1e-6 * max(1.0, scale))
        np.testing.assert_allclose(g, g_ref, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("overrides,log_alpha_prime", [
    (dict(), 0.3), (dict(), 20.0), (dict(lagrange_threshold=-1.0), 0.3),
    (dict(penalty="paper"), 0.3), (dict(penalty="none"), 0.3)])
def test_gap_weight_in_loss_is_the_slope_of_the_conservative_term(overrides, log_alpha_prime):
    """`fast.mqn_cqr.critic_loss` differentiates the cql gaps' data term with this weight: the
    conservative term must be linear in each gap with that slope (finite differences at
    random gaps), w alpha' (alpha' clipped at 1e6) or w; 0 where the gaps have no data term."""
    config = _config(**overrides)
    weight = float(fast_mqn_cqr.gap_weight_in_loss(config, jnp.asarray(log_alpha_prime)))
    if config.penalty != "cql":
        assert weight == 0.0
        return
    alpha_prime = min(math.exp(log_alpha_prime), 1e6) if config.lagrange_threshold > 0 else 1.0
    assert weight == pytest.approx(config.min_z_weight * alpha_prime, rel=1e-6)
    rng = np.random.default_rng(int(log_alpha_prime * 10))
    term = lambda g: float(conservative_term(  # noqa: E731
        jnp.asarray(g, jnp.float32), jnp.asarray(log_alpha_prime), config.min_z_weight,
        config.lagrange_threshold))
    for _ in range(3):
        gaps, step = rng.normal(size=2), rng.normal(size=2)
        change = term(gaps + step) - term(gaps)
        assert change == pytest.approx(weight * step.sum(), rel=1e-4)


def _penalty_reading(config, plan, state, obs, ood):
    """Values and critic gradients of the penalty's Z under `config` and `plan`."""
    pred = mqn_cqr.sample_fractions(config.fraction_scheme, jax.random.PRNGKey(0), BATCH,
                                    config.n_quantiles)
    fractions, index = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(1), pred,
                                                ood.shape[:2])

    def total(params):
        z = fast_mqn_cqr.penalty_values(config, plan, config.critic_net, params, obs, ood,
                                        fractions, index)
        return jnp.sum(jnp.sin(z)), z

    (_, z), grads = jax.jit(jax.value_and_grad(total, has_aux=True))(state.critic_params)
    return np.asarray(z), _leaves(grads)


@pytest.mark.parametrize("overrides", [dict(), RELEASED, dict(RELEASED, anchor="median"),
                                       dict(RELEASED, penalty="paper")])
def test_penalty_by_fraction_equals_the_whole_set(overrides, small_blocks):
    """The by-fraction penalty (the default) against the whole set at once, in several
    blocks of the batch: same values, same gradients."""
    state = _initial_state("mqn")
    rng = np.random.default_rng(12)
    obs = jnp.asarray(rng.standard_normal((BATCH, OBS_DIM)), jnp.float32)
    ood = jnp.asarray(rng.uniform(-1, 1, (BATCH, 6, ACT_DIM)), jnp.float32)
    config = _config(**overrides)
    z_ref, g_ref = _penalty_reading(config, PLAIN, state, obs, ood)
    assert reads.block_count(BATCH, 6, 4) == 4
    z, g = _penalty_reading(config, _plan(penalty_batch_blocks=4), state, obs, ood)
    np.testing.assert_allclose(z, z_ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(g_ref, g, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


def _penalty_gaps(config, plan, state, obs, ood, log_q):
    """The gaps under `config` and `plan` (plain: `mqn_cqr.penalty_gaps`; else the sampled
    actions' term `fast.mqn_cqr.penalty_ood_terms` minus the data term), and the critic
    gradients of a nonlinear function of them (so that each critic's cotangent differs)."""
    pred = mqn_cqr.sample_fractions(config.fraction_scheme, jax.random.PRNGKey(0), BATCH,
                                    config.n_quantiles)
    fractions, index = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(1), pred,
                                                ood.shape[:2])
    acts = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (BATCH, ACT_DIM)), jnp.float32)

    def total(params):
        z_data = config.critic_net.quantiles(params, obs, acts, pred)  # [E, B, N]
        if plan.plain:
            batch = Batch(obs=obs, actions=acts, rewards=None, next_obs=None, dones=None)
            gaps = mqn_cqr.penalty_gaps(config, config.critic_net, params, batch, z_data,
                                        (ood, log_q, fractions, index))
        else:
            gaps = fast_mqn_cqr.penalty_ood_terms(config, plan, config.critic_net, params, obs,
                                                  ood, log_q, fractions, index)
            if config.penalty == "cql":
                gaps = gaps - jnp.mean(z_data, axis=(1, 2))
        return jnp.sum(jnp.sin(gaps) * jnp.arange(1.0, 3.0)), (gaps, z_data)

    (_, aux), grads = jax.jit(jax.value_and_grad(total, has_aux=True))(state.critic_params)
    return aux + (fractions, index), _leaves(grads)


@pytest.mark.parametrize("overrides", [dict(), RELEASED, dict(RELEASED, anchor="median"),
                                       dict(RELEASED, penalty="paper"), dict(penalty="paper")])
def test_penalty_gaps_by_fraction_equal_the_whole_set(overrides, small_blocks):
    """The by-fraction gaps (their gradient computed with them, block by block) against the
    whole set at once and against `losses.cql_gap` / the plain mean: same gaps, same
    gradients."""
    state = _initial_state("mqn")
    rng = np.random.default_rng(13)
    obs = jnp.asarray(rng.standard_normal((BATCH, OBS_DIM)), jnp.float32)
    ood = jnp.asarray(rng.uniform(-1, 1, (BATCH, 6, ACT_DIM)), jnp.float32)
    log_q = jnp.asarray(rng.normal(size=(BATCH, 6)), jnp.float32)
    whole = _config(**overrides)
    (gaps_ref, z_data, fractions, index), g_ref = _penalty_gaps(whole, PLAIN, state, obs, ood,
                                                                log_q)
    z_ood = whole.critic_net.quantiles(state.critic_params, obs[:, None, :], ood,
                                       fractions)[..., index]  # [E, B, M]
    if whole.penalty == "cql":
        direct = [float(cql_gap(z_ood[e], log_q, z_data[e])) for e in range(2)]
    else:
        direct = np.asarray(z_ood).mean(axis=(1, 2))
    np.testing.assert_allclose(gaps_ref, direct, rtol=1e-5, atol=1e-5)
    (gaps, *_), g = _penalty_gaps(whole, _plan(penalty_batch_blocks=4), state, obs, ood, log_q)
    np.testing.assert_allclose(gaps, gaps_ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(g_ref, g, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("window, anchor", [(True, "bottom"), (True, "median"),
                                           (False, "bottom")])
def test_paper_penalty_in_prediction_equals_the_penalty_alone(small_blocks, window, anchor):
    """`penalty_in_prediction` (the `paper` penalty's policy action read beside the dataset
    action in the prediction's blocks, at the whole set or through the window its index
    needs, `penalty_window`) against the penalty read on its own (by fraction): the same
    loss, gaps and critic gradient at indices across the set, and under a `vmap` over two
    indices each lane equals itself alone, the window's switch still one branch (a `cond`,
    not a select of every branch). (The bottom anchor makes the window and the loop's
    visited range grow with the index; the median one puts the window's start inside.)"""
    state = _initial_state("mqn")
    config = _config(**dict(RELEASED, penalty="paper", n_quantiles=20, anchor=anchor))
    fused, alone = (_plan(critic_batch_blocks=4, penalty_window=window,
                          penalty_in_prediction=flag) for flag in (True, False))
    assert fast_mqn_cqr.penalty_in_prediction(config, fused)
    assert not fast_mqn_cqr.penalty_in_prediction(config, alone)
    obs, act, pred, targ, target = _prediction_problem(config)
    ood_action = jnp.asarray(np.random.default_rng(5).uniform(-1, 1, (BATCH, 1, ACT_DIM)),
                             jnp.float32)
    fractions, _ = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(2), pred, (BATCH, 1))
    batch = Batch(obs=obs, actions=act, rewards=None, next_obs=None, dones=None)

    def loss_and_grad(plan):
        def loss(params, index):
            return fast_mqn_cqr.critic_loss(params, config, plan, batch, pred, target,
                                            targ.weights, (ood_action, jnp.zeros((BATCH, 1)),
                                                           fractions, index), jnp.asarray(0.0))
        return jax.jit(jax.value_and_grad(loss, has_aux=True))

    run_fused, run_alone = loss_and_grad(fused), loss_and_grad(alone)
    # the shared pass in 2 x 4 blocks of states (a scan); critic_batch_blocks = 1: whole
    whole = dataclasses.replace(fused, critic_batch_blocks=1)
    for plan, blocked in ((fused, True), (whole, False)):
        jaxpr = str(jax.make_jaxpr(lambda p, plan=plan: fast_mqn_cqr.critic_loss(
            p, config, plan, batch, pred, target, targ.weights,
            (ood_action, jnp.zeros((BATCH, 1)), fractions, jnp.asarray(3)),
            jnp.asarray(0.0)))(state.critic_params))
        assert ("scan" in jaxpr) == blocked, plan.critic_batch_blocks
    lanes = jax.jit(jax.vmap(loss_and_grad(fused), in_axes=(None, 0)))
    lanes_jaxpr = str(jax.make_jaxpr(lanes)(state.critic_params, jnp.asarray([3, 19])))
    assert ("cond[" in lanes_jaxpr) == window
    indices = (0, 3, 7, 8, 15, 16, 19)
    results = {}
    for index in indices:
        (loss, (qr, gaps)), g = run_fused(state.critic_params, jnp.asarray(index))
        (loss_ref, (qr_ref, gaps_ref)), g_ref = run_alone(state.critic_params,
                                                          jnp.asarray(index))
        results[index] = (loss, gaps, g)
        np.testing.assert_allclose(loss, loss_ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(qr, qr_ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(gaps, gaps_ref, rtol=1e-5, atol=1e-5)
        for a, b in zip(_leaves(g_ref), _leaves(g), strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))
    (loss, (_, gaps)), g = lanes(state.critic_params, jnp.asarray([3, 19]))
    for lane, index in enumerate((3, 19)):
        loss_ref, gaps_ref, g_ref = results[index]
        np.testing.assert_allclose(loss[lane], loss_ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(gaps[lane], gaps_ref, rtol=1e-5, atol=1e-5)
        for a, b in zip(_leaves(g_ref), _leaves(jax.tree.map(lambda x, lane=lane: x[lane], g)),
                        strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@given(batch=st.integers(1, 300), actions=st.integers(1, 40), most=st.integers(1, 16),
       min_rows=st.integers(1, 2000), width=st.one_of(st.none(), st.integers(1, 1024)))
def test_block_count_is_the_largest_allowed_divisor(batch, actions, most, min_rows, width):
    blocks = reads.block_count(batch, actions, most, min_rows, width)
    allowed = [d for d in range(1, min(most, batch) + 1)
               if batch % d == 0 and (batch // d) * actions >= min_rows
               and (width is None or (batch // d) * actions * width >= reads.BLOCK_MIN_ELEMENTS)]
    assert blocks == (max(allowed) if allowed else 1)


def test_critic_blocks_split_hopper_sized_passes_but_not_pointmass_sized_ones():
    """The measured cases: hopper sizes (batch 256, N = 32, hidden 256) in 8 blocks; the
    quick start's PointMass (batch 128, N = 16, hidden 64) whole, where blocks were slower."""
    assert reads.block_count(256, 32, 8, width=256) == 8
    assert reads.block_count(128, 16, 8, width=64) == 1
