"""`--wandb`: the TensorBoard scalars and the summary mirrored to Weights & Biases, offline.

The real wandb runs in offline mode (no account, no network); its run files in RUN_DIR/wandb
are read back record by record (the leveldb-style log of protobuf records W&B writes).
"""

import csv
import dataclasses
import json
import sys
from pathlib import Path

import pytest

from mqncqr.algos import get_algorithm
from mqncqr.cli import main
from mqncqr.tasks import get_task
from mqncqr.train import RunArgs, train, train_seeds

pytest.importorskip("wandb")
from wandb.proto import wandb_internal_pb2  # noqa: E402

BC = dict(actor_hidden=16, batch_size=32)
RUN = dict(algo="bc", dataset="two-paths", dataset_size=2000, steps=50, scan_steps=25,
           eval_every=25, eval_episodes=5, final_episodes=10, progress=False)


@pytest.fixture(autouse=True)
def offline(monkeypatch, tmp_path):
    """W&B offline and silent, its own folders in the test's tmp."""
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    for name in ("WANDB_DIR", "WANDB_CACHE_DIR", "WANDB_CONFIG_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(name, str(tmp_path / "wandb-home"))
    monkeypatch.delenv("WANDB_API_KEY", raising=False)


def tiny(out, **run):
    algo, task = get_algorithm("bc"), get_task("two-paths")
    config = dataclasses.replace(task.configure(algo.default_config()), **BC)
    return algo, config, RunArgs(**{**RUN, **run}), task.make_dataset(2000, 0), task


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def records(path):
    """The protobuf records of a .wandb file: blocks of 32 KiB, each record's pieces behind
    a 7-byte header (CRC32, length, type: 1 whole, 2 first, 3 middle, 4 last)."""
    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, block, piece = 7, 32768, b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # the rest of a block too short for a header: padding
            pos += block - pos % block
            continue
        length, kind = int.from_bytes(data[pos + 4:pos + 6], "little"), data[pos + 6]
        piece += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(piece)
            piece = b""
            yield record


def offline_runs(run_dir):
    """Per offline segment, oldest first: (run id, name, group, config, history rows by step,
    summary, exit code)."""
    found = []
    for folder in sorted((run_dir / "wandb").glob("offline-run-*")):
        (file,) = folder.glob("run-*.wandb")
        run, history, summary, code = None, {}, {}, None
        for record in records(file):
            kind = record.WhichOneof("record_type")
            if kind == "run":
                run = record.run
            elif kind == "history":
                row = {"/".join(i.nested_key) or i.key: json.loads(i.value_json)
                       for i in record.history.item}
                history[row["_step"]] = row
            elif kind == "exit":
                code = record.exit.exit_code
            elif kind == "summary":
                summary.update({"/".join(u.nested_key) or u.key: json.loads(u.value_json)
                                for u in record.summary.update})
        config = {u.key: json.loads(u.value_json) for u in run.config.update}
        found.append((run.run_id, run.display_name, run.run_group, config, history, summary,
                      code))
    return found


def assert_mirrors(run_dir, history, steps):
    """The W&B history holds progress.csv's and eval.csv's numbers at `steps`."""
    progress = {int(r["step"]): r for r in read_csv(run_dir / "progress.csv")}
    evals = {int(r["step"]): r for r in read_csv(run_dir / "eval.csv")}
    assert sorted(history) == steps
    for step in steps:
        assert history[step]["train/actor_loss"] == pytest.approx(
            float(progress[step]["actor_loss"]), rel=1e-6)
        assert history[step]["eval/mean_return"] == pytest.approx(
            float(evals[step]["mean_return"]), rel=1e-6)
        assert history[step]["eval/worst_0.1_return"] == pytest.approx(
            float(evals[step]["worst_0.1_return"]), rel=1e-6)


def test_offline_run_mirrors_scalars_and_summary_and_resume_continues_it(tmp_path, capsys):
    out = tmp_path / "run"
    algo, config, run, dataset, task = tiny(out, wandb=True, wandb_project="test")
    _, summary = train(algo, config, run, dataset, task, out)
    run_id = (out / "wandb" / "run-id").read_text().strip()
    ((got_id, name, group, saved, history, final, code),) = offline_runs(out)
    assert (got_id, name, group, code) == (run_id, "run", "", 0)
    record = json.loads((out / "config.json").read_text())
    assert saved["algo"] == "bc" and saved["run"] == record["run"] and saved["run"]["wandb"]
    assert saved["config"] == record["config"]
    assert_mirrors(out, history, [25, 50])
    assert final["final"] == summary["final"] and final["seed"] == summary["seed"]
    assert final["best"] == summary["best"]
    # --resume (the flag is in config.json) continues the same W&B run in a new segment
    assert main(["train", "--resume", "--out", str(out), "--steps", "100"]) == 0
    assert "W&B" not in capsys.readouterr().err
    segments = offline_runs(out)
    assert [s[0] for s in segments] == [run_id, run_id]
    assert_mirrors(out, segments[1][4], [75, 100])
    assert segments[1][5]["steps"] == 100


def test_vmapped_seeds_get_a_wandb_run_each(tmp_path):
    root = tmp_path / "seeds"
    algo, config, run, dataset, task = tiny(root, wandb=True, steps=25)
    runs = [dataclasses.replace(run, seed=s, out=str(root / f"seed{s}")) for s in (0, 1)]
    train_seeds(algo, config, runs, dataset, task, [r.out for r in runs])
    found = [offline_runs(root / f"seed{s}") for s in (0, 1)]
    assert [len(f) for f in found] == [1, 1]
    (a, b) = (f[0] for f in found)
    assert a[0] != b[0] and (a[1], b[1]) == ("seed0", "seed1") and a[2] == b[2] == "seeds"
    assert (a[3]["run"]["seed"], b[3]["run"]["seed"]) == (0, 1)
    for s, segment in zip((0, 1), (a, b), strict=True):
        assert_mirrors(root / f"seed{s}", segment[4], [25])
        assert segment[5]["seed"] == s
    assert a[4][25]["train/actor_loss"] != b[4][25]["train/actor_loss"]


def test_without_wandb_the_flag_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` raises ImportError
    out = tmp_path / "run"
    code = main(["train", "--algo", "bc", "--dataset", "two-paths", "--dataset-size", "2000",
                 "--steps", "25", "--no-progress", "--out", str(out), "--wandb"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.strip().splitlines() == [
        "mqncqr: error: wandb is not installed: pip install 'mqncqr[wandb]'"]
    assert not out.exists()


def test_flag_off_imports_no_wandb(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # any import of it would fail the run
    out = tmp_path / "run"
    algo, config, run, dataset, task = tiny(out)
    train(algo, config, run, dataset, task, out)
    assert (out / "summary.json").is_file() and not (out / "wandb").exists()


@pytest.mark.parametrize("where", ["init", "log", "finish"])
def test_a_wandb_failure_is_one_line_and_the_run_goes_on(tmp_path, monkeypatch, capsys,
                                                          where):
    import wandb
    from wandb.sdk.wandb_run import Run

    def fail(*args, **kwargs):
        raise RuntimeError("no network\nat all")

    target = {"init": (wandb, "init"), "log": (Run, "log"), "finish": (Run, "finish")}[where]
    monkeypatch.setattr(*target, fail)
    out = tmp_path / "run"
    algo, config, run, dataset, task = tiny(out, wandb=True)
    _, summary = train(algo, config, run, dataset, task, out)
    warnings = [line for line in capsys.readouterr().err.splitlines() if "W&B" in line]
    assert warnings == ["mqncqr: warning: W&B failed (RuntimeError: no network at all); the "
                        "run goes on without it, its own logs are kept"]
    assert json.loads((out / "summary.json").read_text()) == summary
    assert [int(r["step"]) for r in read_csv(out / "progress.csv")] == [25, 50]
    assert [int(r["step"]) for r in read_csv(out / "eval.csv")] == [25, 50]


def test_a_training_error_ends_the_wandb_run_as_failed(tmp_path, monkeypatch):
    import mqncqr.train

    def broken(*args, **kwargs):
        raise RuntimeError("the env broke")

    monkeypatch.setattr(mqncqr.train, "evaluate", broken)
    out = tmp_path / "run"
    algo, config, run, dataset, task = tiny(out, wandb=True)
    with pytest.raises(RuntimeError, match="the env broke"):
        train(algo, config, run, dataset, task, out)
    ((_, _, _, _, history, _, code),) = offline_runs(out)
    assert code == 1 and history[25]["train/actor_loss"] == pytest.approx(
        float(read_csv(out / "progress.csv")[0]["actor_loss"]), rel=1e-6)


def test_compare_passes_the_run_setting_to_every_run(tmp_path):
    from mqncqr.compare import plan_study
    from mqncqr.study import cli_study

    study = cli_study(["bc", "cql"], "two-paths", "cvar:0.1", [0, 1], 25, None, None, (),
                      ("run.wandb=true", "run.wandb_project=study"))
    planned = plan_study(study, tmp_path / "cmp")
    assert len(planned) == 4
    assert {(p.run.wandb, p.run.wandb_project) for p in planned} == {(True, "study")}


def test_compare_restarts_a_wandb_run_stopped_before_its_first_checkpoint(tmp_path):
    import shutil

    from mqncqr.compare import plan_study, run_study, status
    from mqncqr.study import cli_study

    study = cli_study(["bc"], "two-paths", "cvar:0.1", [0], 25, None, None, (),
                      ("run.wandb=true",))
    run_study(study, tmp_path / "cmp", progress=False, log=lambda _: None)
    (planned,) = plan_study(study, tmp_path / "cmp", progress=False)
    run_dir = Path(planned.run.out)
    assert (run_dir / "wandb").is_dir() and status(planned) == "done"
    # what a run leaves when stopped before its first checkpoint: its logs and W&B folder
    (run_dir / "summary.json").unlink()
    shutil.rmtree(run_dir / "checkpoints")
    assert status(planned) == "new" and not run_dir.exists()
