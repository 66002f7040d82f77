"""Training on dataset files (docs/algorithm.md#datasets-and-tasks): relabel, train --dataset
PATH, evaluate, datasets."""

from __future__ import annotations

import hashlib
import json

import h5py
import numpy as np
import pytest

from mqncqr.cli import main
from mqncqr.data.dataset import DatasetError
from mqncqr.data.formats import METADATA_ATTR, read_hdf5_arrays
from mqncqr.data.relabel import relabel


def _random_hopper_file(path, steps=600, seed=0):
    """A D4RL-format file of a uniformly random policy on Hopper-v5 (no metadata)."""
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
    rows = {k: [] for k in keys}
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        action = rng.uniform(-1, 1, 3).astype(np.float32)
        next_obs, reward, term, trunc, _ = env.step(action)
        trunc = trunc or t == steps - 1
        for k, v in zip(keys, (obs, action, reward, next_obs, term, trunc and not term),
                        strict=True):
            rows[k].append(v)
        obs = env.reset()[0] if term or trunc else next_obs
    with h5py.File(path, "w") as f:
        for k, v in rows.items():
            f.create_dataset(k, data=np.asarray(v, np.float32))
    return path


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def relabelled(tmp_path_factory):
    root = tmp_path_factory.mktemp("files")
    src = _random_hopper_file(root / "hopper_random-v5.hdf5")
    before = _digest(src)
    out = root / "hopper_random_risky.hdf5"
    assert main(["relabel", str(src), "--task", "hopper", "--seed", "3", "--out", str(out)]) == 0
    assert _digest(src) == before
    return root, src, out


def test_relabel_writes_a_copy_that_differs_only_in_rewards_and_metadata(relabelled):
    _, src, out = relabelled
    a, meta_a = read_hdf5_arrays(src)
    b, meta_b = read_hdf5_arrays(out)
    assert set(a) == set(b)
    for key in a:
        if key != "rewards":
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    changed = a["rewards"] != b["rewards"]
    np.testing.assert_allclose(b["rewards"][changed] - a["rewards"][changed], -50.0, rtol=1e-5)
    assert meta_a == {} and meta_b["env_id"] == "Hopper-v5"
    assert meta_b["stochastic"]["variant"] == "official" and meta_b["stochastic"]["seed"] == 3


def test_relabel_never_overwrites(relabelled, capsys):
    _, src, out = relabelled
    before = {p: _digest(p) for p in (src, out)}
    assert main(["relabel", str(src), "--task", "hopper", "--out", str(out)]) == 2
    assert main(["relabel", str(src), "--task", "hopper", "--out", str(src)]) == 2
    assert "never overwrites" in capsys.readouterr().err
    assert {p: _digest(p) for p in (src, out)} == before
    nowhere = out.parent / "no" / "such" / "x.hdf5"
    assert main(["relabel", str(src), "--task", "hopper", "--out", str(nowhere)]) == 2
    err = capsys.readouterr().err
    assert f"its folder {nowhere.parent} does not exist" in err and len(err.splitlines()) == 1


def test_relabel_refuses_an_already_relabelled_file(relabelled, capsys):
    root, _, out = relabelled
    again = root / "hopper_random_risky_twice.hdf5"
    before = _digest(out)
    argv = ["relabel", str(out), "--task", "hopper", "--variant", "paper", "--out", str(again)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "already relabelled" in err, err
    assert "task hopper, variant official, seed 3" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not again.exists() and _digest(out) == before
    arrays, meta = read_hdf5_arrays(out)  # the library refuses too, given the metadata
    with pytest.raises(DatasetError, match="already relabelled") as info:
        relabel(arrays, "hopper", metadata=meta, source=str(out))
    assert str(out) in str(info.value)


def test_malformed_metadata_is_refused_by_train_and_relabel(tmp_path, capsys):
    path = _random_hopper_file(tmp_path / "hopper_list-meta.hdf5", steps=50)
    with h5py.File(path, "a") as f:
        f.attrs[METADATA_ATTR] = "[1, 2]"  # valid JSON, not an object
    before = _digest(path)
    for argv in (["train", "--algo", "bc", "--dataset", str(path), "--steps", "1",
                  "--out", str(tmp_path / "run")],
                 ["relabel", str(path), "--task", "hopper", "--out", str(tmp_path / "r.hdf5")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert str(path) in err and "malformed metadata" in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1, err
    assert _digest(path) == before and not (tmp_path / "r.hdf5").exists()


@pytest.mark.parametrize("flag, given", [("--dataset-size", ["--dataset-size", "5"]),
                                         ("--dataset-seed", ["--dataset-seed=5"])])
def test_generator_flags_on_a_file_are_refused_not_ignored(relabelled, flag, given, tmp_path,
                                                           capsys):
    _, _, out = relabelled
    run = tmp_path / "run"
    assert main(["train", "--algo", "bc", "--dataset", str(out), *given, "--steps", "2",
                 "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"{flag} apply to the built-in" in err, err
    assert not run.exists()


@pytest.mark.parametrize("task", ["walker2d", "nonsense"])
def test_a_risky_task_in_the_metadata_that_is_not_the_env_s_is_refused_first(
        relabelled, task, tmp_path, capsys):
    """The evaluation env comes from the metadata's stochastic.task: one of another env (the
    policy's widths would not fit it) is refused before training, naming file and key."""
    _, _, out = relabelled
    path = tmp_path / "hopper_other-task.hdf5"
    path.write_bytes(out.read_bytes())
    with h5py.File(path, "a") as f:
        meta = json.loads(f.attrs[METADATA_ATTR])
        meta["stochastic"]["task"] = task
        f.attrs[METADATA_ATTR] = json.dumps(meta)
    run = tmp_path / "run"
    assert main(["train", "--algo", "bc", "--dataset", str(path), "--steps", "2",
                 "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert str(path) in err and f"stochastic.task {task!r}" in err and "Hopper-v5" in err
    assert not run.exists()


def test_train_on_a_relabelled_file_evaluates_on_the_risky_env(relabelled, capsys):
    root, _, out = relabelled
    run = root / "run"
    argv = ["train", "--algo", "bc", "--dataset", str(out), "--steps", "50", "--scan-steps",
            "25", "--eval-every", "0", "--final-episodes", "3", "--no-progress", "--out",
            str(run), "--actor-hidden", "16", "--batch-size", "32"]
    assert main(argv) == 0
    summary = json.loads((run / "summary.json").read_text())
    final = summary["final"]
    assert final["episodes"] == 3 and 0.0 <= final["violation_ratio"] <= 1.0
    assert final["mean_abs_angle"] is not None and final["mean_velocity"] is None
    assert final["normalized_mean"] == pytest.approx(
        100 * (final["mean_return"] + 20.272305) / (3234.3 + 20.272305))
    saved = json.loads((run / "config.json").read_text())
    assert saved["run"]["dataset"] == str(out)
    assert saved["dataset"]["metadata"]["stochastic"]["task"] == "hopper"
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "2"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 2
    # the run's config.json records what the evaluation needs: the file may be gone
    away = out.with_name("elsewhere.hdf5")
    out.rename(away)
    try:
        assert main(["evaluate", str(run), "--episodes", "2"]) == 0
        evaluated = json.loads(capsys.readouterr().out)
        assert evaluated["episodes"] == 2 and 0.0 <= evaluated["violation_ratio"] <= 1.0
    finally:
        away.rename(out)


@pytest.mark.parametrize("extra,needle", [
    (["--env", "Pong-v5"], "evaluation environments"),
    (["--stochastic", "scary"], "--stochastic"),
])
def test_train_on_a_file_rejects_bad_env_flags(relabelled, extra, needle, capsys):
    _, _, out = relabelled
    assert main(["train", "--dataset", str(out), *extra, "--steps", "1"]) == 2
    assert needle in capsys.readouterr().err


def test_a_file_without_an_env_needs_env(tmp_path, capsys):
    path = _random_hopper_file(tmp_path / "mystery.hdf5", steps=50)
    assert main(["train", "--dataset", str(path), "--steps", "1"]) == 2
    assert "--env" in capsys.readouterr().err


def test_env_flags_do_not_apply_to_builtin_datasets(capsys):
    assert main(["train", "--stochastic", "official", "--steps", "1"]) == 2
    assert "dataset files" in capsys.readouterr().err


def test_datasets_lists_local_files(relabelled, monkeypatch, capsys, tmp_path):
    root, _, out = relabelled
    monkeypatch.setenv("MQNCQR_DATA_DIR", str(root))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "none"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "none2"))
    broken = root / "broken.hdf5"
    broken.write_bytes(b"not hdf5")
    try:
        assert main(["datasets"]) == 0
    finally:
        broken.unlink()
    text = capsys.readouterr().out
    assert "pointmass" in text and "two-paths" in text
    assert f"{out}  600 rows  env: Hopper-v5, stochastic official" in text
    assert "broken.hdf5  unreadable" in text


def test_datasets_reports_malformed_files_on_their_line(monkeypatch, capsys, tmp_path):
    root = tmp_path / "files"
    root.mkdir()
    group = _random_hopper_file(root / "hopper_group.hdf5", steps=20)
    with h5py.File(group, "a") as f:
        rewards = f["rewards"][()]
        del f["rewards"]
        f.create_group("rewards").create_dataset("r", data=rewards)
    listed = _random_hopper_file(root / "hopper_list.hdf5", steps=20)
    with h5py.File(listed, "a") as f:
        f.attrs[METADATA_ATTR] = "[1, 2]"
    _random_hopper_file(root / "hopper_fine.hdf5", steps=20)
    monkeypatch.setenv("MQNCQR_DATA_DIR", str(root))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "none"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "none2"))
    assert main(["datasets"]) == 0
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    assert f"{group}  unreadable: 'rewards' is a group" in out
    assert f"{listed}  unreadable: malformed metadata" in out
    assert f"{root / 'hopper_fine.hdf5'}  20 rows  env: Hopper-v5" in out


def test_a_bad_env_id_in_the_metadata_is_blamed_on_the_file_not_on_env(tmp_path):
    from mqncqr.tasks import get_task

    path = _random_hopper_file(tmp_path / "hopper_meta.hdf5", steps=50)
    with h5py.File(path, "a") as f:
        f.attrs[METADATA_ATTR] = json.dumps({"env_id": "NoSuchEnv-v0"})
    with pytest.raises(ValueError, match=r"its metadata's env_id 'NoSuchEnv-v0'.*give --env"):
        get_task(str(path))
    with pytest.raises(ValueError, match=r"^--env 'Nope-v1'"):
        get_task(str(path), "Nope-v1")
    assert get_task(str(path), "Hopper-v5").name == str(path)  # --env overrides the file


def test_a_missing_minari_folder_is_reported_and_never_made(monkeypatch, capsys, tmp_path):
    """Minari's listing makes $MINARI_DATASETS_PATH; `datasets` and `--dataset minari:ID`
    only read: a missing folder lists nothing, loads nothing, and is still missing after."""
    import sys
    import types

    calls = []
    fake = types.ModuleType("minari")
    fake.list_local_datasets = lambda: calls.append("list") or {}
    monkeypatch.setitem(sys.modules, "minari", fake)
    absent = tmp_path / "no-minari-here"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(absent))
    monkeypatch.setenv("MQNCQR_DATA_DIR", str(tmp_path / "none"))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "none"))
    assert main(["datasets"]) == 0
    assert f"Minari datasets in {absent} ($MINARI_DATASETS_PATH):\n  (none)" in (
        capsys.readouterr().out)
    from mqncqr.data.formats import load_dataset_file

    with pytest.raises(DatasetError, match=f"no local Minari datasets \\({absent} does not"):
        load_dataset_file("minari:some/dataset-v0")
    assert not calls and not absent.exists()
    absent.mkdir()  # there: Minari lists it
    assert main(["datasets"]) == 0
    assert calls == ["list"]


def test_a_folder_named_like_a_file_is_not_listed(monkeypatch, capsys, tmp_path):
    root = tmp_path / "files"
    (root / "looks_like.hdf5").mkdir(parents=True)
    _random_hopper_file(root / "hopper_fine.hdf5", steps=20)
    (root / "broken.hdf5").write_bytes(b"not hdf5")
    monkeypatch.setenv("MQNCQR_DATA_DIR", str(root))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "none"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "none2"))
    assert main(["datasets"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert not [line for line in lines if "looks_like" in line]
    broken = [line for line in lines if "broken.hdf5" in line]
    assert len(broken) == 1 and "unreadable" in broken[0]
    assert f"  {root / 'hopper_fine.hdf5'}  20 rows  env: Hopper-v5" in lines
    # every line of the project section is an entry of its own
    start = lines.index(f"project files in {root} ($MQNCQR_DATA_DIR):")
    assert all(line.startswith(f"  {root}") for line in lines[start + 1:])


def test_compare_takes_a_file_its_env_presets_and_overrides(relabelled, capsys):
    root, _, out = relabelled
    argv = ["compare", "--algos", "bc", "cql", "--dataset", str(out), "--env", "Hopper-v5",
            "--preset", "mujoco-cpu", "cql=hopper-medium-neutral", "--set", "hidden=16",
            "actor_hidden=16", "bc.batch_size=32", "run.eval_every=0", "run.final_episodes=3",
            "--steps", "20", "--seeds", "0", "--out", str(root / "cmp"), "--no-progress"]
    assert main(argv) == 0, capsys.readouterr().err
    results = json.loads((root / "cmp" / "results.json").read_text())
    assert [r["algo"] for r in results["rows"]] == ["bc", "cql"]
    configs = results["configs"]
    assert configs["bc"]["batch_size"] == 32 and configs["bc"]["actor_hidden"] == 16
    assert configs["cql"]["hidden"] == 16 and configs["cql"]["batch_size"] == 256
    # the presets in the order given: the per-task actor learning rate over the protocol's
    assert configs["cql"]["learn_alpha"] is True and configs["cql"]["actor_lr"] == 3e-5
    assert configs["bc"]["actor_lr"] == 1e-4
    saved = json.loads((root / "cmp" / "runs" / "cql-seed0" / "config.json").read_text())
    assert saved["run"]["preset"] == ["mujoco-cpu", "hopper-medium-neutral"]
    assert saved["run"]["env"] == "Hopper-v5" and saved["run"]["steps"] == 20
    assert saved["run"]["eval_episodes"] == 50  # the protocol's
    assert results["rows"][1]["mean_abs_angle"] is not None


def test_an_mqn_on_a_file_defaults_to_the_location_penalty_under_a_fixed_weight(relabelled):
    """A dataset file's task: the MQN critic takes `location` and no Lagrange rule; IQN-CQR
    and CQL keep their own defaults; the per-task presets and `released-code` restore the
    released `cql` gap (with the task's threshold), on any config that has a penalty."""
    from mqncqr.algos import get_algorithm
    from mqncqr.algos.presets import apply_presets
    from mqncqr.tasks import get_task

    _, _, out = relabelled
    task = get_task(str(out))
    configs = {name: task.configure(get_algorithm(name).default_config())
               for name in ("mqn-cqr", "iqn-cqr", "cql")}
    mqn, iqn, cql = configs["mqn-cqr"], configs["iqn-cqr"], configs["cql"]
    assert (mqn.penalty, mqn.lagrange_threshold) == ("location", -1.0)
    mqn.validate()
    defaults = get_algorithm("mqn-cqr").default_config()
    assert (iqn.penalty, iqn.lagrange_threshold) == (defaults.penalty, 10.0) == ("cql", 10.0)
    assert cql == get_algorithm("cql").default_config()
    for names, threshold in ((["hopper-medium-cvar0.1"], 10.0),
                             (["hopper-expert-cvar0.1"], -1.0), (["released-code"], -1.0)):
        config = apply_presets(mqn, names)
        assert (config.penalty, config.lagrange_threshold) == ("cql", threshold), names
    assert apply_presets(cql, ["hopper-medium-neutral"]).lagrange_threshold == 10.0
    # the run's own critic comes first (`train --critic`, a study entry's `set`)
    assert get_task(str(out)).configure(defaults, "iqn").penalty == "cql"
    builtin = get_task("two-paths").configure(defaults)
    assert builtin.penalty == "none" and builtin.lagrange_threshold == 10.0


def test_train_help_shows_the_file_default_of_the_critic_asked_for(relabelled, capsys):
    """`train --dataset FILE` shows the MQN's `location` default; with `--critic iqn` the
    IQN's own (`cql`), so that the flag alone never meets a penalty its critic cannot take."""
    _, _, out = relabelled
    shown = {}
    for extra in ([], ["--critic", "iqn"]):
        with pytest.raises(SystemExit) as done:
            main(["train", "--dataset", str(out), *extra, "--help"])
        assert done.value.code == 0
        shown[bool(extra)] = capsys.readouterr().out
    assert "(default: location)" in shown[False] and "(default: location)" not in shown[True]
    assert "(default: cql)" in shown[True]
