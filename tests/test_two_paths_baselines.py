"""Two-paths (Fig. 1): every baseline (docs/algorithm.md#baselines) trains end to end on the
same data.

A module of its own so that a parallel run (pytest-xdist, one module per worker) can put it
beside the MQN-CQR runs of test_two_paths.py and test_two_paths_cvar.py, the suite's two
longest fixtures.
"""

import csv

import jax.numpy as jnp
import numpy as np
import pytest
from test_two_paths import START, _train_two_paths

# The baselines on the same data and evaluation. O-RAAC's networks are shrunk here
# (VAE 64-64, perturbation 64-64 instead of 750-750 and 400-300) only to keep the suite fast;
# its batch is O-RAAC's 128. IQN-CQR (the MQN-CQR update with another
# critic) and BC only have to train end to end, so they get 600 updates instead of 3000.
BASELINES = {
    "cql-neutral": ("cql", "neutral", None, {}),
    "oraac-cvar": ("oraac", "cvar:0.1", None, dict(vae_hidden=(64, 64),
                                                   perturb_hidden=(64, 64), batch_size=128)),
    "iqn-cqr-cvar": ("iqn-cqr", "cvar:0.1", 600, {}),
    "bc": ("bc", "neutral", 600, {}),
}


@pytest.fixture(scope="module", params=list(BASELINES))
def baseline_run(request, tmp_path_factory):
    name, risk, steps, overrides = BASELINES[request.param]
    return request.param, _train_two_paths(risk, tmp_path_factory, name, steps, **overrides)


@pytest.mark.slow
def test_every_baseline_trains_end_to_end_and_risk_decides_the_path(baseline_run):
    label, (algo, config, state, summary, out) = baseline_run
    final = summary["final"]
    assert np.isfinite([final["mean_return"], final["worst_0.1_return"]]).all()
    assert final["episodes"] == 1000
    action = float(algo.act(config, state, jnp.asarray(START))[0, 0])
    if label == "cql-neutral":  # risk-neutral: the better mean, -4.7 against -5
        assert action >= 0 and final["violation_ratio"] == 1.0
    elif label == "oraac-cvar":  # CVaR_0.1: -5 against -20
        assert action < 0 and final["violation_ratio"] == 0.0
        assert final["worst_0.1_return"] == pytest.approx(-5.0)
    else:  # trained end to end: a valid action
        assert -1 <= action <= 1
    with open(out / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:9] == ["step", "critic_loss", "actor_loss", "crossing_ratio",
                                 "z_low", "z_mean", "z_high", "q_data", "q_random"]
    # what has no meaning for an algorithm is left empty, the rest is logged
    quantile_critic = label in ("oraac-cvar", "iqn-cqr-cvar")
    assert all((r["crossing_ratio"] != "") == quantile_critic for r in rows)
    assert all((r["q_data"] != "") == (label != "bc") for r in rows)
    assert all(r["actor_loss"] != "" for r in rows)
