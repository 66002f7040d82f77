"""Two-paths (Fig. 1): closed forms, the data generator, and MQN-CQR end to end."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import optimised_compiles

from mqncqr.algos import get_algorithm
from mqncqr.envs.two_paths import TwoPaths, make_dataset, true_cvar, true_quantile
from mqncqr.evaluate import run_episodes
from mqncqr.fractions import fixed_fractions
from mqncqr.risk import RiskMeasure, estimate_risk
from mqncqr.tasks import get_task
from mqncqr.train import RunArgs, train

START = np.array([[1.0, 0.0, 0.0, 0.0]], np.float32)


@pytest.mark.parametrize("length", [0, 3])
@pytest.mark.parametrize("eta", [0.05, 0.1, 0.3, 1.0])
def test_closed_form_cvar_matches_the_quantile_function(length, eta):
    tau = (np.arange(200_000) + 0.5) / 200_000 * eta
    for path in (1, 2):
        numeric = true_quantile(path, tau, 0.99, length).mean()
        assert true_cvar(path, eta, 0.99, length) == pytest.approx(numeric, abs=1e-3)
    assert true_cvar(2, 0.1) == -20 and true_cvar(1, 0.1) == -5
    assert true_cvar(2, 1.0) == pytest.approx(-4.7)


@pytest.mark.parametrize("length", [0, 2])
def test_environment_returns_follow_the_closed_form(length):
    env = TwoPaths(length)
    for action, path in ((-0.3, 1), (0.3, 2)):
        returns, risky, lengths, _ = run_episodes(env, lambda obs, a=action: np.full(
            (len(obs), 1), a), 20_000, 0, length + 1)
        assert (lengths == length + 1).all()
        assert (risky > 0).all() == (path == 2)
        tail = np.mean(returns == -20.0)
        if path == 1:
            assert (returns == -5.0).all()
        else:  # binomial: 0.1 +- 5 standard deviations
            assert abs(tail - 0.1) < 5 * np.sqrt(0.09 / 20_000)
            assert set(np.unique(returns)) == {-20.0, -3.0}
        # discounted: the payoff, paid at step L, weighs gamma^L (true_quantile's scale)
        discounted, *_ = run_episodes(env, lambda obs, a=action: np.full((len(obs), 1), a),
                                      2000, 1, length + 1, gamma=0.9)
        np.testing.assert_allclose(
            np.unique(discounted), np.unique(true_quantile(path, [0.05, 0.5], 0.9, length)),
            rtol=1e-6)


def test_dataset_is_deterministic_and_covers_both_paths():
    a, b, c = make_dataset(3000, 7), make_dataset(3000, 7), make_dataset(3000, 8)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["rewards"], c["rewards"])
    risky = a["actions"][:, 0] >= 0
    assert 0.4 < risky.mean() < 0.6
    assert set(np.unique(a["rewards"][~risky])) == {-5.0}
    assert abs(np.mean(a["rewards"][risky] == -20) - 0.1) < 0.03
    assert (a["terminals"] == 1).all()


def test_multistep_dataset_links_episodes_and_pays_at_the_end():
    data = make_dataset(400, 0, length=3)
    obs, nxt, rew, term = (data[k] for k in ("observations", "next_observations", "rewards",
                                             "terminals"))
    starts = np.flatnonzero(obs[:, 0] == 1)
    assert (np.diff(starts) == 4).all()
    for i in starts[:-1]:
        np.testing.assert_array_equal(nxt[i:i + 3], obs[i + 1:i + 4])  # consecutive steps
        assert (rew[i:i + 3] == 0).all() and rew[i + 3] in (-5, -3, -20)
        assert term[i:i + 3].sum() == 0 and term[i + 3] == 1
        assert (rew[i + 3] == -5) == (data["actions"][i, 0] < 0)  # first action picks path


def _train_two_paths(risk, tmp_path_factory, name="mqn-cqr", steps=None, **overrides):
    algo, task = get_algorithm(name), get_task("two-paths")
    config = task.configure(algo.default_config())
    if hasattr(config, "risk"):
        config = dataclasses.replace(config, risk=risk)
    config = dataclasses.replace(config, **overrides)
    run = RunArgs(**dict(task.run_overrides, algo=algo.name, dataset=task.name, progress=False,
                         eval_every=0))
    run = dataclasses.replace(run, steps=steps or run.steps)
    out = tmp_path_factory.mktemp(f"{name}-{risk.replace(':', '')}") / "run"
    with optimised_compiles():  # thousands of updates: the compile pays for itself
        state, summary = train(algo, config, run, task.make_dataset(10_000, 0), task, out)
    return algo, config, state, summary, out


@pytest.fixture(scope="module")
def neutral_run(tmp_path_factory):
    return _train_two_paths("neutral", tmp_path_factory)


def _learned(algo, config, state, action):
    obs = jnp.asarray(np.repeat(START, 64, 0))
    act = jnp.full((64, 1), action)
    fixed = fixed_fractions(64, 32)
    z = np.asarray(algo.quantiles(config, state, obs, act, fixed))[:, 0]  # [2, 32]
    cvar = estimate_risk(config.critic_net, state.critic_params, obs, act,
                         RiskMeasure("cvar", 0.1), jax.random.PRNGKey(0), 32)
    return z, float(np.mean(cvar)), np.asarray(fixed.tau[0])


def check_both_return_distributions(run):
    """The learned Z of both paths against their closed forms (shared with
    test_two_paths_cvar.py): CVaR_0.1 near -20 and -5, quantiles within 1, monotone."""
    algo, config, state, _, _ = run
    z_risky, cvar_risky, tau = _learned(algo, config, state, 0.5)
    z_safe, cvar_safe, _ = _learned(algo, config, state, -0.5)
    assert abs(cvar_risky - (-20.0)) < 2.0, cvar_risky
    assert abs(cvar_safe - (-5.0)) < 1.0, cvar_safe
    for z, path in ((z_risky, 2), (z_safe, 1)):
        mae = np.abs(z - true_quantile(path, tau)[None]).mean(axis=1)
        assert (mae < 1.0).all(), (path, mae)
        assert (np.diff(z, axis=1) >= 0).all()  # monotone in tau


@pytest.mark.slow
def test_default_mqn_learns_both_return_distributions_risk_neutral(neutral_run):
    check_both_return_distributions(neutral_run)


@pytest.mark.slow
def test_neutral_policy_takes_the_risky_path(neutral_run):
    algo, config, state, summary, _ = neutral_run
    assert float(algo.act(config, state, jnp.asarray(START))[0, 0]) >= 0
    final = summary["final"]
    assert final["violation_ratio"] == 1.0
    assert abs(final["mean_return"] - (-4.7)) < 0.5
    assert final["worst_0.1_return"] < -18
