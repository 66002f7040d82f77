"""The fused trainer and the run directory (docs/algorithm.md), on short Two-paths runs."""

import csv
import dataclasses
import json

import jax
import numpy as np
import pytest

from mqncqr.algos import get_algorithm
from mqncqr.algos.presets import apply_presets
from mqncqr.cli import main
from mqncqr.evaluate import EVAL_KEYS
from mqncqr.tasks import get_task
from mqncqr.train import PROGRESS_COLUMNS, RunArgs, make_train_chunk, train

TINY = dict(hidden=16, embed_dim=8, actor_hidden=16, n_quantiles=8, n_target_quantiles=8,
            n_risk_quantiles=8, batch_size=32, num_penalty_actions=2)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def short_run(tmp_path, name, algo="mqn-cqr", steps=100, **overrides):
    algo = get_algorithm(algo)
    task = get_task("two-paths")
    config = dataclasses.replace(task.configure(algo.default_config()), **{**TINY, **overrides})
    run = RunArgs(algo=algo.name, dataset="two-paths", dataset_size=2000, steps=steps,
                  scan_steps=25, eval_every=50, eval_episodes=20,
                  final_episodes=50, progress=False)
    dataset = task.make_dataset(2000, 0)
    return train(algo, config, run, dataset, task, tmp_path / name)


def test_run_directory_has_every_spec7_file_and_column(tmp_path):
    _, summary = short_run(tmp_path, "run", risk="cvar:0.1")
    out = tmp_path / "run"
    for name in ("config.json", "progress.csv", "eval.csv", "summary.json"):
        assert (out / name).is_file(), name
    assert (out / "checkpoints" / "last.msgpack").stat().st_size > 0
    rows = read_csv(out / "progress.csv")
    assert len(rows) == 4 and [int(r["step"]) for r in rows] == [25, 50, 75, 100]
    assert set(PROGRESS_COLUMNS) <= set(rows[0])
    assert all(float(r["crossing_ratio"]) == 0.0 for r in rows)  # MQN never crosses
    evals = read_csv(out / "eval.csv")
    assert [int(r["step"]) for r in evals] == [50, 100]
    assert {"step", *EVAL_KEYS} <= set(evals[0])
    saved = json.loads((out / "summary.json").read_text())
    assert saved == json.loads(json.dumps(summary))
    assert {"algo", "dataset", "risk", "steps", "seed", "final"} <= set(saved)
    assert set(EVAL_KEYS) <= set(saved["final"])
    assert saved["risk"] == "cvar:0.1" and saved["steps"] == 100
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["risk"] == "cvar:0.1" and config["run"]["steps"] == 100


def test_iqn_critic_crosses_somewhere(tmp_path):
    short_run(tmp_path, "iqn", algo="iqn-cqr", steps=50)
    rows = read_csv(tmp_path / "iqn" / "progress.csv")
    assert any(float(r["crossing_ratio"]) > 0 for r in rows)


def test_same_seed_same_numbers(tmp_path):
    short_run(tmp_path, "a", steps=50)
    short_run(tmp_path, "b", steps=50)
    for name in ("progress.csv", "eval.csv"):
        assert read_csv(tmp_path / "a" / name) == read_csv(tmp_path / "b" / name)


def test_cql_penalty_with_lagrange_stays_bounded(tmp_path):
    """The default Lagrange form (docs/algorithm.md#the-cqr-penalty) keeps a short run finite
    and bounded."""
    _, summary = short_run(tmp_path, "cql", steps=500, penalty="cql", min_z_weight=10.0,
                           lagrange_threshold=10.0)
    rows = read_csv(tmp_path / "cql" / "progress.csv")
    for r in rows:
        for key in ("critic_loss", "cql_gap", "alpha_prime", "z_low", "z_high"):
            assert np.isfinite(float(r[key])), key
        # returns lie in [-20, 0]; a runaway penalty drives quantiles far outside
        assert -200 < float(r["z_low"]) <= float(r["z_high"]) < 200
        assert float(r["alpha_prime"]) < 1e3


def test_fused_chunk_compiles_once(tmp_path):
    algo = get_algorithm("mqn-cqr")
    task = get_task("two-paths")
    config = dataclasses.replace(task.configure(algo.default_config()), **TINY)
    dataset = task.make_dataset(500, 0)
    state = algo.init(config, dataset.obs_dim, dataset.act_dim, jax.random.PRNGKey(0))
    chunk = make_train_chunk(algo, config, 5)
    data = jax.device_put(dataset.as_batch())
    state, metrics = chunk(state, data, jax.random.PRNGKey(1))
    state, metrics = chunk(state, data, jax.random.PRNGKey(2))
    assert chunk._cache_size() == 1
    assert int(state.step) == 10
    assert all(np.isfinite(float(v)) for v in metrics.values())


def test_cli_train_writes_run_and_prints_summary(tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(["train", "--steps", "20", "--scan-steps", "10", "--hidden", "16",
                 "--embed-dim", "8", "--actor-hidden", "16", "--n-quantiles", "8",
                 "--batch-size", "32", "--final-episodes", "20", "--no-progress",
                 "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "worst-0.1" in printed and str(out) in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["risk"] == "cvar:0.1"  # the front door is risk-averse
    assert summary["algo"] == "mqn-cqr" and summary["dataset"] == "pointmass"
    assert (out / "trajectories.png").stat().st_size > 1000  # the picture of the policy
    assert "trajectories.png" in printed
    # resuming a finished run has nothing to do: one line, and its files are left alone
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    code = main(["train", "--resume", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "finished at step 20" in err and len(err.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_presets_apply_in_order_and_reject_unknown():
    config = get_algorithm("mqn-cqr").default_config()
    released = apply_presets(config, ["released"])
    assert (released.anchor, released.gap_weight, released.nonneg) == ("bottom", "count", "relu")
    task = apply_presets(released, ["walker2d-medium-replay-cvar0.1"])
    assert task.actor_lr == 3e-6 and task.risk == "cvar:0.1" and task.anchor == "bottom"
    with pytest.raises(ValueError, match="unknown preset"):
        apply_presets(config, ["nope"])
    # the CQL baseline takes a task's row (the released code's per-task settings) from its
    # neutral preset; it has no risk
    cql = apply_presets(get_algorithm("cql").default_config(), ["hopper-medium-neutral"])
    assert (cql.min_z_weight, cql.lagrange_threshold, cql.actor_lr) == (10.0, 10.0, 3e-5)
    with pytest.raises(ValueError, match=r"sets \['risk'\]"):
        apply_presets(get_algorithm("cql").default_config(), ["hopper-medium-cvar0.1"])


@pytest.mark.parametrize("order", [["released-code", "walker2d-medium-replay-cvar0.1"],
                                   ["walker2d-medium-replay-cvar0.1", "released-code"]])
def test_released_code_preset_ties_the_temperature_to_the_actor(order):
    """The released code starts a learned temperature at 1 and steps it at the actor's rate
    (alpha_lr None), whichever task row comes with it and in either order; a fixed one stays
    at `alpha`; the defaults are untouched."""
    from mqncqr.algos import mqn_cqr

    default = get_algorithm("mqn-cqr").default_config()
    config = apply_presets(default, order)
    assert (config.alpha_init, config.alpha_lr, config.alpha, config.actor_lr) == (
        1.0, None, default.alpha, 3e-6)
    assert (config.layer_norm_eps, config.tanh_log_prob_eps, config.temperature_first) == (
        1e-5, 1e-6, True)
    assert (default.layer_norm_eps, default.tanh_log_prob_eps, default.alpha_init,
            default.temperature_first) == (1e-6, 0.0, None, False)
    state = mqn_cqr.init(config, 3, 2, jax.random.PRNGKey(0))
    assert float(state.log_alpha) == 0.0
    alpha_tx = mqn_cqr._optimizers(config)[2]  # one Adam step of a unit gradient: -lr
    step, _ = alpha_tx.update(jax.numpy.ones(()), alpha_tx.init(jax.numpy.zeros(())))
    assert float(step) == pytest.approx(-3e-6, rel=1e-4)


def test_evaluate_command_reloads_the_checkpoint(tmp_path, capsys):
    _, summary = short_run(tmp_path, "ev", steps=50, risk="cvar:0.1")
    out = tmp_path / "ev"
    assert main(["evaluate", str(out), "--episodes", "30"]) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((out / "evaluation.json").read_text())
    assert printed == saved and saved["episodes"] == 30
    assert set(EVAL_KEYS) <= set(saved)
    # the reloaded policy is the trained one: the same path as the final evaluation
    assert saved["violation_ratio"] == summary["final"]["violation_ratio"]


def test_evaluate_errors_are_one_line(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert "not found" in err and "Traceback" not in err
    broken = tmp_path / "broken"
    (broken / "checkpoints").mkdir(parents=True)
    (broken / "config.json").write_text("{not json")
    (broken / "checkpoints" / "last.msgpack").write_bytes(b"\\x00")
    assert main(["evaluate", str(broken)]) == 2
    assert "malformed" in capsys.readouterr().err


@pytest.mark.parametrize("rate,text", [(0.48, "2.1 s/update"), (1.0, "1.0 updates/s"),
                                       (9.96, "10.0 updates/s"), (19.4, "19 updates/s"),
                                       (0.0, "no updates yet")])
def test_rates_below_one_update_per_second_read_as_seconds_per_update(rate, text):
    from mqncqr.train import format_rate

    assert format_rate(rate) == text


@pytest.mark.parametrize("seconds,text", [(42, "42 s"), (600, "10 min"), (7200, "2.0 h"),
                                          (14 * 86400, "14.0 days")])
def test_durations_read_in_the_unit_that_fits(seconds, text):
    from mqncqr.train import format_duration

    assert format_duration(seconds) == text


def test_the_run_announces_its_duration_once_it_is_more_than_a_minute(capsys):
    from mqncqr.train import RunArgs, _announce_duration

    run = RunArgs(steps=20_000)
    _announce_duration(run, [(100.0, 250), (110.0, 500)], None)  # 25 updates/s
    err = capsys.readouterr().err
    assert "25 updates/s: the remaining 19500 updates take about 13 min" in err
    _announce_duration(RunArgs(steps=1000), [(100.0, 250), (101.0, 500)], None)  # 20 s left
    assert capsys.readouterr().err == ""
