"""The training workflow: resume, Ctrl-C, atomic checkpoints, plots, CLI errors, PointMass."""

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli

from mqncqr import train as train_module
from mqncqr.algos import get_algorithm
from mqncqr.cli import main
from mqncqr.evaluate import EVAL_KEYS
from mqncqr.provenance import source
from mqncqr.tasks import get_task
from mqncqr.train import (
    PROGRESS_COLUMNS,
    RunArgs,
    TrainingInterrupted,
    load_checkpoint,
    load_run,
    save_checkpoint,
    train,
)

TINY = dict(hidden=16, embed_dim=8, actor_hidden=16, n_quantiles=8, n_target_quantiles=8,
            n_risk_quantiles=8, batch_size=32, num_penalty_actions=2)
TINY_FLAGS = ["--hidden", "16", "--embed-dim", "8", "--actor-hidden", "16", "--n-quantiles",
              "8", "--n-target-quantiles", "8", "--n-risk-quantiles", "8", "--batch-size", "32",
              "--num-penalty-actions", "2"]


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def setup(dataset="two-paths", algo="mqn-cqr", steps=100, size=2000, **overrides):
    algo = get_algorithm(algo)
    task = get_task(dataset)
    config = dataclasses.replace(task.configure(algo.default_config()), **{**TINY, **overrides})
    run = RunArgs(algo=algo.name, dataset=dataset, steps=steps, scan_steps=25, eval_every=50,
                  eval_episodes=20, final_episodes=30, progress=False, checkpoint_every=25,
                  dataset_size=size)
    return algo, config, run, task.make_dataset(size, 0), task


def leaves(state):
    return [np.asarray(x) for x in jax.tree.leaves(state)]


def test_resume_after_interruption_gives_identical_parameters_and_logs(tmp_path, monkeypatch):
    algo, config, run, dataset, task = setup(steps=100)
    full, _ = train(algo, config, run, dataset, task, tmp_path / "full")

    # interrupt the second run with a real SIGINT after its second compiled call
    import mqncqr.train as train_module

    original = train_module.make_train_chunk
    calls = []

    def interrupting_chunk(*args, **kwargs):
        chunk = original(*args, **kwargs)

        def wrapped(*a):
            out = chunk(*a)
            calls.append(1)
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGINT)
            return out

        return wrapped

    monkeypatch.setattr(train_module, "make_train_chunk", interrupting_chunk)
    with pytest.raises(TrainingInterrupted, match="--resume --out"):
        train(algo, config, run, dataset, task, tmp_path / "part")
    monkeypatch.setattr(train_module, "make_train_chunk", original)
    _, loop = load_checkpoint(tmp_path / "part" / "checkpoints" / "last.msgpack",
                              algo.init(config, dataset.obs_dim, dataset.act_dim,
                                        jax.random.PRNGKey(0)))
    assert loop["step"] == 50
    assert [r["step"] for r in read_csv(tmp_path / "part" / "progress.csv")] == ["25", "50"]

    resumed, _ = train(algo, config, run, dataset, task, tmp_path / "part", resume=True)
    for a, b in zip(leaves(full), leaves(resumed), strict=True):
        np.testing.assert_array_equal(a, b)
    for name in ("progress.csv", "eval.csv"):
        assert read_csv(tmp_path / "full" / name) == read_csv(tmp_path / "part" / name), name
    first = json.loads((tmp_path / "full" / "summary.json").read_text())
    second = json.loads((tmp_path / "part" / "summary.json").read_text())
    assert first["final"] == second["final"] and first["best"] == second["best"]


def test_resume_cuts_rows_written_after_the_checkpoint(tmp_path, monkeypatch):
    """A crash between a log row and the next checkpoint: the extra rows are recomputed. The
    config.json keeps the code that started the run (None where it was not recorded) and adds
    the one that resumed it."""
    algo, config, run, dataset, task = setup(steps=50)
    run = dataclasses.replace(run, checkpoint_every=50, eval_every=0)
    longer = dataclasses.replace(run, steps=100)
    train(algo, config, longer, dataset, task, tmp_path / "full")
    assert json.loads((tmp_path / "full" / "config.json").read_text())["source"] == source()
    started, resumed = ({"mqncqr_version": "0.1.0", "commit": c * 40, "modified": False}
                        for c in "ab")
    monkeypatch.setattr(train_module, "this_source", lambda: started)
    train(algo, config, run, dataset, task, tmp_path / "a")
    header = read_csv(tmp_path / "a" / "progress.csv")[0]
    with open(tmp_path / "a" / "progress.csv", "a", newline="") as f:  # a stale row at 75
        f.write("75," + ",".join(["0"] * (len(header) - 1)) + "\n")
    monkeypatch.setattr(train_module, "this_source", lambda: resumed)
    train(algo, config, longer, dataset, task, tmp_path / "a", resume=True)
    assert read_csv(tmp_path / "a" / "progress.csv") == read_csv(tmp_path / "full" /
                                                                  "progress.csv")
    record = json.loads((tmp_path / "a" / "config.json").read_text())
    assert record["source"] == started and record["resumed_with_source"] == resumed
    del record["source"]  # a run made before runs recorded their code: not claimed by the resume
    (tmp_path / "a" / "config.json").write_text(json.dumps(record))
    train(algo, config, dataclasses.replace(run, steps=150), dataset, task, tmp_path / "a",
          resume=True)
    record = json.loads((tmp_path / "a" / "config.json").read_text())
    assert record["source"] is None and record["resumed_with_source"] == resumed


def test_resume_refuses_a_different_dataset(tmp_path):
    algo, config, run, dataset, task = setup(steps=25)
    train(algo, config, run, dataset, task, tmp_path / "r")
    other = task.make_dataset(2000, 1)
    with pytest.raises(ValueError, match="dataset differs"):
        train(algo, config, dataclasses.replace(run, steps=50), other, task, tmp_path / "r",
              resume=True)


KILLER = textwrap.dedent("""
    import sys
    import numpy as np
    from mqncqr.train import save_checkpoint
    path = sys.argv[1]
    i = 0
    while True:
        i += 1
        save_checkpoint(path, {"w": np.full(4_000_000, i, np.float32)}, {"step": i})
        print(i, flush=True)
""")


def test_checkpoint_killed_mid_write_is_never_unreadable(tmp_path):
    path = tmp_path / "last.msgpack"
    template = {"w": np.zeros(4_000_000, np.float32)}
    rng = np.random.default_rng(0)
    for trial in range(4):
        proc = subprocess.Popen([sys.executable, "-c", KILLER, str(path)],
                                stdout=subprocess.PIPE, text=True)
        proc.stdout.readline()  # at least one complete checkpoint exists
        time.sleep(rng.uniform(0.0, 0.3))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        state, loop = load_checkpoint(path, template)
        w = np.asarray(state["w"])
        assert (w == loop["step"]).all(), f"trial {trial}: a torn checkpoint"


def test_ctrl_c_saves_a_checkpoint_and_says_how_to_resume(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "mqncqr", "train", "--dataset", "two-paths", "--steps",
           "1000000", "--scan-steps", "20", "--eval-every", "0", "--no-progress",
           "--out", str(out), *TINY_FLAGS]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline:
        rows = (out / "progress.csv").read_text().count("\n") if (
            out / "progress.csv").exists() else 0
        if rows >= 3:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert f"mqncqr train --resume --out {out}" in err
    _, _, _, _, loop = load_run(out)
    steps = [int(r["step"]) for r in read_csv(out / "progress.csv")]
    assert loop["step"] == steps[-1] and loop["step"] % 20 == 0
    # the run continues from there with the saved configuration
    assert main(["train", "--resume", "--out", str(out), "--steps", str(loop["step"] + 20),
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == loop["step"] + 20
    assert [int(r["step"]) for r in read_csv(out / "progress.csv")][-1] == loop["step"] + 20


def test_unwritable_output_directory(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("keep")
    code, _, err = run_cli(["train", "--steps", "10", "--out", str(blocker / "run")], capsys)
    assert_one_line_error(code, err, "cannot create output directory")
    assert blocker.read_text() == "keep"


@pytest.mark.parametrize("argv, needle", [
    (["train", "--resume"], "--resume needs --out"),
    (["train", "--resume", "--out", "/nonexistent/run"], "nothing to resume"),
    (["train", "--resume", "--out", "x", "--risk", "neutral"], "only --steps and --no-progress"),
    (["evaluate", "/nonexistent/run"], "not found"),
    (["plot", "/nonexistent/run"], "not found"),
    (["plot"], "the following arguments are required"),
    (["evaluate", "x", "--episodes", "abc"], "invalid int value"),
    (["evaluate", "x", "--checkpoint", "middle"], "invalid choice"),
])
def test_resume_evaluate_plot_errors(argv, needle, capsys):
    code, _, err = run_cli(argv, capsys)
    assert_one_line_error(code, err, needle)


def test_resume_of_a_finished_run_with_fewer_steps_or_damaged_logs_is_refused(tmp_path,
                                                                              capsys):
    """... and a blocked output of `evaluate`: one-line errors that change nothing."""
    algo, config, run, dataset, task = setup(steps=50)
    out = tmp_path / "r"
    train(algo, config, run, dataset, task, out)
    before = (out / "summary.json").read_bytes()
    code, _, err = run_cli(["train", "--resume", "--out", str(out), "--steps", "25"], capsys)
    assert_one_line_error(code, err, "already at step 50")
    assert (out / "summary.json").read_bytes() == before
    config_before = (out / "config.json").read_bytes()
    for name, damaged in (("progress.csv", (out / "progress.csv").read_bytes() + b"abc,1,2\n"),
                          ("eval.csv", b"step,mean_return\n\xff\xfe,1\n")):
        kept = (out / name).read_bytes()
        (out / name).write_bytes(damaged)
        code, _, err = run_cli(["train", "--resume", "--out", str(out), "--steps", "75"], capsys)
        assert_one_line_error(code, err, f"{out / name} cannot be read to resume the run")
        assert (out / "config.json").read_bytes() == config_before  # not rewritten first
        (out / name).write_bytes(kept)
    (out / "evaluation.json").mkdir()  # where evaluate writes its file: any OSError
    code, _, err = run_cli(["evaluate", str(out), "--episodes", "2"], capsys)
    assert_one_line_error(code, err, "evaluation.json")


@pytest.fixture(scope="module")
def pointmass_runs(tmp_path_factory):
    """Short PointMass runs (seconds): MQN and IQN critics."""
    root = tmp_path_factory.mktemp("pm")
    out = {}
    for name in ("mqn-cqr", "iqn-cqr"):
        algo, config, run, dataset, task = setup("pointmass", name, steps=50, size=3000,
                                                 risk="cvar:0.1")
        train(algo, config, run, dataset, task, root / name)
        out[name] = root / name
    return out


def test_pointmass_run_has_every_spec7_file_and_column(pointmass_runs):
    out = pointmass_runs["mqn-cqr"]
    for name in ("config.json", "progress.csv", "eval.csv", "summary.json"):
        assert (out / name).is_file(), name
    assert (out / "checkpoints" / "last.msgpack").is_file()
    assert (out / "checkpoints" / "best.msgpack").is_file()
    assert any((out / "tb").iterdir())  # TensorBoard events beside the CSV
    rows = read_csv(out / "progress.csv")
    assert set(PROGRESS_COLUMNS) <= set(rows[0])
    for row in rows:
        for key in PROGRESS_COLUMNS:
            assert np.isfinite(float(row[key])), key
    assert all(float(r["crossing_ratio"]) == 0.0 for r in rows)
    iqn = read_csv(pointmass_runs["iqn-cqr"] / "progress.csv")
    assert any(float(r["crossing_ratio"]) > 0 for r in iqn)
    assert {"step", *EVAL_KEYS} <= set(read_csv(out / "eval.csv")[0])
    summary = json.loads((out / "summary.json").read_text())
    assert {"algo", "dataset", "risk", "steps", "seed", "final"} <= set(summary)
    assert summary["dataset"] == "pointmass" and set(EVAL_KEYS) <= set(summary["final"])
    assert len(summary["final_returns"]) == summary["final"]["episodes"]


def test_best_checkpoint_is_the_best_evaluation(pointmass_runs):
    out = pointmass_runs["mqn-cqr"]
    evals = read_csv(out / "eval.csv")
    scores = [float(r["worst_0.1_return"]) for r in evals]
    best = int(np.argmax(scores))
    _, _, _, _, loop = load_run(out, "best")
    assert loop["best_step"] == int(evals[best]["step"])
    assert loop["best_score"] == pytest.approx(scores[best])


def test_plot_writes_non_empty_pngs(pointmass_runs, tmp_path, capsys):
    code, out, err = run_cli(["plot", str(pointmass_runs["mqn-cqr"]),
                              str(pointmass_runs["iqn-cqr"]), "--out", str(tmp_path / "fig")],
                             capsys)
    assert code == 0, err
    names = sorted(p.name for p in (tmp_path / "fig").iterdir())
    for expected in ("learning_curves.png", "return_histogram.png", "z_tails.png",
                     "crossing_ratio.png", "quantiles.png"):
        assert expected in names
    assert sum(n.startswith("trajectories_") for n in names) == 2
    for path in (tmp_path / "fig").iterdir():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 1000


def test_a_checkpoint_that_does_not_fit_the_config_is_refused_by_name(tmp_path):
    path = tmp_path / "last.msgpack"
    save_checkpoint(path, {"kernel": np.zeros((4, 16), np.float32)}, {"step": 3})
    with pytest.raises(ValueError, match=r"last.msgpack: \['kernel'\] has shape \(4, 16\) but "
                                         r"the run's config.json implies \(4, 32\)"):
        load_checkpoint(path, {"kernel": np.zeros((4, 32), np.float32)})


def test_a_hand_edited_config_of_the_wrong_type_is_malformed(tmp_path):
    from mqncqr.train import read_run_config

    algo = get_algorithm("mqn-cqr")
    saved = {"algo": algo.name, "config": dataclasses.asdict(algo.default_config()),
             "run": dataclasses.asdict(RunArgs(steps=10)), "dataset": {"obs_dim": 3,
                                                                       "act_dim": 2}}
    (tmp_path / "config.json").write_text(json.dumps(saved))
    assert read_run_config(tmp_path)[2].steps == 10
    # a run evaluated never (--eval-every 0) has a last checkpoint but no best one
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "last.msgpack").write_bytes(b"")
    with pytest.raises(ValueError, match="the best checkpoint is saved at evaluations"):
        load_run(tmp_path, "best")
    saved["run"]["steps"] = "abc"
    (tmp_path / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="config.json is malformed"):
        read_run_config(tmp_path)


def test_atomic_writes_get_the_mode_a_plain_open_would_give(tmp_path):
    from mqncqr.io import write_json_atomic

    mask = os.umask(0o022)
    try:
        write_json_atomic(tmp_path / "a.json", {"x": 1})
        (tmp_path / "b.txt").write_text("plain")
    finally:
        os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "b.txt").stat().st_mode & 0o777 == 0o644


def test_a_study_s_figures_draw_each_entry_as_its_own_curve(tmp_path):
    """Two study entries of one algorithm, risk and dataset (a penalty study, say) are two
    curves, named by their labels; without labels they are one, named by the dataset file's
    name rather than its path."""
    from mqncqr.plots import RunRecord, _groups

    paths = []
    for name in ("a", "b"):
        path = tmp_path / name
        path.mkdir()
        (path / "config.json").write_text(json.dumps({
            "algo": "mqn-cqr", "config": {"risk": "cvar:0.1"},
            "run": {"dataset": "/data/hopper_medium-v5-official.hdf5", "seed": 0}}))
        paths.append(path)
    plain = [RunRecord(p) for p in paths]
    assert list(_groups(plain)) == ["mqn-cqr cvar:0.1 on hopper_medium-v5-official.hdf5"]
    labelled = [RunRecord(p, f"entry-{p.name}") for p in paths]
    assert list(_groups(labelled)) == ["entry-a", "entry-b"]
    # outside a study, runs of one label whose configurations differ are numbered apart
    (paths[1] / "config.json").write_text(json.dumps({
        "algo": "mqn-cqr", "config": {"risk": "cvar:0.1", "penalty": "cql"},
        "run": {"dataset": "/data/hopper_medium-v5-official.hdf5", "seed": 1}}))
    assert [name[-3:] for name in _groups([RunRecord(p) for p in paths])] == ["[1]", "[2]"]
