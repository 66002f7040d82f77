"""Two-paths (Fig. 1): MQN-CQR end to end under CVaR_0.1.

A module of its own, apart from the risk-neutral run of test_two_paths.py, so that a parallel
run (pytest-xdist, one module per worker) trains the two beside each other: each takes
minutes, the suite's longest fixtures.
"""

import jax.numpy as jnp
import pytest
from test_two_paths import START, _train_two_paths, check_both_return_distributions


@pytest.fixture(scope="module")
def cvar_run(tmp_path_factory):
    return _train_two_paths("cvar:0.1", tmp_path_factory)


@pytest.mark.slow
def test_default_mqn_learns_both_return_distributions_under_cvar(cvar_run):
    check_both_return_distributions(cvar_run)


@pytest.mark.slow
def test_cvar_policy_takes_the_safe_path(cvar_run):
    algo, config, state, summary, _ = cvar_run
    assert float(algo.act(config, state, jnp.asarray(START))[0, 0]) < 0
    final = summary["final"]
    assert final["violation_ratio"] == 0.0
    assert final["worst_0.1_return"] == pytest.approx(-5.0)
