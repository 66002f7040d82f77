"""The baselines (CQL, O-RAAC, BC; docs/algorithm.md#baselines): their formulas against NumPy
references and their bookkeeping (shared fractions, the actor's update period, config
validation)."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_batch
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.algos import bc, cql, get_algorithm, oraac
from mqncqr.data.dataset import Batch
from mqncqr.losses import vae_loss
from mqncqr.networks import (
    VAE,
    Critic,
    ORAACCritic,
    PerturbationActor,
    ScalarQ,
    TanhGaussianActor,
    tanh_gaussian_log_prob_of_action,
    tanh_gaussian_sample,
)

OBS_DIM, ACT_DIM, BATCH = 3, 2, 8


def _dense_layers(params) -> list[tuple[np.ndarray, np.ndarray]]:
    """Dense_0, Dense_1, ... of a flax parameter tree, in order, as NumPy arrays."""
    layers = params["params"]
    names = sorted(layers, key=lambda n: int(n.split("_")[-1]))
    return [(np.asarray(layers[n]["kernel"], np.float64), np.asarray(layers[n]["bias"],
                                                                     np.float64)) for n in names]


def _mlp(layers, x):
    """ReLU MLP with a linear last layer, in float64."""
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


# ---------------------------------------------------------------- O-RAAC: VAE and actor

@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), kl_weight=st.sampled_from([0.0, 0.5, 2.0]))
def test_vae_loss_matches_numpy(seed, kl_weight):
    rng = np.random.default_rng(seed)
    recon, action = rng.uniform(-1, 1, (2, 5, 3))
    mean, log_std = rng.normal(size=(5, 4)), rng.normal(scale=0.5, size=(5, 4))
    mse = np.mean((recon - action) ** 2)
    var = np.exp(log_std) ** 2
    kl_per = 0.5 * (var + mean**2 - 1.0 - np.log(var))  # KL(N(m, s^2) || N(0, 1)) per element
    total, got_recon, got_kl = vae_loss(jnp.asarray(recon), jnp.asarray(action),
                                        jnp.asarray(mean), jnp.asarray(log_std), kl_weight)
    np.testing.assert_allclose(float(got_recon), mse, rtol=1e-5)
    np.testing.assert_allclose(float(got_kl), kl_per.mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(total), mse + kl_weight * kl_per.mean(), rtol=1e-5)


def test_vae_kl_is_zero_exactly_at_the_prior():
    zeros = jnp.zeros((4, 2))
    _, _, kl = vae_loss(zeros, zeros, zeros, zeros)
    assert float(kl) == 0.0


@pytest.fixture(scope="module")
def perturbation_net():
    net = PerturbationActor(ACT_DIM, (16, 8), 0.25)
    params = net.init(jax.random.PRNGKey(3), jnp.zeros((1, OBS_DIM)), jnp.zeros((1, ACT_DIM)))
    # a large last layer drives tanh into saturation, where the bound is tight
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: x * 40.0 if path[-2].key == "Dense_2" else x, params)
    return net, params, jax.jit(net.apply)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_perturbation_is_bounded_and_matches_numpy(perturbation_net, seed):
    net, params, apply = perturbation_net
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(BATCH, OBS_DIM)).astype(np.float32)
    base = rng.uniform(-1, 1, (BATCH, ACT_DIM)).astype(np.float32)
    got = np.asarray(apply(params, obs, base), np.float64)
    shift = 0.25 * np.tanh(_mlp(_dense_layers(params), np.concatenate([obs, base], -1)))
    np.testing.assert_allclose(got, np.clip(base + shift, -1, 1), atol=1e-5)
    assert (np.abs(got - base) <= 0.25 + 1e-6).all()
    assert (np.abs(got) <= 1.0).all()


def test_vae_samples_respect_the_latent_clip_and_the_action_box():
    vae = VAE(ACT_DIM, 2 * ACT_DIM, (16, 16))
    obs, act = jnp.zeros((BATCH, OBS_DIM)), jnp.zeros((BATCH, ACT_DIM))
    params = vae.init(jax.random.PRNGKey(0), obs, act, jax.random.PRNGKey(1))
    assert vae.latent_dim == 4
    latent = jnp.full((BATCH, 4), 100.0)  # what a clip of 0.5 must turn into 0.5
    clipped = vae.apply(params, obs, jnp.clip(latent, -0.5, 0.5), method=VAE.decode)
    from mqncqr.networks import vae_sample

    sampled = vae_sample(vae, params, jnp.broadcast_to(obs[:1], (4096, OBS_DIM)),
                         jax.random.PRNGKey(2), clip=0.5)
    assert (np.abs(np.asarray(sampled)) <= 1).all()
    assert np.isfinite(np.asarray(clipped)).all()


def test_oraac_fractions_are_shared_across_the_batch_and_sorted():
    fr = oraac.shared_fractions(jax.random.PRNGKey(0), 5, 32)
    tau = np.asarray(fr.tau)
    assert tau.shape == (5, 32)
    assert (tau == tau[:1]).all()
    assert (np.diff(tau[0]) > 0).all() and 0 < tau.min() and tau.max() < 1
    np.testing.assert_allclose(np.asarray(fr.weights), 1 / 32, rtol=1e-6)  # IQN's mean


TINY_ORAAC = dict(hidden=16, embed_dim=8, n_quantiles=8, n_target_quantiles=8,
                  vae_hidden=(16, 16), perturb_hidden=(16, 8), batch_size=BATCH,
                  diagnostics_batch=4)


def _batch(seed: int) -> Batch:
    return random_batch(seed, BATCH, OBS_DIM, ACT_DIM)


def _changed(a, b) -> bool:
    return any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                        strict=True))


def test_oraac_moves_actor_and_targets_every_second_update(monkeypatch):
    draws = []  # the actor's fractions: ORAAC's plain Monte Carlo average, one set per update

    def recording(*args):
        draws.append((args[3], args[-1]))  # (rows drawn, scheme)
        return oraac_fractions(*args)

    oraac_fractions = oraac.risk_fractions
    monkeypatch.setattr(oraac, "risk_fractions", recording)
    config = oraac.ORAACConfig(**TINY_ORAAC)
    state = oraac.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    step = jax.jit(lambda s, b, k: oraac.update(config, s, b, k))
    for i in range(4):
        new, metrics = step(state, _batch(i), jax.random.PRNGKey(i))
        policy_step = i % config.policy_every == 0
        assert _changed(state.actor_params, new.actor_params) == policy_step
        assert _changed(state.target_critic_params, new.target_critic_params) == policy_step
        assert _changed(state.target_actor_params, new.target_actor_params) == policy_step
        assert _changed(state.critic_params, new.critic_params)  # every update
        assert _changed(state.vae_params, new.vae_params)
        assert all(np.isfinite(float(v)) for v in metrics.values())
        assert float(metrics["crossing_ratio"]) >= 0
        state = new
    assert step._cache_size() == 1
    assert set(draws) == {(1, "iid")}


def test_oraac_targets_start_as_copies_and_evaluation_is_in_the_box():
    config = oraac.ORAACConfig(**TINY_ORAAC)
    state = oraac.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(1))
    for a, b in ((state.critic_params, state.target_critic_params),
                 (state.actor_params, state.target_actor_params)):
        assert not _changed(a, b)
    action = np.asarray(oraac.act(config, state, jnp.ones((7, OBS_DIM))))
    assert action.shape == (7, ACT_DIM) and (np.abs(action) <= 1).all()


# ---------------------------------------------------------------- O-RAAC: its own critic

def _oraac_critic_numpy(params, obs, act, tau):
    """O-RAAC's DeterministicNN_IQN written out in float64: ReLU state and action layers,
    psi = ReLU(W [s', a']), phi = ReLU(W cos(pi i tau)) for i = 0..C-1, the product through
    the f layers, a linear head. obs [B, S], act [B, A], tau [B, N] -> [B, N]."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)["params"]

    def dense(name, x, relu=True):
        y = x @ p[name]["kernel"] + p[name]["bias"]
        return np.maximum(y, 0.0) if relu else y

    def chain(prefix, x):
        i = 0
        while f"{prefix}{i}" in p:
            x, i = dense(f"{prefix}{i}", x), i + 1
        return x

    s, a = chain("state_", obs.astype(np.float64)), chain("action_", act.astype(np.float64))
    psi = dense("state_action", np.concatenate([s, a], -1))  # [B, D]
    i = np.arange(p["tau"]["kernel"].shape[0])  # i = 0..C-1
    phi = dense("tau", np.cos(np.pi * i * tau.astype(np.float64)[..., None]))  # [B, N, D]
    return dense("head", chain("f_", psi[:, None, :] * phi), relu=False)[..., 0]


@functools.cache
def _oraac_critic(f_hidden, width):
    net = ORAACCritic((width,), (width,), 16, 16, f_hidden)
    return net, jax.jit(net.apply)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10**6), f_hidden=st.sampled_from([(), (32,), (8, 4)]),
       width=st.sampled_from([16, 128]))
def test_oraac_critic_matches_a_numpy_forward_pass(seed, f_hidden, width):
    net, apply = _oraac_critic(f_hidden, width)
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(BATCH, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, (BATCH, ACT_DIM)).astype(np.float32)
    tau = rng.uniform(0, 1, (BATCH, 5)).astype(np.float32)
    params = net.init(jax.random.PRNGKey(seed), obs, act, tau)
    # a head of O(1) instead of U(+-3e-4), so that the check sees every layer's contribution
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: x * 3e3 if path[-2].key == "head" else x, params)
    got = np.asarray(apply(params, obs, act, tau), np.float64)
    want = _oraac_critic_numpy(params, obs, act, tau)
    # not vacuous: a narrow last layer (f_hidden (8, 4)) can leave most units dead and the
    # output small (0.006 at seed 1), never zero; the check is relative to its size
    assert got.shape == (BATCH, 5) and np.abs(want).max() > 1e-6
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())


def test_oraac_critic_initialisation_is_oraacs():
    """Hidden kernels N(0, 0.1), biases U(+-1/sqrt(fan_in)), head kernel U(+-3e-4), head
    bias 0; the state and action layers, the 16 + 16 embedding and the layer of 32."""
    config = oraac.ORAACConfig()
    state = oraac.init(config, 11, 3, jax.random.PRNGKey(0))
    p = jax.tree.map(lambda x: np.asarray(x[0]), state.critic_params)["params"]
    shapes = {name: p[name]["kernel"].shape for name in p}
    assert shapes == {"state_0": (11, 256), "action_0": (3, 256), "state_action": (512, 16),
                      "tau": (16, 16), "f_0": (16, 32), "head": (32, 1)}
    for name in ("state_0", "state_action", "f_0"):
        assert np.std(p[name]["kernel"]) == pytest.approx(0.1, rel=0.1)
        bound = 1 / math.sqrt(p[name]["kernel"].shape[0])
        assert np.abs(p[name]["bias"]).max() <= bound
        assert np.abs(p[name]["bias"]).max() > 0.5 * bound
    assert 0 < np.abs(p["head"]["kernel"]).max() <= 3e-4
    assert (p["head"]["bias"] == 0).all()
    shared = dataclasses.replace(config, critic_body="shared").critic_net
    assert isinstance(shared, Critic) and shared.kind == "iqn" and shared.embed_dim == 64


def test_oraac_actor_fractions_are_shared_across_the_batch_by_default():
    config = oraac.ORAACConfig(**TINY_ORAAC)
    risk = oraac.RiskMeasure.parse("cvar:0.1")
    for mode in ("shared", "per-sample"):
        conf = dataclasses.replace(config, actor_fractions=mode)
        fractions, weights = oraac.actor_fractions(conf, conf.critic_net, risk,
                                                   jax.random.PRNGKey(4), 16)
        tau, w = np.asarray(fractions.tau), np.asarray(weights)
        assert tau.shape == w.shape == (16, 8)
        assert (0 < tau).all() and (tau < 0.1).all()  # U(0, eta) for CVaR_0.1
        np.testing.assert_allclose(w, 1 / 8, rtol=1e-6)  # ORAAC's mean of the K draws
        assert (tau == tau[:1]).all() == (mode == "shared")
    assert config.actor_fractions == "shared"


def _oraac_vae_stop_reference(losses, start, every, window, tolerance, patience):
    """O-RAAC's `ORAAC.train` VAE bookkeeping as its code writes it (a list of the recorded
    losses, a counter, a flag), in float32 as its losses are: -> for each update, whether it
    steps the VAE."""
    vector, counter, training, steps = [], 0, True, []
    for t, loss in enumerate(np.asarray(losses, np.float32)):
        steps.append(training)
        if not training:
            continue
        if t > start and t % every == 0:
            vector.append(loss)
            if len(vector) > window:
                last = vector[-window:]
                counter = counter + 1 if np.abs(max(last) - min(last)) <= np.float32(
                    tolerance) else 0
        if counter >= patience:
            training, vector = False, []
    return steps


@functools.cache
def _vae_plateau_scan(config):
    def body(carry, xs):
        loss, step = xs
        stepped = ~carry[3]  # the VAE steps on this update unless frozen before it
        return oraac.vae_plateau(config, *carry, loss, step), stepped

    def run(losses):
        init = (jnp.zeros(config.vae_stop_window), jnp.asarray(0, jnp.int32),
                jnp.asarray(0, jnp.int32), jnp.asarray(False))
        return jax.lax.scan(body, init, (losses, jnp.arange(losses.shape[0])))[1]
    return jax.jit(run)


@settings(max_examples=40, deadline=None)
@given(losses=st.lists(st.sampled_from([1.0, 1.01, 1.02, 1.04, 1.3]), min_size=1,
                       max_size=120),
       plateau_run=st.integers(0, 80), start=st.integers(0, 6), every=st.integers(1, 3),
       window=st.integers(1, 5), tolerance=st.sampled_from([0.0, 0.02, 0.03, 0.5]),
       patience=st.integers(1, 4))
def test_vae_plateau_rule_matches_oraacs_code(losses, plateau_run, start, every, window,
                                             tolerance, patience):
    losses = losses + [losses[-1]] * plateau_run  # a flat stretch, where the rule may fire
    config = oraac.ORAACConfig(vae_stop_start=start, vae_stop_every=every,
                               vae_stop_window=window, vae_stop_tolerance=tolerance,
                               vae_stop_patience=patience)
    got = np.asarray(_vae_plateau_scan(config)(jnp.asarray(losses, jnp.float32)))
    want = _oraac_vae_stop_reference(losses, start, every, window, tolerance, patience)
    assert got.tolist() == want


def test_vae_plateau_at_oraacs_constants_fires_after_60_records():
    """Update 10,100 makes the first record, update 15,100 the 51st (the first check) and
    update 16,000 the 60th, the tenth flat check in a row: the VAE's last step."""
    config = oraac.ORAACConfig()
    stepped = np.asarray(_vae_plateau_scan(config)(jnp.ones(17_000)))
    assert stepped[:16_001].all() and not stepped[16_001:].any()
    assert _oraac_vae_stop_reference(np.ones(17_000), 10_000, 100, 50, 0.03, 10) == \
        stepped.tolist()


def test_oraac_update_freezes_the_vae_once_the_rule_fires():
    config = oraac.ORAACConfig(**TINY_ORAAC, vae_stop_start=0, vae_stop_every=1,
                               vae_stop_window=1, vae_stop_tolerance=1e9, vae_stop_patience=1)
    state = oraac.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    step = jax.jit(lambda s, b, k: oraac.update(config, s, b, k))
    frozen = []
    for i in range(5):  # records at updates 1 and 2; the second, the first check, fires
        new, metrics = step(state, _batch(i), jax.random.PRNGKey(i))
        vae_moved = _changed((state.vae_params, state.vae_opt), (new.vae_params, new.vae_opt))
        assert vae_moved == (i <= 2)
        assert _changed(state.critic_params, new.critic_params)
        assert np.isfinite(float(metrics["vae_loss"]))
        frozen.append(float(metrics["vae_frozen"]))
        state = new
    assert frozen == [0.0, 0.0, 1.0, 1.0, 1.0]
    never = dataclasses.replace(config, vae_stop="never")
    moved = jax.jit(lambda s, b, k: oraac.update(never, s, b, k))(state, _batch(9),
                                                                  jax.random.PRNGKey(9))[0]
    assert _changed(state.vae_params, moved.vae_params)


def test_oraac_task_presets_are_its_configs():
    from mqncqr.algos.presets import apply_presets

    base = oraac.ORAACConfig()
    hopper = apply_presets(base, ["oraac-hopper-medium"])
    assert (hopper.gamma, hopper.target_update_rate, hopper.hidden, hopper.perturbation,
            hopper.risk) == (0.9, 0.05, 128, 0.25, "cvar:0.1")
    cheetah = apply_presets(base, ["oraac-halfcheetah-medium"])
    assert (cheetah.perturbation, cheetah.risk, cheetah.gamma) == (0.5, "wang:-0.75", 0.99)
    assert apply_presets(base, ["oraac-halfcheetah-expert"]).perturbation == 0.25
    for env in ("halfcheetah", "hopper", "walker2d"):
        for level in ("medium", "expert"):
            apply_presets(base, [f"oraac-{env}-{level}"]).validate()
    with pytest.raises(ValueError, match="does not have"):
        apply_presets(cql.CQLConfig(), ["oraac-hopper-medium"])


# ---------------------------------------------------------------- CQL

@pytest.fixture(scope="module")
def cql_setup():
    config = cql.CQLConfig(hidden=16, actor_hidden=16, batch_size=BATCH, num_penalty_actions=3)
    state = cql.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    gaps = jax.jit(lambda p, *x: cql.penalty_gaps(config, p, *x))
    return config, state, gaps


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_cql_penalty_matches_the_spec_reference(cql_setup, seed):
    """gap_k = E_s[log sum_m exp(Q_k(s, a_m) - log q(a_m))] - E_(s,a)~D[Q_k(s, a)]."""
    config, state, gaps_fn = cql_setup
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(BATCH, OBS_DIM)).astype(np.float32)
    actions = rng.uniform(-1, 1, (BATCH, ACT_DIM)).astype(np.float32)
    ood = rng.uniform(-1, 1, (BATCH, 9, ACT_DIM)).astype(np.float32)
    logq = rng.normal(size=(BATCH, 9)).astype(np.float32)
    gaps, q = gaps_fn(state.critic_params, obs, actions, ood, logq)
    for k in range(2):
        layers = _dense_layers(jax.tree.map(lambda p, k=k: p[k], state.critic_params))
        q_data = _mlp(layers, np.concatenate([obs, actions], -1))[:, 0]  # [B]
        lse = []
        for b in range(BATCH):
            values = [_mlp(layers, np.concatenate([obs[b], ood[b, m]]))[0] - logq[b, m]
                      for m in range(9)]
            top = max(values)
            lse.append(top + math.log(sum(math.exp(v - top) for v in values)))
        np.testing.assert_allclose(float(gaps[k]), np.mean(lse) - q_data.mean(), rtol=1e-4,
                                   atol=1e-4)
        np.testing.assert_allclose(np.asarray(q[k]), q_data, rtol=1e-4, atol=1e-5)


def test_cql_q_network_has_three_hidden_layers_of_the_configured_width():
    params = ScalarQ(256, 3).init(jax.random.PRNGKey(0), jnp.zeros((1, 11)), jnp.zeros((1, 3)))
    shapes = [w.shape for w, _ in _dense_layers(params)]
    assert shapes == [(14, 256), (256, 256), (256, 256), (256, 1)]


def test_cql_update_is_jitted_once_and_logs_no_quantile_diagnostics(cql_setup):
    config, state, _ = cql_setup
    step = jax.jit(lambda s, b, k: cql.update(config, s, b, k))
    for i in range(3):
        state, metrics = step(state, _batch(i), jax.random.PRNGKey(i))
    assert step._cache_size() == 1
    assert {"q_data", "q_random", "cql_gap", "alpha_prime", "critic_loss"} <= set(metrics)
    assert not {"crossing_ratio", "z_low", "z_mean", "z_high"} & set(metrics)
    assert int(state.step) == 3


def test_cql_without_its_penalty_is_sac():
    config = cql.CQLConfig(hidden=16, actor_hidden=16, batch_size=BATCH, cql_penalty=False)
    state = cql.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    new, metrics = jax.jit(lambda s, b, k: cql.update(config, s, b, k))(
        state, _batch(0), jax.random.PRNGKey(1))
    assert float(metrics["critic_loss"]) == pytest.approx(2 * float(metrics["td_loss"]))
    assert float(metrics["cql_gap"]) == 0.0
    assert float(new.log_alpha_prime) == float(state.log_alpha_prime)  # no Lagrange step


def _adam_first_step(params, grads, lr: float):
    """Adam's first step from a fresh state, in NumPy: p - lr g / (|g| + 1e-8)."""
    return jax.tree.map(lambda p, g: np.asarray(p, np.float64) - lr * np.asarray(g, np.float64)
                        / (np.abs(np.asarray(g, np.float64)) + 1e-8), params, grads)


# rates large enough that one critic or temperature step changes the actor's step
ORDER_CASE = dict(hidden=16, actor_hidden=16, batch_size=BATCH, num_penalty_actions=3,
                  critic_lr=0.1, actor_lr=1e-2, alpha_lr=0.1)


@pytest.mark.parametrize("actor_first", [False, True])
def test_cql_actor_steps_on_the_q_networks_of_its_order(actor_first):
    """The actor's step against the Q networks after the critic's step (default) or before it
    (`actor_first`, the released code's, with the temperature stepped first and its new alpha
    in the actor's loss): the update against a step made by hand (jax.grad of the SAC loss,
    the temperature's gradient and Adam's first step in NumPy) with the same draws."""
    config = cql.CQLConfig(**ORDER_CASE, actor_first=actor_first)
    state = cql.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    batch, key = _batch(0), jax.random.PRNGKey(5)
    new, metrics = jax.jit(lambda s, b, k: cql.update(config, s, b, k))(state, batch, key)
    actor, q_net = TanhGaussianActor(ACT_DIM, 16), ScalarQ(16, 3)
    sample_key = jax.random.split(key, 4)[2]  # the actor's draws in cql.update

    def sample(actor_params):
        return tanh_gaussian_sample(sample_key, *actor.apply(actor_params, batch.obs))

    # the temperature: -mean(log alpha (log pi - |A|)), one Adam step, in either order
    grad = -np.mean(np.asarray(sample(state.actor_params)[1], np.float64) - ACT_DIM)
    log_alpha = float(state.log_alpha) - 0.1 * grad / (abs(grad) + 1e-8)
    np.testing.assert_allclose(float(new.log_alpha), log_alpha, rtol=0, atol=1e-6)
    alpha = math.exp(log_alpha if actor_first else float(state.log_alpha))
    np.testing.assert_allclose(float(metrics["alpha"]), alpha, rtol=1e-6)

    def step(q_params):
        def loss(actor_params):
            action, logp = sample(actor_params)
            q = jnp.minimum(*(q_net.apply(jax.tree.map(lambda p, k=k: p[k], q_params),
                                          batch.obs, action) for k in range(2)))
            return jnp.mean(alpha * logp) - jnp.mean(q), jnp.mean(q)

        (_, q_pi), grads = jax.value_and_grad(loss, has_aux=True)(state.actor_params)
        return _adam_first_step(state.actor_params, grads, 1e-2), float(q_pi)

    reads, other = ((state.critic_params, new.critic_params) if actor_first
                    else (new.critic_params, state.critic_params))
    expected, q_pi = step(reads)
    for got, want in zip(jax.tree.leaves(new.actor_params), jax.tree.leaves(expected),
                         strict=True):
        np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(float(metrics["risk_value"]), q_pi, rtol=1e-5, atol=1e-6)
    wrong, wrong_q = step(other)  # the other order's Q networks give another step
    assert max(np.abs(a - b).max() for a, b in zip(jax.tree.leaves(wrong),
                                                   jax.tree.leaves(expected), strict=True)) > 1e-3
    assert abs(wrong_q - q_pi) > 1e-3


def test_cql_actor_first_changes_no_critic_step():
    """The Q networks' TD target and penalty sample the policy as the update starts in both
    orders: without the learned alpha in the target, the critic's step, the Lagrange step
    and the targets are the same; the actor's step is not."""
    results = []
    for actor_first in (False, True):
        config = cql.CQLConfig(**ORDER_CASE, actor_first=actor_first, backup_entropy=False)
        state = cql.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
        results.append(jax.jit(lambda s, b, k, c=config: cql.update(c, s, b, k))(
            state, _batch(1), jax.random.PRNGKey(2))[0])
    default, first = results
    for name in ("critic_params", "target_critic_params", "log_alpha_prime", "log_alpha"):
        for a, b in zip(jax.tree.leaves(getattr(default, name)),
                        jax.tree.leaves(getattr(first, name)), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    assert _changed(default.actor_params, first.actor_params)


def test_cql_released_preset():
    from mqncqr.algos.presets import apply_presets

    config = apply_presets(cql.CQLConfig(), ["cql-released", "hopper-medium-neutral"])
    assert (config.q_layers, config.actor_first, config.target_entropy) == (2, True, -3.0)
    assert (config.min_z_weight, config.lagrange_threshold, config.actor_lr) == (10.0, 10.0,
                                                                                3e-5)
    assert cql.CQLConfig().actor_first is False
    # the release's learned temperature starts at 1 (log alpha 0); a fixed one stays `alpha`
    assert float(cql.init(config, 3, 2, jax.random.PRNGKey(0)).log_alpha) == 0.0
    default = cql.init(cql.CQLConfig(), 3, 2, jax.random.PRNGKey(0))
    assert float(default.log_alpha) == pytest.approx(math.log(0.2))
    with pytest.raises(ValueError, match="alpha_init"):
        cql.CQLConfig(alpha_init=0.0).validate()


# ---------------------------------------------------------------- BC

@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_bc_log_likelihood_matches_numpy(seed):
    """log pi(a) = sum_d log N(atanh a_d; mu_d, sigma_d) - log(1 - a_d^2)."""
    rng = np.random.default_rng(seed)
    mean, log_std = rng.normal(size=(2, 6, 3))
    action = rng.uniform(-0.999, 0.999, (6, 3))
    u = np.arctanh(action)
    std = np.exp(log_std)
    normal = -0.5 * ((u - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi))
    want = (normal - np.log(1 - action**2)).sum(-1)
    got = tanh_gaussian_log_prob_of_action(jnp.asarray(action), jnp.asarray(mean),
                                           jnp.asarray(log_std))
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-4, atol=2e-4)


def test_bc_actions_on_the_box_edge_stay_finite_and_bc_learns_a_constant_action():
    # The likelihood of one action grows without bound as log_std falls, so Adam at 1e-2
    # oscillates about it: after 300 steps the action was off by 0.02-0.18 depending on the
    # float rounding of the run (the device count, XLA's code generator). At 1e-3 for 3000
    # steps it is off by 0.011 under both.
    config = bc.BCConfig(actor_hidden=16, batch_size=BATCH, actor_lr=1e-3)
    state = bc.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    batch = _batch(0)._replace(actions=jnp.tile(jnp.array([[1.0, -0.4]]), (BATCH, 1)))

    @jax.jit
    def train(state):
        return jax.lax.scan(lambda s, _: bc.update(config, s, batch, None), state, None, 3000)

    state, metrics = train(state)
    assert np.isfinite(np.asarray(metrics["actor_loss"])).all()  # at every step
    action = np.asarray(get_algorithm("bc").act(config, state, batch.obs))
    np.testing.assert_allclose(action, np.asarray(batch.actions), atol=0.05)


def test_bc_loss_is_the_negative_mean_log_likelihood():
    actor = TanhGaussianActor(ACT_DIM, 8)
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS_DIM)))
    batch = _batch(1)
    mean, log_std = actor.apply(params, batch.obs)
    want = -np.mean(np.asarray(tanh_gaussian_log_prob_of_action(batch.actions, mean, log_std)))
    got = float(bc.bc_loss(actor, params, batch.obs, batch.actions, 1e-5))
    assert got == pytest.approx(want, rel=1e-6)


# ---------------------------------------------------------------- configs

@pytest.mark.parametrize("algo,field,value", [
    ("cql", "q_layers", 0), ("cql", "critic_lr", 0.0), ("cql", "gamma", 1.5),
    ("oraac", "perturbation", -0.1), ("oraac", "risk", "cvar:2"), ("oraac", "policy_every", 0),
    ("oraac", "vae_hidden", ()), ("oraac", "critic_body", "mqn"),
    ("oraac", "actor_fractions", "each"), ("oraac", "vae_stop", "early"),
    ("oraac", "vae_stop_window", 0), ("oraac", "vae_stop_tolerance", -0.1),
    ("oraac", "f_hidden", (0,)), ("bc", "actor_lr", -1.0), ("bc", "action_eps", 0.0),
])
def test_baseline_config_validation_names_the_field(algo, field, value):
    config = dataclasses.replace(get_algorithm(algo).default_config(), **{field: value})
    with pytest.raises(ValueError, match=field if field != "risk" else "eta|cvar"):
        config.validate()
