"""One MQN-CQR update (eq. 12-21, docs/algorithm.md): init, soft targets, a jitted step on tiny
configs."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.algos import mqn_cqr
from mqncqr.algos.common import soft_update
from mqncqr.algos.mqn_cqr import Batch, MQNCQRConfig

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
    ("gamma", 1.5), ("target_update_rate", 0.0), ("critic_lr", 0.0), ("execution", "gpu-fast"),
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
        config = _config(execution="cpu-bf16" if dtype == "bfloat16" else "auto")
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


def test_a_saved_config_of_an_older_version_is_read_without_its_speed_fields():
    """The six speed fields that `execution` replaced (and `penalty_chunks` before them)
    changed no number: an old config.json is read past them; bf16 matmuls did change the
    numbers, so they become the `cpu-bf16` plan; the other fields are kept as they are."""
    old = dict(TINY, penalty_by_fraction=False, penalty_in_prediction=True, penalty_window=True,
               penalty_batch_blocks=4, critic_batch_blocks=1, matmul_dtype="float32",
               penalty_chunks=2)
    assert MQNCQRConfig(**mqn_cqr.upgrade_saved_config(old)) == _config()
    bf16 = mqn_cqr.upgrade_saved_config(dict(old, matmul_dtype="bfloat16"))
    assert MQNCQRConfig(**bf16) == _config(execution="cpu-bf16")
    assert mqn_cqr.upgrade_saved_config(dict(TINY, execution="plain")) == dict(
        TINY, execution="plain")
