"""`--seeds`: several seeds in one vmapped program, one run directory each, and seed i equal
to a single run with seed i (up to float rounding)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_workflow import TINY, leaves, read_csv, setup

import mqncqr.train as train_module
from mqncqr.cli import main
from mqncqr.train import train, train_seeds


@pytest.fixture(scope="module")
def vmapped_and_single(tmp_path_factory):
    root = tmp_path_factory.mktemp("seeds")
    algo, config, run, dataset, task = setup(steps=50, penalty="cql")
    runs = [dataclasses.replace(run, seed=s) for s in (0, 3)]
    compiled = []
    original = train_module.make_train_chunk

    def counting(*args, **kwargs):
        compiled.append(args[2:])
        return original(*args, **kwargs)

    train_module.make_train_chunk = counting
    try:
        states, summaries = train_seeds(algo, config, runs, dataset, task,
                                        [root / "v0", root / "v3"])
    finally:
        train_module.make_train_chunk = original
    singles = [train(algo, config, r, dataset, task, root / f"s{r.seed}") for r in runs]
    return root, states, summaries, singles, compiled


def test_seed_i_of_a_vmapped_run_equals_the_single_run(vmapped_and_single):
    root, states, summaries, singles, _ = vmapped_and_single
    for i, seed in enumerate((0, 3)):
        single_state, single_summary = singles[i]
        for a, b in zip(leaves(states[i]), leaves(single_state), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        assert summaries[i]["seed"] == seed and summaries[i]["vmapped_with_seeds"] == [0, 3]
        for key, value in single_summary["final"].items():
            if value is None:
                assert summaries[i]["final"][key] is None
            else:
                assert summaries[i]["final"][key] == pytest.approx(value, rel=1e-4, abs=1e-5)
        vm, sg = read_csv(root / f"v{seed}" / "progress.csv"), read_csv(root / f"s{seed}" /
                                                                         "progress.csv")
        assert [r["step"] for r in vm] == [r["step"] for r in sg] == ["25", "50"]
        for a, b in zip(vm, sg, strict=True):
            for key in ("critic_loss", "actor_loss", "cql_gap", "z_low"):
                assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-3, abs=1e-4)
    # the two seeds really are different runs
    assert not np.allclose(leaves(states[0])[0], leaves(states[1])[0])


def test_vmapped_run_compiles_its_chunk_once(vmapped_and_single):
    *_, compiled = vmapped_and_single
    assert compiled == [(25, 2)]  # one chunk length, two seeds: one program


def test_runs_trained_together_must_share_everything_but_the_seed(tmp_path):
    algo, config, run, dataset, task = setup(steps=50)
    with pytest.raises(ValueError, match="only in their seed"):
        train_seeds(algo, config, [run, dataclasses.replace(run, seed=1, steps=75)], dataset,
                    task, [tmp_path / "a", tmp_path / "b"])
    with pytest.raises(ValueError, match="must differ"):
        train_seeds(algo, config, [run, run], dataset, task, [tmp_path / "a", tmp_path / "b"])
    assert not (tmp_path / "a").exists()


def test_cli_seeds_writes_one_directory_per_seed_and_resumes_them_together(tmp_path, capsys):
    flags = ["--algo", "bc", "--dataset", "two-paths", "--dataset-size", "2000", "--steps", "50",
             "--scan-steps", "25", "--eval-every", "50", "--eval-episodes", "10",
             "--final-episodes", "20", "--no-progress", "--actor-hidden", "16",
             "--batch-size", str(TINY["batch_size"])]
    assert main(["train", *flags, "--seeds", "1", "2", "--out", str(tmp_path / "r")]) == 0
    for seed in (1, 2):
        summary = json.loads((tmp_path / "r" / f"seed{seed}" / "summary.json").read_text())
        assert summary["seed"] == seed and summary["steps"] == 50
    assert main(["train", "--resume", "--out", str(tmp_path / "r"), "--steps", "75"]) == 0
    for seed in (1, 2):
        summary = json.loads((tmp_path / "r" / f"seed{seed}" / "summary.json").read_text())
        assert summary["steps"] == 75
        steps = [r["step"] for r in read_csv(tmp_path / "r" / f"seed{seed}" / "progress.csv")]
        assert steps == ["25", "50", "75"]
    assert main(["train", *flags, "--seeds", "1", "1", "--out", str(tmp_path / "q")]) == 2
    assert "repeats" in capsys.readouterr().err
