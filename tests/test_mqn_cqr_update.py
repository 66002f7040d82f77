"""One MQN-CQR update (eq. 12-21, docs/algorithm.md): init, soft targets, a jitted step on tiny
configs."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr import networks
from mqncqr.algos import mqn_cqr
from mqncqr.algos.common import soft_update
from mqncqr.algos.mqn_cqr import Batch, MQNCQRConfig
from mqncqr.losses import conservative_term, cql_gap, quantile_huber_loss
from mqncqr.risk import estimate_risk

OBS_DIM, ACT_DIM, BATCH = 3, 2, 16
TINY = dict(hidden=32, embed_dim=16, actor_hidden=32, n_quantiles=8, n_target_quantiles=8,
            n_risk_quantiles=8, batch_size=BATCH)
RELEASED = dict(anchor="bottom", gap_weight="count", nonneg="relu", risk="cvar:0.1",
                released_cvar_clip=True)

# Each configuration costs one XLA compilation of the whole update: about 10 s on one CPU core,
# far more than everything else here. The two configurations that matter most (the project's
# default and the released preset) run always; the others (each option at least once, then
# one option at a time) are marked `slow`.
CONFIGS = {
    "default": dict(),
    "released": RELEASED,
}
SLOW_CONFIGS = {
    "iqn_paper_target_policy": dict(critic="iqn", penalty="paper", target_policy=True),
    "no_lagrange_fixed_alpha_wang": dict(lagrange_threshold=-1.0, learn_alpha=False,
                                         risk="wang:-0.75", fraction_scheme="uniform"),
    "penalty_none": dict(penalty="none"),
    "critic_iqn": dict(critic="iqn"),
    "penalty_paper": dict(penalty="paper"),
    "penalty_location": dict(penalty="location"),
    "lagrange_off": dict(lagrange_threshold=-1.0),
    "fixed_alpha": dict(learn_alpha=False),
    "target_policy": dict(target_policy=True),
}


def _config(**overrides) -> MQNCQRConfig:
    return MQNCQRConfig(**{**TINY, **overrides})


@functools.cache
def _initial_state(critic: str):
    """init, jitted (eager initialisation compiles op by op, which is slower).

    The state depends on the configuration only through the critic kind and the sizes, which
    the tests below keep fixed; they check that with jax.eval_shape.
    """
    key = jax.random.key(0, impl="unsafe_rbg")  # cheap to compile; any key will do
    return jax.jit(mqn_cqr.init, static_argnums=(0, 1, 2))(_config(critic=critic), OBS_DIM,
                                                          ACT_DIM, key)


def _batch(seed) -> Batch:
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Batch(obs=f32(rng.standard_normal((BATCH, OBS_DIM))),
                 actions=f32(rng.uniform(-1, 1, (BATCH, ACT_DIM))),
                 rewards=f32(rng.standard_normal(BATCH)),
                 next_obs=f32(rng.standard_normal((BATCH, OBS_DIM))),
                 dones=f32(rng.uniform(size=BATCH) < 0.2))


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.mark.parametrize("critic", ["mqn", pytest.param("iqn", marks=pytest.mark.slow)])
def test_targets_start_as_exact_copies(critic):
    state = _initial_state(critic)
    for online, target in (("critic_params", "target_critic_params"),
                           ("actor_params", "target_actor_params")):
        a, b = getattr(state, online), getattr(state, target)
        assert jax.tree.structure(a) == jax.tree.structure(b)
        for x, y in zip(_leaves(a), _leaves(b), strict=True):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
    # twin critics: a leading ensemble axis of 2 with different members
    kernels = [x for x in _leaves(state.critic_params) if x.ndim == 3]
    assert kernels and all(k.shape[0] == 2 for k in kernels)
    assert any(not np.array_equal(k[0], k[1]) for k in kernels)
    assert int(state.step) == 0
    assert float(state.log_alpha) == pytest.approx(np.log(0.2))
    assert float(state.log_alpha_prime) == 0.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), rate=st.one_of(st.floats(0.0, 1.0),
                                                       st.sampled_from([0.0, 5e-3, 1.0])))
def test_soft_update_matches_numpy(seed, rate):
    rng = np.random.default_rng(seed)
    shapes = {"a": (3, 2), "b": {"c": (4,), "d": (2, 2, 2)}}
    make = lambda: jax.tree.map(lambda s: rng.standard_normal(s).astype(np.float32),  # noqa: E731
                                shapes, is_leaf=lambda x: isinstance(x, tuple))
    target, online = make(), make()
    got = soft_update(target, online, rate)
    for t, o, g in zip(_leaves(target), _leaves(online), _leaves(got), strict=True):
        np.testing.assert_allclose(g, (1.0 - rate) * t.astype(np.float64) + rate * o,
                                   rtol=1e-6, atol=1e-6)


def _run_twice(config: MQNCQRConfig):
    state = _initial_state(config.critic)
    expected = jax.eval_shape(functools.partial(mqn_cqr.init, config, OBS_DIM, ACT_DIM),
                              jax.random.PRNGKey(0))
    assert jax.tree.structure(expected) == jax.tree.structure(state)
    traces = []

    def step(state, batch, key):
        traces.append(1)  # runs only while tracing
        return mqn_cqr.update(config, state, batch, key)

    jitted = jax.jit(step)
    first, metrics1 = jitted(state, _batch(1), jax.random.PRNGKey(1))
    second, metrics2 = jitted(first, _batch(2), jax.random.PRNGKey(2))
    assert len(traces) == 1, "the second update retraced"
    assert jitted._cache_size() == 1, "the second update recompiled"
    return state, first, second, metrics1, metrics2


def _check_update(config: MQNCQRConfig):
    state, first, second, metrics1, metrics2 = _run_twice(config)
    for metrics in (metrics1, metrics2):
        assert metrics, "no metrics"
        for name, value in metrics.items():
            assert np.all(np.isfinite(np.asarray(value))), name
    assert int(first.step) == 1 and int(second.step) == 2
    # the critics and the actor moved
    assert any(not np.array_equal(a, b) for a, b in
               zip(_leaves(state.critic_params), _leaves(first.critic_params), strict=True))
    assert any(not np.array_equal(a, b) for a, b in
               zip(_leaves(state.actor_params), _leaves(first.actor_params), strict=True))
    # target critics: (1 - r) old target + r new online
    r = config.target_update_rate
    for old_t, new_o, new_t in zip(_leaves(state.target_critic_params),
                                   _leaves(first.critic_params),
                                   _leaves(first.target_critic_params), strict=True):
        np.testing.assert_allclose(new_t, (1 - r) * old_t.astype(np.float64) + r * new_o,
                                   rtol=1e-5, atol=1e-6)
    # target policy: soft-updated only when it is used
    for old_t, new_o, new_t in zip(_leaves(state.target_actor_params),
                                   _leaves(first.actor_params),
                                   _leaves(first.target_actor_params), strict=True):
        ref = (1 - r) * old_t.astype(np.float64) + r * new_o if config.target_policy else old_t
        np.testing.assert_allclose(new_t, ref, rtol=1e-5, atol=1e-6)
    # entropy temperature: fixed, or one Adam step against the entropy surplus
    if config.learn_alpha:
        change = float(first.log_alpha) - float(state.log_alpha)
        surplus = -float(metrics1["entropy"]) + (-ACT_DIM)  # mean log pi + target entropy
        assert change != 0 and np.sign(change) == np.sign(surplus)
    else:
        assert float(first.log_alpha) == float(state.log_alpha)
        assert float(metrics1["alpha"]) == pytest.approx(config.alpha)
    # Lagrange multiplier: one Adam step in the direction of w * gap - threshold
    lagrange = config.penalty in ("cql", "location") and config.lagrange_threshold > 0
    change = float(first.log_alpha_prime) - float(state.log_alpha_prime)
    if lagrange:
        excess = config.min_z_weight * float(metrics1["cql_gap"]) - config.lagrange_threshold
        assert change != 0 and np.sign(change) == np.sign(excess)
        assert float(metrics1["alpha_prime"]) == pytest.approx(np.exp(float(first.log_alpha_prime)))
    else:
        assert change == 0.0
    if config.penalty == "none":
        assert float(metrics1["cql_gap"]) == 0.0
    if config.critic == "mqn":
        assert float(metrics1["crossing_ratio"]) == 0.0
        assert float(metrics2["crossing_ratio"]) == 0.0
    assert float(metrics1["z_low"]) <= float(metrics1["z_mean"]) <= float(metrics1["z_high"]) \
        or config.critic == "iqn"


@pytest.mark.parametrize("name", list(CONFIGS))
def test_update_runs_jitted_without_recompiling(name):
    _check_update(_config(**CONFIGS[name]))


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SLOW_CONFIGS))
def test_update_single_option_configs(name):
    _check_update(_config(**SLOW_CONFIGS[name]))


@pytest.mark.parametrize("field,value", [
    ("critic", "qrdqn"), ("anchor", "top"), ("gap_weight", "area"), ("nonneg", "abs"),
    ("fraction_scheme", "sobol"), ("penalty", "cql2"), ("risk", "cvar:0"), ("hidden", 0),
    ("gamma", 1.5), ("target_update_rate", 0.0), ("critic_lr", 0.0), ("matmul_dtype", "fp8"),
])
def test_config_validation(field, value):
    with pytest.raises(ValueError):
        dataclasses.replace(_config(), **{field: value}).validate()
    _config().validate()


@pytest.mark.parametrize("backup_entropy", [False, True])
def test_backup_entropy_controls_the_soft_bonus_in_the_target(backup_entropy):
    """Off, the TD target does not depend on the temperature; on, it does (eq. 18)."""
    config = _config(penalty="none", diagnostics_batch=0, backup_entropy=backup_entropy)
    update = jax.jit(functools.partial(mqn_cqr.update, config))
    state = _initial_state("mqn")
    batch, key = _batch(3), jax.random.PRNGKey(4)
    targets = [float(update(state.replace(log_alpha=jnp.float32(np.log(a))), batch, key)[1]
                     ["target_mean"]) for a in (1e-3, 10.0)]
    if backup_entropy:
        assert abs(targets[0] - targets[1]) > 1e-3
    else:
        assert targets[0] == targets[1]


def test_bf16_matmuls_keep_one_update_close_to_fp32():
    """Same state, batch and key: losses within 1% and the parameter step nearly the same."""
    batch, key = _batch(5), jax.random.PRNGKey(6)
    state = _initial_state("mqn")
    results = {}
    for dtype in ("float32", "bfloat16"):
        config = _config(matmul_dtype=dtype)
        results[dtype] = jax.jit(functools.partial(mqn_cqr.update, config))(state, batch, key)
    (s32, m32), (s16, m16) = results["float32"], results["bfloat16"]
    for name in ("critic_loss", "qr_loss", "actor_loss", "target_mean"):
        assert float(m16[name]) == pytest.approx(float(m32[name]), rel=1e-2, abs=1e-3), name
    assert float(m16["crossing_ratio"]) == 0.0  # monotone by construction in any precision
    step32 = np.concatenate([(b - a).ravel() for a, b in zip(
        _leaves(state.critic_params), _leaves(s32.critic_params), strict=True)])
    step16 = np.concatenate([(b - a).ravel() for a, b in zip(
        _leaves(state.critic_params), _leaves(s16.critic_params), strict=True)])
    cosine = step32 @ step16 / np.linalg.norm(step32) / np.linalg.norm(step16)
    assert cosine > 0.9, cosine
    for leaf in _leaves(s16.critic_params):
        assert leaf.dtype == np.float32


def test_critic_read_in_blocks_of_the_batch_gives_the_same_update(monkeypatch):
    """critic_batch_blocks (the prediction's loss and the actor's risk with their gradients
    block by block, the TD target read in blocks) against the whole batch at once: same
    losses, same step (to Adam's sign-like first step, the parameters agree to a few learning
    rates only where a gradient is ~0; the gradients themselves: the tests below)."""
    monkeypatch.setattr(networks, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(networks, "BLOCK_MIN_ELEMENTS", 1)
    batch, key = _batch(7), jax.random.PRNGKey(8)
    state = _initial_state("mqn")
    updates = [jax.jit(functools.partial(mqn_cqr.update, _config(**RELEASED,
                                                                 critic_batch_blocks=b)))
               .lower(state, batch, key) for b in (1, 4)]
    hlo = [u.as_text(debug_info=True) for u in updates]
    assert "checkpoint" in hlo[1] and "checkpoint" not in hlo[0]  # the TD target's blocks
    for scope in ("prediction", "actor_risk"):  # block_sum's scan over the blocks of states
        assert f"jvp({scope})/while" in hlo[1] and f"jvp({scope})/while" not in hlo[0], scope
    (s1, m1), (s4, m4) = [u.compile()(state, batch, key) for u in updates]
    for name in ("critic_loss", "qr_loss", "cql_gap", "actor_loss", "target_mean"):
        assert float(m4[name]) == pytest.approx(float(m1[name]), rel=1e-5, abs=1e-5), name
    lr = _config().critic_lr
    for a, b in zip(_leaves(s1.critic_params), _leaves(s4.critic_params), strict=True):
        np.testing.assert_allclose(b, a, atol=3 * lr)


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
def test_prediction_terms_in_blocks_equal_the_plain_loss(overrides, monkeypatch):
    """`prediction_terms` (whole batch, and 4 blocks with the gradient computed block by
    block) against the loss written out directly: sum_k quantile_huber_loss(Z_k) - w sum_k
    mean(Z_k); the same value, qr, data terms and gradient of a nonlinear function of it."""
    state = _initial_state("mqn")
    monkeypatch.setattr(networks, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(networks, "BLOCK_MIN_ELEMENTS", 1)
    weight = jnp.asarray(0.7)

    def reference(config, params):
        obs, act, pred, targ, target = _prediction_problem(config)
        z = config.critic_net.quantiles(params, obs, act, pred)  # [E, B, N]
        qr = jnp.stack([quantile_huber_loss(z[e], pred.tau, target, targ.weights, config.kappa)
                        for e in range(2)])
        data = jnp.mean(z, axis=(1, 2))
        return jnp.sum(qr) - weight * jnp.sum(data), qr, data

    def terms(config, params):
        obs, act, pred, targ, target = _prediction_problem(config)
        return mqn_cqr.prediction_terms(config, config.critic_net, params, obs, act, pred,
                                        target, targ.weights, weight)[:3]

    def run(fn, config):
        def f(params):
            value, qr, data = fn(config, params)
            return jnp.sin(value), (value, qr, data)
        (_, aux), grads = jax.jit(jax.value_and_grad(f, has_aux=True))(state.critic_params)
        return [np.asarray(x) for x in aux], _leaves(grads)

    aux_ref, g_ref = run(reference, _config(**overrides))
    for blocks in (1, 4):
        config = _config(**overrides, critic_batch_blocks=blocks)
        assert networks.block_count(BATCH, config.n_quantiles, blocks,
                                    width=config.hidden) == blocks
        aux, g = run(terms, config)
        for a, b in zip(aux_ref, aux, strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
        for a, b in zip(g_ref, g, strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("overrides", [
    dict(), dict(RELEASED, lagrange_threshold=-1.0), dict(RELEASED, penalty="paper"),
    dict(RELEASED, penalty="paper", penalty_in_prediction=False),
    dict(n_target_quantiles=12, fraction_scheme="fixed", penalty="none"),
    dict(critic="iqn", n_target_quantiles=12)])
def test_critic_loss_equals_the_loss_written_out(overrides, monkeypatch):
    """`critic_loss_of` (the prediction and the penalty read in blocks or not) against
    sum_k quantile_huber_loss(Z_k) + conservative_term(cql_gap(...)) (or w sum_k mean Z_k of
    the `paper` penalty) on the whole set, differentiated straight through: the same loss,
    qr, gaps and critic gradient."""
    state = _initial_state(overrides.get("critic", "mqn"))
    monkeypatch.setattr(networks, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(networks, "BLOCK_MIN_ELEMENTS", 1)
    whole = _config(**overrides, penalty_by_fraction=False)
    obs, act, pred, targ, target = _prediction_problem(whole)
    rng = np.random.default_rng(8)
    ood_action = jnp.asarray(rng.uniform(-1, 1, (BATCH, 6, ACT_DIM)), jnp.float32)
    ood_logq = jnp.asarray(rng.normal(size=(BATCH, 6)), jnp.float32)
    fractions, index = mqn_cqr.penalty_fraction(whole, jax.random.PRNGKey(2), pred, (BATCH, 6))
    batch = Batch(obs=obs, actions=act, rewards=None, next_obs=None, dones=None)
    log_alpha_prime = jnp.asarray(0.4)

    def reference(params):
        z = whole.critic_net.quantiles(params, obs, act, pred)  # [E, B, N]
        z_ood = mqn_cqr.penalty_values(whole, whole.critic_net, params, obs, ood_action,
                                       fractions, index)  # [E, B, M]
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
    for blocks in (1, 4):
        config = _config(**overrides, critic_batch_blocks=blocks, penalty_batch_blocks=blocks)
        (loss, (qr, gaps)), g = run(lambda p, config=config: mqn_cqr.critic_loss_of(
            p, config, batch, pred, target, targ.weights,
            (ood_action, ood_logq, fractions, index), log_alpha_prime))
        np.testing.assert_allclose(loss, loss_ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(qr, qr_ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(gaps, gaps_ref, rtol=1e-5, atol=1e-5)
        for a, b in zip(_leaves(g_ref), _leaves(g), strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("overrides", [dict(risk="wang:-0.75"), RELEASED])
def test_actor_risk_sum_in_blocks_equals_estimate_risk(overrides, monkeypatch):
    """`actor_risk_sum` (whole batch, and 4 blocks with its action gradient computed block by
    block; reading the whole set, and for a low-tail risk only the window its weights need)
    against sum_s min_k sum_j weights_j Z_k(s, a, tau_j) of the whole set: the same value and
    action gradient."""
    state = _initial_state("mqn")
    monkeypatch.setattr(networks, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(networks, "BLOCK_MIN_ELEMENTS", 1)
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

    def blocked(config, action):
        risk = mqn_cqr.RiskMeasure.parse(config.risk)
        fractions, weights = mqn_cqr.risk_fractions(
            config.critic_net, risk, key, BATCH, config.n_risk_quantiles,
            config.fraction_scheme, config.released_cvar_clip)
        return mqn_cqr.actor_risk_sum(config, config.critic_net, state.critic_params, obs,
                                      action, fractions, weights)

    def run(fn, config):
        return jax.jit(jax.value_and_grad(lambda a: jnp.sin(fn(config, a))))(action)

    v_ref, g_ref = run(reference, _config(**overrides))
    # the sum of B values can nearly cancel: its rounding scales with the values, not the sum
    scale = float(jnp.sum(jnp.abs(per_state(_config(**overrides), action))))
    for blocks in (1, 4):
        v, g = run(blocked, _config(**overrides, critic_batch_blocks=blocks))
        np.testing.assert_allclose(v, v_ref, rtol=1e-5, atol=1e-6 * max(1.0, scale))
        np.testing.assert_allclose(g, g_ref, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("overrides,log_alpha_prime", [
    (dict(), 0.3), (dict(), 20.0), (dict(lagrange_threshold=-1.0), 0.3),
    (dict(penalty="paper"), 0.3), (dict(penalty="none"), 0.3)])
def test_gap_weight_in_loss_is_the_slope_of_the_conservative_term(overrides, log_alpha_prime):
    """`critic_loss_of` differentiates the cql gaps' data term with this weight: the
    conservative term must be linear in each gap with that slope (finite differences at
    random gaps), w alpha' (alpha' clipped at 1e6) or w; 0 where the gaps have no data term."""
    config = _config(**overrides)
    weight = float(mqn_cqr.gap_weight_in_loss(config, jnp.asarray(log_alpha_prime)))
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


def _penalty_reading(config, state, obs, ood):
    """Values and critic gradients of the penalty's Z under `config`."""
    pred = mqn_cqr.sample_fractions(config.fraction_scheme, jax.random.PRNGKey(0), BATCH,
                                    config.n_quantiles)
    fractions, index = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(1), pred,
                                                ood.shape[:2])

    def total(params):
        z = mqn_cqr.penalty_values(config, config.critic_net, params, obs, ood, fractions,
                                   index)
        return jnp.sum(jnp.sin(z)), z

    (_, z), grads = jax.jit(jax.value_and_grad(total, has_aux=True))(state.critic_params)
    return np.asarray(z), _leaves(grads)


@pytest.mark.parametrize("overrides", [dict(), RELEASED, dict(RELEASED, anchor="median"),
                                       dict(RELEASED, penalty="paper")])
def test_penalty_by_fraction_equals_the_whole_set(overrides, monkeypatch):
    """The by-fraction penalty (the default) against the whole set at once, in several
    blocks of the batch: same values, same gradients."""
    state = _initial_state("mqn")
    rng = np.random.default_rng(12)
    obs = jnp.asarray(rng.standard_normal((BATCH, OBS_DIM)), jnp.float32)
    ood = jnp.asarray(rng.uniform(-1, 1, (BATCH, 6, ACT_DIM)), jnp.float32)
    z_ref, g_ref = _penalty_reading(_config(**overrides, penalty_by_fraction=False), state,
                                    obs, ood)
    monkeypatch.setattr(networks, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(networks, "BLOCK_MIN_ELEMENTS", 1)
    config = _config(**overrides, penalty_batch_blocks=4)
    assert networks.block_count(BATCH, 6, 4) == 4
    z, g = _penalty_reading(config, state, obs, ood)
    np.testing.assert_allclose(z, z_ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(g_ref, g, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


def _penalty_gaps(config, state, obs, ood, log_q):
    """The gaps of `penalty_gaps` under `config`, and the critic gradients of a nonlinear
    function of them (so that each critic's cotangent differs)."""
    pred = mqn_cqr.sample_fractions(config.fraction_scheme, jax.random.PRNGKey(0), BATCH,
                                    config.n_quantiles)
    fractions, index = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(1), pred,
                                                ood.shape[:2])
    acts = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (BATCH, ACT_DIM)), jnp.float32)

    def total(params):
        z_data = config.critic_net.quantiles(params, obs, acts, pred)  # [E, B, N]
        gaps = mqn_cqr.penalty_gaps(config, config.critic_net, params, obs, ood, log_q,
                                    fractions, index, z_data)
        return jnp.sum(jnp.sin(gaps) * jnp.arange(1.0, 3.0)), (gaps, z_data)

    (_, aux), grads = jax.jit(jax.value_and_grad(total, has_aux=True))(state.critic_params)
    return aux + (fractions, index), _leaves(grads)


@pytest.mark.parametrize("overrides", [dict(), RELEASED, dict(RELEASED, anchor="median"),
                                       dict(RELEASED, penalty="paper"), dict(penalty="paper")])
def test_penalty_gaps_by_fraction_equal_the_whole_set(overrides, monkeypatch):
    """The by-fraction gaps (their gradient computed with them, block by block) against the
    whole set at once and against `losses.cql_gap` / the plain mean: same gaps, same
    gradients."""
    state = _initial_state("mqn")
    rng = np.random.default_rng(13)
    obs = jnp.asarray(rng.standard_normal((BATCH, OBS_DIM)), jnp.float32)
    ood = jnp.asarray(rng.uniform(-1, 1, (BATCH, 6, ACT_DIM)), jnp.float32)
    log_q = jnp.asarray(rng.normal(size=(BATCH, 6)), jnp.float32)
    whole = _config(**overrides, penalty_by_fraction=False)
    (gaps_ref, z_data, fractions, index), g_ref = _penalty_gaps(whole, state, obs, ood, log_q)
    z_ood = mqn_cqr.penalty_values(whole, whole.critic_net, state.critic_params, obs, ood,
                                   fractions, index)  # [E, B, M]
    if whole.penalty == "cql":
        direct = [float(cql_gap(z_ood[e], log_q, z_data[e])) for e in range(2)]
    else:
        direct = np.asarray(z_ood).mean(axis=(1, 2))
    np.testing.assert_allclose(gaps_ref, direct, rtol=1e-5, atol=1e-5)
    monkeypatch.setattr(networks, "BLOCK_MIN_ROWS", 1)  # 4 blocks (1: tests/test_networks.py)
    monkeypatch.setattr(networks, "BLOCK_MIN_ELEMENTS", 1)
    config = _config(**overrides, penalty_batch_blocks=4)
    (gaps, *_), g = _penalty_gaps(config, state, obs, ood, log_q)
    np.testing.assert_allclose(gaps, gaps_ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(g_ref, g, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("window, anchor", [(True, "bottom"), (True, "median"),
                                           (False, "bottom")])
def test_paper_penalty_in_prediction_equals_the_penalty_alone(monkeypatch, window, anchor):
    """`penalty_in_prediction` (the `paper` penalty's policy action read beside the dataset
    action in the prediction's blocks, at the whole set or through the window its index
    needs, `penalty_window`) against the penalty read on its own (by fraction): the same
    loss, gaps and critic gradient at indices across the set, and under a `vmap` over two
    indices each lane equals itself alone, the window's switch still one branch (a `cond`,
    not a select of every branch). (The bottom anchor makes the window and the loop's
    visited range grow with the index; the median one puts the window's start inside.)"""
    state = _initial_state("mqn")
    monkeypatch.setattr(networks, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(networks, "BLOCK_MIN_ELEMENTS", 1)
    overrides = dict(RELEASED, penalty="paper", n_quantiles=20, anchor=anchor,
                     critic_batch_blocks=4, penalty_window=window)
    fused, alone = (_config(**overrides, penalty_in_prediction=flag) for flag in (True, False))
    assert mqn_cqr.penalty_in_prediction(fused) and not mqn_cqr.penalty_in_prediction(alone)
    obs, act, pred, targ, target = _prediction_problem(fused)
    ood_action = jnp.asarray(np.random.default_rng(5).uniform(-1, 1, (BATCH, 1, ACT_DIM)),
                             jnp.float32)
    fractions, _ = mqn_cqr.penalty_fraction(fused, jax.random.PRNGKey(2), pred, (BATCH, 1))
    batch = Batch(obs=obs, actions=act, rewards=None, next_obs=None, dones=None)

    def loss_and_grad(config):
        def loss(params, index):
            return mqn_cqr.critic_loss_of(params, config, batch, pred, target, targ.weights,
                                          (ood_action, jnp.zeros((BATCH, 1)), fractions,
                                           index), jnp.asarray(0.0))
        return jax.jit(jax.value_and_grad(loss, has_aux=True))

    run_fused, run_alone = loss_and_grad(fused), loss_and_grad(alone)
    # the shared pass in 2 x 4 blocks of states (a scan); critic_batch_blocks = 1: whole
    whole = dataclasses.replace(fused, critic_batch_blocks=1)
    for config, blocked in ((fused, True), (whole, False)):
        jaxpr = str(jax.make_jaxpr(lambda p, c=config: mqn_cqr.critic_loss_of(
            p, c, batch, pred, target, targ.weights, (ood_action, jnp.zeros((BATCH, 1)),
                                                      fractions, jnp.asarray(3)),
            jnp.asarray(0.0)))(state.critic_params))
        assert ("scan" in jaxpr) == blocked, config.critic_batch_blocks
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
    blocks = networks.block_count(batch, actions, most, min_rows, width)
    allowed = [d for d in range(1, min(most, batch) + 1)
               if batch % d == 0 and (batch // d) * actions >= min_rows
               and (width is None or (batch // d) * actions * width >= networks.BLOCK_MIN_ELEMENTS)]
    assert blocks == (max(allowed) if allowed else 1)


def test_critic_blocks_split_hopper_sized_passes_but_not_pointmass_sized_ones():
    """The measured cases: hopper sizes (batch 256, N = 32, hidden 256) in 8 blocks; the
    quick start's PointMass (batch 128, N = 16, hidden 64) whole, where blocks were slower."""
    assert networks.block_count(256, 32, 8, width=256) == 8
    assert networks.block_count(128, 16, 8, width=64) == 1


@pytest.mark.parametrize("size, spread", [(24, True), (26, False)])
def test_head_diagnostics_read_rows_spread_over_the_batch(size, spread):
    """The logged diagnostics are `critic_diagnostics` of every (B / rows)-th state and action
    where rows divides the batch (so a split batch holds as many on each device), else of the
    first rows."""
    config = _config()
    critic, params = config.critic_net, _initial_state("mqn").critic_params
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.standard_normal((size, OBS_DIM)), jnp.float32)
    act = jnp.asarray(rng.uniform(-1, 1, (size, ACT_DIM)), jnp.float32)
    batch = Batch(obs=obs, actions=act, rewards=None, next_obs=None, dones=None)
    rows = np.arange(0, size, size // 6)[:6] if spread else np.arange(6)
    got = mqn_cqr.head_diagnostics(critic, params, batch, 6, jax.random.PRNGKey(4))
    want = mqn_cqr.critic_diagnostics(critic, params, obs[rows], act[rows], jax.random.PRNGKey(4))
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-6, err_msg=key)
    other = mqn_cqr.critic_diagnostics(critic, params, obs[rows + 1], act[rows + 1],
                                       jax.random.PRNGKey(4))
    assert float(got["z_mean"]) != float(other["z_mean"])  # the rows read do matter


@settings(max_examples=30, deadline=None)
@given(start=st.integers(0, 50), length=st.integers(1, 50), count=st.integers(0, 120))
def test_actor_learning_rate_is_held_then_follows_a_cosine_to_zero(start, length, count):
    """lr(t) = lr before the start, lr (1 + cos(pi (t - start) / steps)) / 2 during the decay,
    0 after it; with no decay steps, lr itself."""
    config = _config(actor_lr=3e-4, actor_lr_decay_start=start, actor_lr_decay_steps=length)
    rate = float(mqn_cqr.actor_learning_rate(config)(count))
    done = min(max(count - start, 0), length) / length
    np.testing.assert_allclose(rate, 3e-4 * 0.5 * (1 + np.cos(np.pi * done)), rtol=1e-5,
                               atol=1e-12)
    assert mqn_cqr.actor_learning_rate(_config(actor_lr=3e-4)) == 3e-4


def test_the_actor_stays_as_it_is_once_its_learning_rate_has_decayed():
    """Held for one update, decayed over one: the first two updates move the actor (lr > 0),
    the third (lr 0) moves the critics only (the schedule counts the updates in the
    optimiser's state, which checkpoints keep)."""
    config = _config(penalty="none", actor_lr_decay_start=1, actor_lr_decay_steps=1)
    config.validate()
    state = jax.jit(mqn_cqr.init, static_argnums=(0, 1, 2))(config, OBS_DIM, ACT_DIM,
                                                              jax.random.PRNGKey(0))
    step = jax.jit(functools.partial(mqn_cqr.update, config))
    batch = _batch(0)
    moved = []
    for i in range(3):
        new, _ = step(state, batch, jax.random.PRNGKey(i))
        moved.append([not np.array_equal(a, b) for a, b in zip(
            _leaves(state.actor_params), _leaves(new.actor_params), strict=True)])
        assert any(not np.array_equal(a, b) for a, b in zip(
            _leaves(state.critic_params), _leaves(new.critic_params), strict=True))
        state = new
    assert all(moved[0]) and any(moved[1]) and not any(moved[2])
    with pytest.raises(ValueError, match="actor_lr_decay_steps=-1 must be >= 0"):
        _config(actor_lr_decay_steps=-1).validate()
