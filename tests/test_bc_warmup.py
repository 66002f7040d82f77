"""The actor's behaviour-cloning warm start (`bc_warmup_steps`, CQL's and the release's
`policy_eval_start`) in CQL and MQN-CQR: during it the actor's loss is the entropy cost minus
the dataset actions' log-likelihood (checked against NumPy) and ignores the critic; after it
the update is exactly the update without a warm start."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_batch
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.algos import cql, mqn_cqr
from mqncqr.algos.common import warm_start_actor_loss
from mqncqr.data.dataset import Batch
from mqncqr.networks import TanhGaussianActor

OBS_DIM, ACT_DIM, BATCH = 3, 2, 8
TINY = {
    "cql": (cql, cql.CQLConfig(hidden=16, q_layers=2, actor_hidden=16, batch_size=BATCH,
                               num_penalty_actions=2, learn_alpha=False, alpha=1e-6,
                               diagnostics_batch=0)),
    "mqn-cqr": (mqn_cqr, mqn_cqr.MQNCQRConfig(hidden=16, embed_dim=8, actor_hidden=16,
                                              n_quantiles=4, n_target_quantiles=4,
                                              n_risk_quantiles=4, batch_size=BATCH,
                                              num_penalty_actions=2, grid_size=2,
                                              learn_alpha=False, alpha=1e-6,
                                              diagnostics_batch=0)),
}


def _batch(seed: int) -> Batch:
    return random_batch(seed, BATCH, OBS_DIM, ACT_DIM, action_bound=0.95)  # atanh finite


def _log_likelihood_numpy(mean, log_std, actions) -> float:
    """mean over the batch of log pi(a|s) of a tanh-Gaussian, in float64."""
    mean, log_std, a = (np.asarray(x, np.float64) for x in (mean, log_std, actions))
    u = np.arctanh(a)
    std = np.exp(log_std)
    gauss = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    return float(np.mean(np.sum(gauss - np.log(1.0 - a**2), axis=-1)))


@pytest.fixture(scope="module", params=sorted(TINY))
def algo(request):
    module, config = TINY[request.param]
    step = {w: jax.jit(lambda s, b, k, w=w: module.update(
        dataclasses.replace(config, bc_warmup_steps=w), s, b, k)) for w in (0, 3)}
    return module, config, step


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_warm_up_loss_is_the_dataset_log_likelihood(algo, seed):
    module, config, step = algo
    state = module.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(seed))
    batch = _batch(seed)
    _, metrics = step[3](state, batch, jax.random.PRNGKey(seed + 1))
    mean, log_std = TanhGaussianActor(ACT_DIM, config.actor_hidden).apply(state.actor_params,
                                                                          batch.obs)
    # alpha = 1e-6: the entropy cost is negligible beside the log-likelihood
    np.testing.assert_allclose(float(metrics["actor_loss"]),
                               -_log_likelihood_numpy(mean, log_std, batch.actions),
                               rtol=1e-4, atol=1e-4)


def test_warm_up_actor_ignores_the_critic(algo):
    module, config, step = algo
    state = module.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    other = module.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(1))
    swapped = state.replace(critic_params=other.critic_params,
                            target_critic_params=other.target_critic_params)
    batch, key = _batch(0), jax.random.PRNGKey(2)
    leaves = lambda s: jax.tree.leaves(s.actor_params)  # noqa: E731
    warm = [step[3](s, batch, key)[0] for s in (state, swapped)]
    for x, y in zip(leaves(warm[0]), leaves(warm[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    cold = [step[0](s, batch, key)[0] for s in (state, swapped)]
    assert any(not np.array_equal(x, y) for x, y in zip(leaves(cold[0]), leaves(cold[1]),
                                                        strict=True))


def test_after_the_warm_up_the_update_is_the_plain_one(algo):
    module, config, step = algo
    state = module.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    state = state.replace(step=jnp.asarray(3, jnp.int32))  # the first update after it
    batch, key = _batch(1), jax.random.PRNGKey(4)
    (warm, warm_metrics), (plain, plain_metrics) = (step[w](state, batch, key) for w in (3, 0))
    for x, y in zip(jax.tree.leaves(warm), jax.tree.leaves(plain), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-9)
    assert float(warm_metrics["actor_loss"]) == pytest.approx(float(plain_metrics["actor_loss"]),
                                                              rel=1e-6)


def test_no_warm_up_is_the_entropy_cost_minus_the_objective():
    args = [jnp.asarray(v, jnp.float32) for v in (0.3, 2.0)]
    zeros = jnp.zeros((BATCH, ACT_DIM))
    assert float(warm_start_actor_loss(0, 0, *args, zeros, zeros, zeros)) == pytest.approx(-1.7)


def test_negative_warm_up_is_refused():
    for module, config in TINY.values():
        with pytest.raises(ValueError, match="bc_warmup_steps"):
            module.init(dataclasses.replace(config, bc_warmup_steps=-1), OBS_DIM, ACT_DIM,
                        jax.random.PRNGKey(0))
