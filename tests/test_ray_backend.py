"""`mqncqr compare --backend ray`: on a local Ray instance of 2 CPUs, the same runs and merged
results as the local backend; a trial that fails is reported (one line) while the others'
results are written; finished trials are not trained again."""

from __future__ import annotations

import json
import logging
import sys

import pytest

ray = pytest.importorskip("ray")

from conftest import assert_one_line_error, optimised_compiles, run_cli  # noqa: E402

from mqncqr.compare import run_study  # noqa: E402
from mqncqr.ray_backend import MISSING, RayBackend  # noqa: E402
from mqncqr.study import load_study  # noqa: E402
from mqncqr.train import RunDirLock  # noqa: E402

STUDY = """
seeds = [0, 1]
steps = 40
[run]
eval_every = 20
eval_episodes = 5
final_episodes = 10
scan_steps = 20
[[datasets]]
name = "tp"
path = "two-paths"
[[algos]]
algo = "bc"
set = { actor_hidden = 16, batch_size = 32 }
[[algos]]
algo = "bc"
label = "bc-small"
set = { actor_hidden = 8, batch_size = 16 }
"""
# JAX's warning when ray.init starts its processes (they exec at once)
pytestmark = pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
CELLS = [f"{label}-seed{seed}" for label in ("bc", "bc-small") for seed in (0, 1)]


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def both(tmp_path_factory, local_ray):
    """The study trained by each backend, compiled as users' programs are: the suite's
    faster compile options are given to this process's compilations alone (conftest), while
    a Ray worker takes this process's JAX settings and XLA_* variables."""
    tmp = tmp_path_factory.mktemp("ray")
    (tmp / "study.toml").write_text(STUDY)
    study = load_study(tmp / "study.toml")
    logs = {"local": [], "ray": []}
    with optimised_compiles():
        local = run_study(study, tmp / "local", progress=False, log=logs["local"].append)
        remote = run_study(study, tmp / "ray", progress=False, log=logs["ray"].append,
                           backend=RayBackend())
    return tmp, study, local, remote, logs


def _numbers(results: dict) -> dict:
    """results.json without what differs between two trainings of the same runs: where they
    are and how long they took."""
    runs = [{k: v for k, v in r.items() if k not in ("path", "train_time_s")}
            for r in results["runs"]]
    return {**{k: v for k, v in results.items() if k not in ("figure", "figures")},
            "runs": runs}


def test_ray_trains_the_same_runs_and_writes_the_same_results_as_the_local_backend(both):
    tmp, _, local, remote, logs = both
    assert sum("training" in line for line in logs["ray"]) == 4
    assert sum(": trained (" in line for line in logs["ray"]) == 2  # one task per cell
    saved = {b: json.loads((tmp / b / "results.json").read_text()) for b in ("local", "ray")}
    assert "failed" not in saved["ray"] and [r["label"] for r in saved["ray"]["rows"]] == [
        "bc", "bc-small"]
    assert _numbers(saved["ray"]) == _numbers(saved["local"])
    for cell in CELLS:  # bitwise the same runs, the seeds vmapped together in both
        runs = {b: tmp / b / "runs" / "tp" / cell for b in ("local", "ray")}
        for name in ("eval.csv", "progress.csv", "checkpoints/last.msgpack"):
            assert (runs["ray"] / name).read_bytes() == (runs["local"] / name).read_bytes()
        configs = {b: json.loads((runs[b] / "config.json").read_text()) for b in runs}
        assert configs["ray"]["jax"] == configs["local"]["jax"]
        assert configs["ray"]["vmapped_with_seeds"] == [0, 1]
    md = {b: (tmp / b / "results.md").read_text().split("## Runs")[0] for b in ("local", "ray")}
    assert md["ray"] == md["local"]  # the tables (the runs' list has their train times)
    assert [f.replace("/ray/", "/") for f in remote["figures"]] == [
        f.replace("/local/", "/") for f in local["figures"]]


def test_a_failed_trial_is_reported_in_one_line_and_the_others_are_written_then_trained(
        both, capsys):
    tmp, *_ = both
    out = tmp / "busy"
    argv = ["compare", "--study", str(tmp / "study.toml"), "--out", str(out), "--backend",
            "ray", "--cpus-per-trial", "1", "--no-progress"]
    # another writer holds bc-small-seed0: its trial (seeds 0 and 1) fails in the worker
    with optimised_compiles(), RunDirLock(out / "runs" / "tp" / "bc-small-seed0"):
        code, stdout, err = run_cli(argv, capsys)
    assert code == 1, err
    failed = [line for line in err.splitlines() if "trial failed" in line]
    assert len(failed) == 1 and failed[0].startswith(
        "mqncqr: trial failed: tp bc-small seeds 0 1: RunDirBusy: "), err
    saved = json.loads((out / "results.json").read_text())
    assert [r["label"] for r in saved["rows"]] == ["bc"]
    assert saved["failed"] == [{"dataset": "tp", "label": "bc-small", "seeds": [0, 1],
                                "error": saved["failed"][0]["error"]}]
    assert "**Failed**: tp bc-small seeds 0 1: RunDirBusy" in (out / "results.md").read_text()
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/tp/bc-seed*/*.*")}
    assert len(stamps) >= 4
    with optimised_compiles():  # the writer is gone: only bc-small trains
        code, stdout, err = run_cli(argv, capsys)
    assert code == 0, err
    assert stdout.count("finished earlier, skipped") == 2 and stdout.count("training") == 2
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # bc not trained again
    saved = json.loads((out / "results.json").read_text())
    assert "failed" not in saved
    local = json.loads((tmp / "local" / "results.json").read_text())
    assert _numbers(saved)["rows"] == _numbers(local)["rows"]


def test_a_rerun_on_ray_skips_every_finished_trial(both):
    tmp, study, _, remote, _ = both
    stamps = {p: p.stat().st_mtime_ns for p in (tmp / "ray").glob("runs/tp/*/*.*")}
    log = []
    again = run_study(study, tmp / "ray", progress=False, log=log.append,
                      backend=RayBackend())
    assert len(log) == 4 and all("finished earlier, skipped" in line for line in log)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert again["rows"] == remote["rows"]


def test_backend_flags_and_a_missing_ray_get_one_line(tmp_path, capsys, monkeypatch):
    code, _, err = run_cli(["compare", "--algos", "bc", "--out", str(tmp_path / "o"),
                            "--address", "auto"], capsys)
    assert_one_line_error(code, err, "--backend ray")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    code, _, err = run_cli(["compare", "--algos", "bc", "--out", str(tmp_path / "o"),
                            "--backend", "ray"], capsys)
    assert_one_line_error(code, err, MISSING)
    assert not (tmp_path / "o").exists()
