"""Dataset files (docs/algorithm.md#dataset-files): D4RL HDF5 semantics, Minari, the project's
file, validation."""

from __future__ import annotations

import hashlib
import os
import stat
import warnings

import h5py
import numpy as np
import pytest

from mqncqr.data.dataset import DatasetError, from_transitions
from mqncqr.data.formats import (
    METADATA_ATTR,
    describe_hdf5,
    episode_returns,
    load_dataset_file,
    load_hdf5,
    save_hdf5,
)

# 8 rows: episode A rows 0-2 ends in a terminal, B rows 3-5 is cut by a timeout at row 5,
# C rows 6-7 is still running when the file ends.
TERMINALS = np.array([0, 0, 1, 0, 0, 0, 0, 0], np.float32)
TIMEOUTS = np.array([0, 0, 0, 0, 0, 1, 0, 0], np.float32)


def _arrays(n=8, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    return {"observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32),
            "terminals": TERMINALS[:n].copy(), "timeouts": TIMEOUTS[:n].copy()}


def _write(path, arrays, attrs=None):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
    return path


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_d4rl_file_without_next_observations_pairs_rows_like_qlearning_dataset(tmp_path):
    arrays = _arrays()
    data = load_hdf5(_write(tmp_path / "hopper_medium-v2.hdf5", arrays))
    kept = [0, 1, 2, 3, 4, 6]  # row 5 ends in a timeout, row 7 has no following row
    np.testing.assert_array_equal(data.observations, arrays["observations"][kept])
    np.testing.assert_array_equal(data.next_observations,
                                  arrays["observations"][[k + 1 for k in kept]])
    np.testing.assert_array_equal(data.actions, arrays["actions"][kept])
    np.testing.assert_array_equal(data.rewards, arrays["rewards"][kept])
    np.testing.assert_array_equal(data.dones, [0, 0, 1, 0, 0, 0])  # a timeout is not a done
    assert data.metadata["env_id"] == "Hopper-v5" and data.metadata["episodes"] == 2


def test_d4rl_file_with_next_observations_keeps_every_row(tmp_path):
    arrays = _arrays()
    arrays["next_observations"] = np.random.default_rng(5).normal(size=(8, 3)).astype(np.float32)
    data = load_hdf5(_write(tmp_path / "d.hdf5", arrays))
    np.testing.assert_array_equal(data.observations, arrays["observations"])
    np.testing.assert_array_equal(data.next_observations, arrays["next_observations"])
    np.testing.assert_array_equal(data.dones, TERMINALS)


def test_episode_returns_split_at_terminals_and_timeouts():
    arrays = _arrays()
    r = arrays["rewards"].astype(np.float64)
    np.testing.assert_allclose(episode_returns(arrays), [r[:3].sum(), r[3:6].sum()], rtol=1e-6)


def test_project_file_round_trip_keeps_metadata_and_never_overwrites(tmp_path):
    arrays = _arrays()
    meta = {"env_id": "Walker2d-v5", "made_by": "test", "relabel": {"seed": 3}}
    path = save_hdf5(tmp_path / "out.hdf5", arrays, meta)
    data = load_dataset_file(str(path))
    assert data.metadata["env_id"] == "Walker2d-v5" and data.metadata["relabel"] == {"seed": 3}
    assert data.metadata["format"] == "mqncqr"
    before = _digest(path)
    with pytest.raises(DatasetError, match="exists"):
        save_hdf5(path, arrays, meta)
    assert _digest(path) == before
    assert not list(tmp_path.glob(".*.tmp"))
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask  # as open() makes it, not 0600


def _bad_files(tmp_path):
    a = _arrays()
    cases = {}

    def case(name, arrays=None, raw=None, attrs=None):
        path = tmp_path / f"{name}.hdf5"
        if raw is not None:
            path.write_bytes(raw)
        else:
            _write(path, arrays, attrs)
        cases[name] = path

    case("missing_key", {k: v for k, v in a.items() if k != "rewards"})
    case("unequal_lengths", dict(a, actions=a["actions"][:5]))
    case("nan", dict(a, rewards=np.where(np.arange(8) == 4, np.nan, a["rewards"])))
    case("inf", dict(a, observations=np.where(np.arange(8)[:, None] == 2, np.inf,
                                              a["observations"])))
    case("actions_outside_box", dict(a, actions=a["actions"] * 3))
    case("wrong_rank", dict(a, rewards=a["rewards"][:, None, None]))
    case("empty", {k: v[:0] for k, v in a.items()})
    case("flags_not_binary", dict(a, terminals=a["terminals"] * 2))
    case("no_episode_ends", {k: v for k, v in a.items() if k != "timeouts"})
    case("metadata_not_json", a, attrs={METADATA_ATTR: "{not json"})
    # finite in float64, inf once cast to the float32 every trainer uses
    case("overflows_float32", dict(a, rewards=np.where(np.arange(8) == 6, 1e39,
                                                       a["rewards"].astype(np.float64))))
    case("complex_rewards", dict(a, rewards=(a["rewards"] + 1j).astype(np.complex64)))
    case("complex_observations", dict(a, observations=a["observations"].astype(np.complex128)))
    case("complex_actions", dict(a, actions=(a["actions"] + 0j).astype(np.complex64)))
    case("metadata_not_an_object", a, attrs={METADATA_ATTR: "[1, 2]"})
    case("metadata_stochastic_not_an_object", a,
         attrs={METADATA_ATTR: '{"stochastic": "official"}'})
    case("rewards_is_a_group", {k: v for k, v in a.items() if k != "rewards"})
    with h5py.File(cases["rewards_is_a_group"], "a") as f:
        f.create_group("rewards").create_dataset("r", data=a["rewards"])
    good = _write(tmp_path / "good.hdf5", a).read_bytes()
    case("truncated", raw=good[: len(good) // 2])
    case("corrupt", raw=bytes(np.random.default_rng(0).integers(0, 256, 4096, np.uint8)))
    case("text", raw=b"observations,actions\n1,2\n")
    return cases


EXPECTED = {
    "missing_key": ["rewards", "missing"],
    "unequal_lengths": ["'actions'", "5 rows"],
    "nan": ["'rewards'", "NaN or inf", "first: [4]"],
    "inf": ["'observations'", "NaN or inf", "first: [2]"],
    "actions_outside_box": ["'actions'", "outside the action box"],
    "wrong_rank": ["'rewards'", "rank 1"],
    "empty": ["empty"],
    "flags_not_binary": ["'terminals'", "0/1"],
    "no_episode_ends": ["timeouts", "next_observations"],
    "metadata_not_json": [METADATA_ATTR, "JSON"],
    "overflows_float32": ["'rewards'", "float32 range", "first: [6]"],
    "complex_rewards": ["'rewards'", "real numbers", "complex64"],
    "complex_observations": ["'observations'", "real numbers", "complex128"],
    "complex_actions": ["'actions'", "real numbers", "complex64"],
    "metadata_not_an_object": ["malformed", METADATA_ATTR, "JSON object", "list"],
    "metadata_stochastic_not_an_object": ["malformed", METADATA_ATTR, "'stochastic'"],
    "rewards_is_a_group": ["'rewards'", "group"],
    "truncated": ["not a readable HDF5 file"],
    "corrupt": ["not a readable HDF5 file"],
    "text": ["not a readable HDF5 file"],
}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_each_bad_file_gets_its_message_and_is_left_untouched(tmp_path, name):
    path = _bad_files(tmp_path)[name]
    before = _digest(path)
    with pytest.raises(DatasetError) as err:
        load_dataset_file(str(path))
    message = str(err.value)
    assert str(path) in message
    for needle in EXPECTED[name]:
        assert needle in message, (needle, message)
    assert _digest(path) == before


@pytest.mark.parametrize("name,needle", [
    ("rewards_is_a_group", "'rewards' is a group"),
    ("metadata_not_an_object", "must be a JSON object"),
    ("metadata_stochastic_not_an_object", "'stochastic' must be an object"),
    ("metadata_not_json", "not valid JSON"),
    ("text", ""),
])
def test_describe_reports_a_malformed_file_instead_of_raising(tmp_path, name, needle):
    path = _bad_files(tmp_path)[name]
    before = _digest(path)
    info = describe_hdf5(path)  # what `mqncqr datasets` lists: it must never raise
    assert info["path"] == str(path) and info["rows"] is None
    assert info["problem"] and needle in info["problem"], info
    assert _digest(path) == before


def test_in_memory_data_that_overflows_float32_or_is_complex_is_rejected():
    a = _arrays()
    data = dict(a, next_observations=a["observations"])
    big = dict(data, rewards=np.full(8, 1e39))
    with pytest.raises(DatasetError, match=r"mem: 'rewards' has values beyond the float32"):
        from_transitions(big, source="mem")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning: it is refused before any cast
        with pytest.raises(DatasetError, match=r"mem: 'next_observations' must hold real"):
            from_transitions(dict(data, next_observations=data["observations"] + 1j),
                             source="mem")


def test_missing_file(tmp_path):
    with pytest.raises(DatasetError, match="no such file"):
        load_dataset_file(str(tmp_path / "nope.hdf5"))
    (tmp_path / "adir.hdf5").mkdir()
    with pytest.raises(DatasetError, match="a directory, not a dataset file"):
        load_dataset_file(str(tmp_path / "adir.hdf5"))


def _minari_buffers(seed=0):
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    episodes = []
    for e, length in enumerate((5, 6, 7)):
        end = np.arange(length) == length - 1
        episodes.append(EpisodeBuffer(
            observations=rng.normal(size=(length + 1, 3)).astype(np.float32),
            actions=rng.uniform(-1, 1, (length, 2)).astype(np.float32),
            rewards=rng.normal(size=length), terminations=end & (e == 0),
            truncations=end & (e != 0)))
    return episodes


def test_minari_dataset_gives_the_transitions_of_the_equivalent_d4rl_file(tmp_path,
                                                                          monkeypatch):
    minari = pytest.importorskip("minari")
    import gymnasium as gym

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    episodes = _minari_buffers()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            "mqncqr-test/tiny-v0", episodes,
            observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            action_space=gym.spaces.Box(-1, 1, (2,), np.float32), algorithm_name="test",
            author="mqncqr", author_email="none@example.com", code_permalink="none",
            description="tiny test dataset")
        from_minari = load_dataset_file("minari:mqncqr-test/tiny-v0")
    d4rl = {"observations": np.concatenate([e.observations[:-1] for e in episodes]),
            "next_observations": np.concatenate([e.observations[1:] for e in episodes]),
            "actions": np.concatenate([e.actions for e in episodes]),
            "rewards": np.concatenate([e.rewards for e in episodes]).astype(np.float32),
            "terminals": np.concatenate([e.terminations for e in episodes]).astype(np.float32),
            "timeouts": np.concatenate([e.truncations for e in episodes]).astype(np.float32)}
    from_file = load_hdf5(_write(tmp_path / "same.hdf5", d4rl))
    for key in ("observations", "actions", "rewards", "next_observations", "dones"):
        np.testing.assert_allclose(getattr(from_minari, key), getattr(from_file, key),
                                   rtol=1e-6, err_msg=key)
    assert len(from_minari) == 18 and from_minari.metadata["episodes"] == 3


def test_minari_dataset_that_is_not_local_is_never_downloaded(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty"))
    with pytest.raises(DatasetError, match="no local Minari datasets"):  # the folder is missing
        load_dataset_file("minari:D4RL/door/human-v2")
    assert not (tmp_path / "empty").exists()  # and not made
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not found among the local Minari datasets"):
        load_dataset_file("minari:D4RL/door/human-v2")
