"""The `location` penalty: the CQL(H) gap of an MQN's base values, checked against NumPy, and
its gradient, which reaches the base alone, so that it moves every quantile of an action by
the same amount and leaves the distribution's shape to quantile regression."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.algos import mqn_cqr
from mqncqr.algos.mqn_cqr import Batch, MQNCQRConfig
from mqncqr.fractions import fixed_fractions
from mqncqr.networks import Critic
from mqncqr.validation import FieldError

OBS, ACT, HIDDEN = 4, 2, 16
LOCATION = MQNCQRConfig(penalty="location")


def location_gaps(critic, params, obs, act, ood, logq):
    """`mqn_cqr.penalty_gaps` of the `location` penalty (it reads no Z of the data)."""
    batch = Batch(obs=obs, actions=act, rewards=None, next_obs=None, dones=None)
    return mqn_cqr.penalty_gaps(LOCATION, critic, params, batch, jnp.zeros((2, 1, 1)),
                                (ood, logq, None, None))


def numpy_base(p, obs, act, eps=1e-6):
    """b(s, a) = Linear(ReLU(LayerNorm(Linear([s, a])))) for one member's parameters."""
    x = np.concatenate([obs, act], -1).astype(np.float64) @ p["Dense_1"]["kernel"] \
        + p["Dense_1"]["bias"]
    mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    x = (x - mean) / np.sqrt(var + eps) * p["LayerNorm_0"]["scale"] + p["LayerNorm_0"]["bias"]
    return (np.maximum(x, 0) @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"])[..., 0]


def numpy_logsumexp(x, axis=-1):
    top = x.max(axis, keepdims=True)
    return (top + np.log(np.exp(x - top).sum(axis, keepdims=True)))[..., 0]


def _inputs(seed, batch=5, m=6):
    rng = np.random.default_rng(seed)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return (f32(rng.standard_normal((batch, OBS))), f32(rng.uniform(-1, 1, (batch, ACT))),
            f32(rng.uniform(-1, 1, (batch, m, ACT))), f32(rng.standard_normal((batch, m))))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), anchor=st.sampled_from(["median", "bottom"]))
def test_location_gap_equals_numpy_cql_gap_of_the_base_values(seed, anchor):
    critic = Critic("mqn", HIDDEN, 8, anchor=anchor)
    params = critic.init(jax.random.PRNGKey(seed % 1000), OBS, ACT)
    obs, act, ood, logq = _inputs(seed)
    got = np.asarray(location_gaps(critic, params, jnp.asarray(obs), jnp.asarray(act),
                                           jnp.asarray(ood), jnp.asarray(logq)))
    for k in range(2):
        p = jax.tree.map(lambda x, k=k: np.asarray(x[k], np.float64), params)["params"]
        b_ood = numpy_base(p, np.broadcast_to(obs[:, None], ood.shape[:2] + (OBS,)), ood)
        want = numpy_logsumexp(b_ood - logq).mean() - numpy_base(p, obs, act).mean()
        np.testing.assert_allclose(got[k], want, rtol=1e-5, atol=1e-5)


CRITIC = Critic("mqn", HIDDEN, 8)
GRADIENT = jax.jit(jax.grad(lambda p, *xs: jnp.sum(location_gaps(CRITIC, p, *xs))))
QUANTILES = jax.jit(lambda p, obs, act: CRITIC.quantiles(p, obs, act,
                                                         fixed_fractions(obs.shape[0], 32)))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_location_gradient_reaches_the_base_only_and_shifts_every_quantile_alike(seed):
    params = CRITIC.init(jax.random.PRNGKey(seed % 1000), OBS, ACT)
    obs, act, ood, logq = map(jnp.asarray, _inputs(seed))
    grads = GRADIENT(params, obs, act, ood, logq)["params"]
    for leaf in jax.tree.leaves(grads["QuantileTrunk_0"]):  # the gaps' network: untouched
        assert np.all(np.asarray(leaf) == 0.0)
    assert any(np.abs(np.asarray(g)).max() > 0 for g in jax.tree.leaves(
        {k: v for k, v in grads.items() if k != "QuantileTrunk_0"}))
    # a step on the penalty alone moves Z(s, a, tau) by one amount per (s, a), for every tau
    stepped = jax.tree.map(lambda p, g: p - 0.1 * g, params, {"params": grads})
    before = np.asarray(QUANTILES(params, obs, act), np.float64)
    after = np.asarray(QUANTILES(stepped, obs, act), np.float64)
    shift = after - before  # [E, B, 32]
    np.testing.assert_allclose(shift, shift[..., :1] * np.ones_like(shift), atol=2e-5)
    assert np.abs(shift).max() > 1e-4


def test_location_penalty_needs_an_mqn_critic():
    with pytest.raises(FieldError, match="needs critic='mqn'"):
        MQNCQRConfig(critic="iqn", penalty="location").validate()
    MQNCQRConfig(penalty="location").validate()
