"""CODAC's draw of the penalty's fraction for an IQN critic (`penalty_fraction_per_state`,
docs/algorithm.md#the-cqr-penalty): one index per update into the prediction's sorted sets,
each state reading its own set's fraction there (`distributional/codac.py` of
JasonMa2016/CODAC); the gap computed with it against NumPy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.algos import mqn_cqr
from mqncqr.algos.mqn_cqr import Batch, MQNCQRConfig
from mqncqr.fractions import iqn_fractions

OBS, ACT, BATCH, N, M = 3, 2, 16, 8, 6
TINY = dict(critic="iqn", hidden=16, embed_dim=8, actor_hidden=16, n_quantiles=N,
            n_target_quantiles=N, n_risk_quantiles=N, batch_size=BATCH, num_penalty_actions=2)
CODAC = MQNCQRConfig(**TINY, penalty_fraction_per_state=True)


def _draw(config, seed):
    pred = iqn_fractions(jax.random.PRNGKey(seed), BATCH, N)
    fractions, index = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(seed + 1), pred,
                                                (BATCH, M))
    return np.asarray(pred.tau), fractions, index


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_each_state_reads_its_own_prediction_fraction_at_one_index(seed):
    pred, fractions, index = _draw(CODAC, seed)
    tau = np.asarray(fractions.tau)
    assert tau.shape == (BATCH, 1, 1) and index == 0 and not fractions.full
    hits = [j for j in range(N) if (tau[:, 0, 0] == pred[:, j]).all()]
    assert len(hits) == 1  # one index, each state's own set's fraction there
    assert np.unique(tau).size == BATCH  # the states' sets are drawn independently
    shared = np.asarray(_draw(MQNCQRConfig(**TINY), seed)[1].tau)
    assert shared.shape == (1, 1, 1)  # the default: one tau_c ~ U(0, 1) for the batch


def test_the_index_is_uniform_over_the_set():
    draws = jax.jit(jax.vmap(lambda k: mqn_cqr.penalty_fraction(
        CODAC, k, mqn_cqr.Fractions(jnp.broadcast_to(jnp.arange(N, dtype=jnp.float32),
                                                     (BATCH, N)), jnp.ones((BATCH, N))),
        (BATCH, M))[0].tau))(jax.random.split(jax.random.PRNGKey(0), 4000))
    index = np.asarray(draws)[:, :, 0, 0]  # the set 0..N-1: its fraction is its index
    assert (index == index[:, :1]).all()
    counts = np.bincount(index[:, 0].astype(int), minlength=N)
    assert counts.size == N and np.abs(counts / 4000 - 1 / N).max() < 0.025


def _layer_norm(x, p, eps=1e-6):
    mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _iqn_numpy(params, obs, act, tau):
    """The project's IQN (`networks.QuantileTrunk`) in float64 for one member: obs [..., S],
    act [..., A], tau [..., N] -> [..., N]."""
    p = params["QuantileTrunk_0"]
    dense = lambda name, x: x @ p[name]["kernel"] + p[name]["bias"]  # noqa: E731
    psi = np.maximum(_layer_norm(dense("Dense_0", np.concatenate([obs, act], -1)),
                                 p["LayerNorm_0"]), 0)  # [..., H]
    cos = np.cos(np.pi * np.arange(1, p["Dense_1"]["kernel"].shape[0] + 1) * tau[..., None])
    phi = 1 / (1 + np.exp(-_layer_norm(dense("Dense_1", cos), p["LayerNorm_1"])))  # [..., N, H]
    h = np.maximum(_layer_norm(dense("Dense_2", psi[..., None, :] * phi), p["LayerNorm_2"]), 0)
    return dense("Dense_3", h)[..., 0]


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_the_gap_with_per_state_fractions_matches_numpy(seed):
    """gap_k = mean_s logsumexp_m (Z_k(s, a_m, tau_c(s)) - log q(a_m)) - mean_(s, i)
    Z_k(s, a, tau_i(s)), with each state's own tau_c(s)."""
    critic = CODAC.critic_net
    params = critic.init(jax.random.PRNGKey(seed % 997), OBS, ACT)
    rng = np.random.default_rng(seed)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    obs, act = f32(rng.standard_normal((BATCH, OBS))), f32(rng.uniform(-1, 1, (BATCH, ACT)))
    ood, logq = f32(rng.uniform(-1, 1, (BATCH, M, ACT))), f32(rng.standard_normal((BATCH, M)))
    pred = iqn_fractions(jax.random.PRNGKey(seed), BATCH, N)
    fractions, index = mqn_cqr.penalty_fraction(CODAC, jax.random.PRNGKey(seed + 1), pred,
                                                (BATCH, M))

    @jax.jit
    def gaps(params, fractions):
        z_data = critic.quantiles(params, obs, act, pred)  # [E, B, N]
        batch = Batch(obs=obs, actions=act, rewards=None, next_obs=None, dones=None)
        return mqn_cqr.penalty_gaps(CODAC, critic, params, batch, z_data,
                                    (ood, logq, fractions, index))

    got = np.asarray(gaps(params, fractions))
    tau_c = np.asarray(fractions.tau, np.float64)[:, 0, 0]  # [B]
    for k in range(2):
        p = jax.tree.map(lambda x, k=k: np.asarray(x[k], np.float64), params)["params"]
        z_ood = _iqn_numpy(p, np.broadcast_to(obs[:, None], (BATCH, M, OBS)), ood,
                           np.broadcast_to(tau_c[:, None, None], (BATCH, M, 1)))[..., 0]
        x = z_ood - logq
        top = x.max(-1, keepdims=True)
        lse = (top + np.log(np.exp(x - top).sum(-1, keepdims=True)))[..., 0]  # [B]
        data = _iqn_numpy(p, obs, act, np.asarray(pred.tau, np.float64))  # [B, N]
        np.testing.assert_allclose(got[k], lse.mean() - data.mean(), rtol=1e-5, atol=1e-5)


def test_an_update_with_per_state_fractions_runs_and_an_mqn_is_refused():
    state = mqn_cqr.init(CODAC, OBS, ACT, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    batch = mqn_cqr.Batch(obs=f32(rng.standard_normal((BATCH, OBS))),
                          actions=f32(rng.uniform(-1, 1, (BATCH, ACT))),
                          rewards=f32(rng.standard_normal(BATCH)),
                          next_obs=f32(rng.standard_normal((BATCH, OBS))),
                          dones=f32(rng.uniform(size=BATCH) < 0.2))
    _, metrics = jax.jit(lambda s, b, k: mqn_cqr.update(CODAC, s, b, k))(
        state, batch, jax.random.PRNGKey(1))
    assert all(np.isfinite(float(v)) for v in metrics.values())
    mqn = MQNCQRConfig(**dict(TINY, critic="mqn"), penalty_fraction_per_state=True)
    with pytest.raises(ValueError, match="penalty_fraction_per_state"):
        _draw(mqn, 0)
