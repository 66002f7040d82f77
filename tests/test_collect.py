"""`mqncqr collect` (docs/algorithm.md#making-d4rl-style-datasets) at tiny scale: SAC, levels,
the loader, exact resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import assert_one_line_error

from mqncqr.cli import main
from mqncqr.collect.pipeline import choose_levels, collect
from mqncqr.collect.sac import SACConfig, train_sac
from mqncqr.data.formats import load_hdf5, read_hdf5_arrays
from mqncqr.fast import cpu as fast_cpu

TINY = SACConfig(env_id="Hopper-v5", train_steps=1200, start_steps=400, eval_every=400,
                 checkpoint_every=400, hidden=32, batch_size=64, eval_episodes=1)


class StopAfter:
    """Asks the SAC loop to stop after `episodes` episodes (as a first Ctrl-C would)."""

    def __init__(self, episodes: int):
        self.left = episodes

    @property
    def requested(self) -> bool:
        self.left -= 1
        return self.left < 0


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    root = tmp_path_factory.mktemp("collect")
    record = train_sac(TINY, root / "work", progress=False)
    return root, record


def test_sac_run_evaluates_and_saves_a_policy_per_evaluation(uninterrupted):
    root, record = uninterrupted
    steps = [step for step, _ in record["evals"]]
    assert steps[-1] == 1200 and len(steps) == 3
    assert all(np.isfinite(score) for _, score in record["evals"])
    for step in steps:
        assert (root / "work" / "policies" / f"step{step}.msgpack").is_file()
    assert record["updates"] == (1200 - 400) // 50 * 50


@pytest.mark.parametrize("level,size", [("medium", 500), ("medium-replay", 0),
                                        ("medium-expert", 600), ("random", 300)])
def test_each_level_passes_the_loader_with_timeouts_at_episode_cuts(uninterrupted, level, size):
    root, record = uninterrupted
    out = root / f"{level}.hdf5"
    meta = collect("Hopper-v5", level, size or 1, out, TINY, root / "work", progress=False)
    data = load_hdf5(out)
    arrays, saved = read_hdf5_arrays(out)
    assert saved["level"] == level and saved["env_id"] == "Hopper-v5"
    n = len(arrays["rewards"])
    if level == "medium-replay":  # the buffer up to the medium policy's step
        assert n == meta["medium_step"] == choose_levels(record["evals"])["medium_step"]
    else:
        assert n == size
    assert len(data) == n  # next_observations are stored: no row is dropped
    terminals, timeouts = arrays["terminals"].astype(bool), arrays["timeouts"].astype(bool)
    ends = terminals | timeouts
    assert ends[-1] and not (terminals & timeouts).any()
    # within an episode, each next observation is the following row's observation
    inside = np.flatnonzero(~ends[:-1])
    np.testing.assert_array_equal(arrays["next_observations"][inside],
                                  arrays["observations"][inside + 1])
    assert (np.abs(arrays["actions"]) <= 1).all()


def test_interrupted_and_resumed_sac_equals_the_uninterrupted_run(uninterrupted, tmp_path):
    root, record = uninterrupted
    work = tmp_path / "work"
    with pytest.raises(KeyboardInterrupt, match="resume"):
        train_sac(TINY, work, progress=False, stop=StopAfter(30))
    assert not json.loads((work / "sac.json").read_text())["finished"]
    resumed = train_sac(TINY, work, progress=False)
    assert resumed["evals"] == record["evals"]
    for name in ("buffer.npz",):
        with np.load(work / name) as a, np.load(root / "work" / name) as b:
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    a = collect("Hopper-v5", "expert", 400, tmp_path / "e1.hdf5", TINY, work, progress=False)
    b = collect("Hopper-v5", "expert", 400, tmp_path / "e2.hdf5", TINY, root / "work",
                progress=False)
    assert a["episode_returns"] == b["episode_returns"]
    x, _ = read_hdf5_arrays(tmp_path / "e1.hdf5")
    y, _ = read_hdf5_arrays(tmp_path / "e2.hdf5")
    for key in x:
        np.testing.assert_array_equal(x[key], y[key], err_msg=key)


def test_collect_cli_errors(tmp_path, capsys):
    existing = tmp_path / "x.hdf5"
    existing.write_bytes(b"keep me")
    assert main(["collect", "--env", "Hopper-v5", "--level", "medium", "--out",
                 str(existing), "--sac-steps", "100"]) == 2
    assert "exists" in capsys.readouterr().err and existing.read_bytes() == b"keep me"
    assert main(["collect", "--env", "Hopper-v5", "--level", "great", "--out",
                 str(tmp_path / "y.hdf5")]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert main(["collect", "--env", "Hopper-v5", "--level", "medium", "--out",
                 str(tmp_path / "y.hdf5"), "--sac-steps", "0"]) == 2
    assert "--sac-steps 0 must be at least 1" in capsys.readouterr().err  # the flag named


def run_collect_cli(argv, capsys):
    """`mqncqr collect ARGV` through the CLI entry point: (exit code, stderr)."""
    try:
        code = main(["collect", *argv, "--no-progress"])
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err


@pytest.fixture
def no_training(monkeypatch):
    """Bad arguments must be refused before SAC starts."""
    import mqncqr.collect.pipeline as pipeline

    def refuse(*args, **kwargs):
        raise AssertionError("SAC training started before the arguments were checked")

    monkeypatch.setattr(pipeline, "train_sac", refuse)


@pytest.mark.parametrize("env_id, needles", [
    ("NoSuch-v5", ("--env", "NoSuch-v5", "unknown environment id", "Hopper-v5")),
    ("Hoper-v5", ("unknown environment id", "did you mean Hopper-v5")),
    ("Hopper-v1", ("deprecated environment id", "Hopper-v5")),
])
def test_collect_cli_unknown_env_is_one_line(env_id, needles, tmp_path, capsys, no_training):
    out = tmp_path / "c.hdf5"
    for level in ("random", "expert"):
        code, err = run_collect_cli(["--env", env_id, "--level", level, "--size", "10",
                                     "--sac-steps", "20", "--out", str(out)], capsys)
        assert_one_line_error(code, err, *needles)
    assert not out.exists()
    with pytest.raises(ValueError, match="unknown environment id"):
        collect("NoSuch-v5", "random", 10, out, TINY, progress=False)


def test_collect_cli_discrete_action_space_is_one_line(tmp_path, capsys, no_training):
    out = tmp_path / "c.hdf5"
    for level in ("random", "expert"):
        code, err = run_collect_cli(["--env", "CartPole-v1", "--level", level, "--size", "10",
                                     "--sac-steps", "20", "--out", str(out)], capsys)
        assert_one_line_error(code, err, "CartPole-v1", "only continuous (Box) action spaces",
                              "Discrete(2)")
    assert not out.exists()
    with pytest.raises(ValueError, match=r"only continuous \(Box\) action spaces"):
        collect("CartPole-v1", "random", 10, out, TINY, progress=False)


@pytest.mark.parametrize("sub", ["", "sub"])
def test_collect_cli_work_that_is_a_file_is_one_line(sub, tmp_path, capsys, no_training):
    afile = tmp_path / "afile"
    afile.write_bytes(b"keep me")
    work, out = afile / sub if sub else afile, tmp_path / "c.hdf5"
    code, err = run_collect_cli(["--env", "Hopper-v5", "--level", "expert", "--size", "10",
                                 "--sac-steps", "20", "--start-steps", "10", "--eval-every",
                                 "10", "--checkpoint-every", "10", "--work", str(work),
                                 "--out", str(out)], capsys)
    assert_one_line_error(code, err, "--work", str(work), "not a directory")
    assert afile.read_bytes() == b"keep me" and not out.exists()
    with pytest.raises(ValueError, match="--work .* not a directory"):
        collect("Hopper-v5", "medium", 10, out, TINY, work, progress=False)
    with pytest.raises(ValueError, match="--work .* not a directory"):
        train_sac(TINY, work, progress=False)
    # --out inside a file: refused up front too, not after the rollouts
    code, err = run_collect_cli(["--env", "Hopper-v5", "--level", "random", "--size", "10",
                                 "--out", str(afile / "c.hdf5")], capsys)
    assert_one_line_error(code, err, "--out", "not a directory")
    assert afile.read_bytes() == b"keep me"


def test_every_flag_collect_names_in_its_errors_is_one_of_its_flags(capsys):
    """COLLECT_FLAGS (SACConfig field -> the flag that sets it) names real flags of real
    fields, so a refusal never points at a flag that does not exist."""
    import dataclasses

    from mqncqr.cli import COLLECT_FLAGS

    with pytest.raises(SystemExit):
        main(["collect", "--help"])
    usage = capsys.readouterr().out
    fields = {f.name for f in dataclasses.fields(SACConfig)}
    for field, flag in COLLECT_FLAGS.items():
        assert field in fields, field
        assert flag in usage.split(), flag


def test_the_sac_trainer_compiles_with_the_offline_trainers_cpu_options():
    """collect's SAC block takes `train.compiler_options` for its config: at hopper sizes on
    one CPU device YNNPACK's dots only, which leave the reductions out of its fusions."""
    import dataclasses

    import jax
    from conftest import optimised_compiles

    from mqncqr import algos
    from mqncqr.algos import cql
    from mqncqr.bench import random_data
    from mqncqr.collect import sac as collect_sac
    from mqncqr.train import compiler_options

    algo = algos.get_algorithm("cql")
    config = dataclasses.replace(algo.default_config(), cql_penalty=False, q_layers=2)
    assert compiler_options(algo, config, 1, 11, 3) == fast_cpu.YNN_DOTS_ONLY
    state = cql.init(config, 11, 3, jax.random.PRNGKey(0))
    data = random_data(1000, 11, 3)
    fusions = {}
    with optimised_compiles():
        for label, options in (("default", {}), ("dots only", fast_cpu.YNN_DOTS_ONLY)):
            block = collect_sac._update_block(config, 2, options)
            text = block.lower(state, data, 1000, jax.random.PRNGKey(1)).compile().as_text()
            fusions[label] = text.count("__ynn_fusion")
    assert fusions["dots only"] < fusions["default"]


@pytest.mark.parametrize("evals,expert,medium", [
    ([[10, 5.0], [20, 400.0], [30, 1100.0], [40, 3000.0], [50, 3300.0]], 50, 30),
    # training that collapsed at its end: the expert is the best checkpoint, not the last
    ([[10, 2.0], [20, 800.0], [30, 1200.0], [40, 3200.0], [50, 1700.0], [60, 8.0]], 40, 30),
    ([[10, 7.0]], 10, 10),  # one evaluation: both levels are it
])
def test_levels_are_the_best_checkpoint_and_a_third_of_it_before_it(evals, expert, medium):
    levels = choose_levels(evals)
    assert levels["expert_step"] == expert and levels["medium_step"] == medium
    best = max(score for _, score in evals)
    assert levels["expert_eval_return"] == best and levels["medium_target"] == best / 3
    before = [e for e in evals if e[0] < expert] or evals[:1]
    assert abs(levels["medium_eval_return"] - best / 3) == min(abs(s - best / 3)
                                                               for _, s in before)
