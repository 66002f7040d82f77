"""`mqncqr compare`: result files with the expected rows, finished runs skipped, and
directories from another configuration refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mqncqr.cli import main
from mqncqr.compare import compare

STEPS = 200


@pytest.fixture(scope="module")
def tiny_compare(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    log = []
    results = compare(["bc", "cql"], "two-paths", "cvar:0.1", [0, 1], STEPS, out,
                      progress=False, log=log.append)
    return out, results, log


def test_compare_writes_both_result_files_with_one_row_per_algorithm(tiny_compare):
    out, results, log = tiny_compare
    assert len(log) == 4 and all("training" in line for line in log)
    assert all("(seeds 0 1 in one program)" in line for line in log)
    saved = json.loads((out / "results.json").read_text())
    assert [row["algo"] for row in saved["rows"]] == ["bc", "cql"]
    for row in saved["rows"]:
        assert row["runs"] == 2 and row["seeds"] == [0, 1]
        for key in ("mean_return", "worst_0.1_return", "violation_ratio"):
            assert set(row[key]) == {"mean", "std"}
        assert row["normalized_mean"] is None  # two-paths has no reference scores
        runs = [r for r in saved["runs"] if r["algo"] == row["algo"]]
        values = [r["worst_0.1_return"] for r in runs]
        assert row["worst_0.1_return"]["mean"] == pytest.approx(np.mean(values))
        assert row["worst_0.1_return"]["std"] == pytest.approx(np.std(values, ddof=1))
        for r in runs:  # the row is built from the runs' own summaries
            summary = json.loads((out / "runs" / f"{r['algo']}-seed{r['seed']}" /
                                  "summary.json").read_text())
            assert summary["steps"] == STEPS
            assert summary["final"]["worst_0.1_return"] == r["worst_0.1_return"]
    md = (out / "results.md").read_text()
    table = [line for line in md.splitlines() if line.startswith("| bc |")
             or line.startswith("| cql |")]
    assert len(table) == 2  # one summary row per algorithm
    assert sum(line.startswith("| two-paths | ") for line in md.splitlines()) == 4  # the runs
    assert (out / "learning_curves.png").stat().st_size > 1000


def test_a_second_compare_skips_the_finished_runs(tiny_compare):
    out, results, _ = tiny_compare
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")}
    log = []
    again = compare(["bc", "cql"], "two-paths", "cvar:0.1", [0, 1], STEPS, out,
                    progress=False, log=log.append)
    assert len(log) == 4 and all("skipped" in line for line in log)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert again["rows"] == results["rows"]


def test_compare_resumes_an_interrupted_run_and_restarts_one_that_saved_nothing(tiny_compare,
                                                                                tmp_path):
    out, results, _ = tiny_compare
    import shutil

    shutil.copytree(out / "runs", tmp_path / "runs")
    for seed in (0, 1):  # the seeds trained together, stopped together near the end
        (tmp_path / "runs" / f"bc-seed{seed}" / "summary.json").unlink()
    for seed in (0, 1):  # as if killed before their first checkpoint
        early = tmp_path / "runs" / f"cql-seed{seed}"
        shutil.rmtree(early / "checkpoints")
        (early / "summary.json").unlink()
    log = []
    again = compare(["bc", "cql"], "two-paths", "cvar:0.1", [0, 1], STEPS, tmp_path,
                    progress=False, log=log.append)
    assert all("resuming" in line for line in log[:2])
    assert all("training" in line for line in log[2:])
    # both reproduce the first compare exactly: the same seeds give the same numbers
    assert again["rows"] == results["rows"]


def test_compare_refuses_a_directory_made_with_other_settings(tiny_compare):
    out, _, _ = tiny_compare
    with pytest.raises(ValueError, match="finished 200 steps but --steps is 300"):
        compare(["bc"], "two-paths", "cvar:0.1", [0], 300, out, progress=False,
                log=lambda m: None)


@pytest.mark.parametrize("argv,needle", [
    (["--algos", "nope", "--out", "x"], "unknown algorithm"),
    (["--algos", "bc", "bc", "--out", "x"], "repeats"),
    (["--algos", "bc", "--seeds", "1", "1", "--out", "x"], "repeats"),
    (["--algos", "bc", "--risk", "cvar:3", "--out", "x"], "eta"),
    (["--algos", "bc", "--dataset", "nowhere", "--out", "x"], "unknown dataset"),
    (["--algos", "bc", "--steps", "0", "--out", "x"], "steps"),
    (["--algos", "bc"], "--out"),
    (["--algos", "bc", "--out", "x", "--ope-steps", "5"], "--select ope"),
    (["--algos", "bc", "--out", "x", "--select", "ope", "--ope-steps", "0"], "steps"),
])
def test_compare_cli_errors_are_one_line(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["compare", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_compare_refuses_an_out_that_is_a_file_before_training(capsys, tmp_path):
    (tmp_path / "f").write_text("keep")
    assert main(["compare", "--algos", "bc", "--out", str(tmp_path / "f")]) == 2
    captured = capsys.readouterr()
    assert "is a file" in captured.err and len(captured.err.strip().splitlines()) == 1
    assert "training" not in captured.out and (tmp_path / "f").read_text() == "keep"


def test_select_ope_reports_each_rules_pick_and_caches_the_estimates(tiny_compare):
    """`--select ope` on finished runs: each decision's `rollouts` pick is the best final
    worst-0.1 of its group, its `ope` pick the best estimate in RUN/ope.json; a second call
    reads those files instead of fitting again."""
    from mqncqr import ope

    out, _, _ = tiny_compare
    config = ope.OPEConfig(steps=10, ensemble=2, hidden=8, embed_dim=8, n_quantiles=4,
                           n_target_quantiles=4, batch_size=16, read_quantiles=8)
    log = []
    results = compare(["bc", "cql"], "two-paths", "cvar:0.1", [0, 1], STEPS, out,
                      progress=False, log=log.append, select="ope", ope_config=config)
    selection = results["selection"]
    assert selection["risk"] == "cvar:0.1" and len(selection["candidates"]) == 4
    truth = {c["run"]: c["truth"] for c in selection["candidates"]}
    for c in selection["candidates"]:
        saved = json.loads((Path(c["run"]) / "ope.json").read_text())
        assert c["ope"] == saved["initial_states"]["cvar:0.1"]["estimate"]
        assert c["own_critic"] is None  # neither BC nor CQL has a quantile critic
    groups = {d["group"]: d for d in selection["decisions"]}
    assert set(groups) == {"bc", "cql", "the study: every run"}
    for d in groups.values():
        members = [c for c in selection["candidates"]
                   if d["group"].startswith("the study") or c["label"] == d["group"]]
        assert d["picks"]["rollouts"]["truth"] == max(m["truth"] for m in members)
        chosen = max(members, key=lambda m: m["ope"])
        assert d["picks"]["ope"]["run"] == chosen["run"]
        assert d["picks"]["ope"]["regret"] == pytest.approx(
            d["picks"]["rollouts"]["truth"] - truth[chosen["run"]])
        assert "own_critic" not in d["picks"]
    md = (out / "results.md").read_text()
    assert "## Selection without the simulator" in md and "| the study: every run | 4 |" in md
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/ope.json")}
    again = compare(["bc", "cql"], "two-paths", "cvar:0.1", [0, 1], STEPS, out,
                    progress=False, log=[].append, select="ope", ope_config=config)
    assert again["selection"]["candidates"] == selection["candidates"]
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/ope.json")} == stamps
