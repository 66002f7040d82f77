"""Reading and writing datasets: D4RL HDF5, Minari, and the project's own file
(docs/algorithm.md#dataset-files).

Every reader returns the one in-memory `TransitionDataset` the trainers use, and every
problem with a file becomes a `DatasetError` that names the file, the key and what is wrong.
Files are only ever opened read-only; writing goes to a temporary file that is renamed.

Transition semantics (d4rl's `qlearning_dataset`): row i gives (s_i, a_i, r_i, s'_i, done_i)
with done = `terminals` (a timeout is not a terminal). s' is `next_observations[i]` when the
file has that key; otherwise it is the following row, so a row that ends an episode by a
timeout (and the file's last row) has no known next observation and is dropped.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from mqncqr.data.dataset import (
    DatasetError,
    TransitionDataset,
    check_action_box,
    check_finite,
)
from mqncqr.io import temporary_beside

REQUIRED = ("observations", "actions", "rewards", "terminals")
RANKS = dict(observations=2, actions=2, rewards=1, terminals=1, timeouts=1,
             next_observations=2)
METADATA_ATTR = "mqncqr_metadata"  # JSON string attribute of the project's files


def _h5py():
    import h5py

    return h5py


def decode_metadata(raw) -> dict:
    """The value of the metadata attribute -> its dict.

    Raises ValueError, with a message that does not name the file, when it is not a JSON
    object or when a key the readers rely on has the wrong type (`env_id`: a string,
    `stochastic`: an object).
    """
    if isinstance(raw, np.ndarray) and raw.ndim == 0:
        raw = raw.item()
    if not isinstance(raw, (str, bytes)):
        raise ValueError(f"malformed metadata attribute '{METADATA_ATTR}': not a string "
                         f"(got {type(raw).__name__})")
    try:
        metadata = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"malformed metadata attribute '{METADATA_ATTR}': not valid JSON "
                         f"({err})") from None
    if not isinstance(metadata, dict):
        raise ValueError(f"malformed metadata attribute '{METADATA_ATTR}': must be a JSON "
                         f"object, got a {type(metadata).__name__}")
    for key, kind, name in (("env_id", str, "a string"), ("stochastic", dict, "an object")):
        if metadata.get(key) is not None and not isinstance(metadata[key], kind):
            raise ValueError(f"malformed metadata attribute '{METADATA_ATTR}': '{key}' must "
                             f"be {name}, got {metadata[key]!r:.40}")
    return metadata


def read_hdf5_arrays(path: str | Path) -> tuple[dict, dict]:
    """The D4RL keys of an HDF5 file as numpy arrays, plus the project's metadata if any.

    Raises DatasetError for a missing, unreadable, truncated or non-HDF5 file, a key that
    is a group, or malformed metadata (see `decode_metadata`).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: a directory, not a dataset file" if path.is_dir()
                           else f"{path}: no such file")
    h5py = _h5py()
    try:
        with h5py.File(path, "r") as f:
            arrays = {}
            for key in RANKS:
                if key in f:
                    if not isinstance(f[key], h5py.Dataset):
                        raise DatasetError(f"{path}: '{key}' is a group, expected an array")
                    arrays[key] = np.asarray(f[key][()])
            metadata = {}
            if METADATA_ATTR in f.attrs:
                try:
                    metadata = decode_metadata(f.attrs[METADATA_ATTR])
                except ValueError as err:
                    raise DatasetError(f"{path}: {err}") from None
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as err:
        raise DatasetError(f"{path}: not a readable HDF5 file ({err})") from None
    return arrays, metadata


def check_arrays(arrays: dict, source: str) -> int:
    """Required keys, ranks, equal lengths, finite numbers, 0/1 flags. Returns the row count."""
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise DatasetError(f"{source}: missing key(s) {missing} (a D4RL file has "
                           f"{list(REQUIRED)} and 'timeouts')")
    if "timeouts" not in arrays and "next_observations" not in arrays:
        raise DatasetError(f"{source}: neither 'timeouts' nor 'next_observations': cannot tell "
                           "where episodes cut by a time limit end")
    n = len(arrays["observations"]) if np.ndim(arrays["observations"]) else 0
    if n == 0:
        raise DatasetError(f"{source}: the dataset is empty ('observations' has no rows)")
    for key, value in arrays.items():
        if value.ndim != RANKS[key]:
            raise DatasetError(f"{source}: '{key}' must have rank {RANKS[key]}, got shape "
                               f"{value.shape}")
        if len(value) != n:
            raise DatasetError(f"{source}: '{key}' has {len(value)} rows, 'observations' "
                               f"has {n}")
        check_finite(value, key, source)  # also: real numbers only, within float32
    for key in ("terminals", "timeouts"):
        if key in arrays and not np.isin(arrays[key], (0, 1)).all():
            raise DatasetError(f"{source}: '{key}' must hold 0/1 flags")
    if "next_observations" in arrays and arrays["next_observations"].shape[1] != \
            arrays["observations"].shape[1]:
        raise DatasetError(f"{source}: 'next_observations' has width "
                           f"{arrays['next_observations'].shape[1]}, 'observations' "
                           f"{arrays['observations'].shape[1]}")
    check_action_box(arrays["actions"], source)
    return n


def transitions(arrays: dict) -> dict:
    """D4RL arrays -> paired transitions (qlearning_dataset semantics, see the module doc)."""
    n = len(arrays["observations"])
    timeouts = np.asarray(arrays.get("timeouts", np.zeros(n)), bool)
    if "next_observations" in arrays:
        keep = np.arange(n)
        next_obs = arrays["next_observations"]
    else:
        keep = np.flatnonzero(~timeouts[:-1])  # the last row has no following row
        next_obs = arrays["observations"][keep + 1]
    return {"observations": arrays["observations"][keep], "actions": arrays["actions"][keep],
            "rewards": arrays["rewards"][keep], "next_observations": next_obs,
            "terminals": np.asarray(arrays["terminals"], np.float32)[keep]}


def episode_returns(arrays: dict) -> np.ndarray:
    """Undiscounted return of every complete episode (ended by a terminal or a timeout)."""
    ends = np.asarray(arrays["terminals"], bool) | np.asarray(
        arrays.get("timeouts", np.zeros(len(arrays["terminals"]))), bool)
    sums = np.cumsum(np.asarray(arrays["rewards"], np.float64))
    end_rows = np.flatnonzero(ends)
    totals = sums[end_rows]
    return np.diff(np.concatenate([[0.0], totals]))


def load_hdf5(path: str | Path) -> TransitionDataset:
    """A D4RL-format or project HDF5 file as a validated TransitionDataset."""
    arrays, metadata = read_hdf5_arrays(path)
    source = str(path)
    check_arrays(arrays, source)
    paired = transitions(arrays)
    if len(paired["rewards"]) == 0:
        raise DatasetError(f"{source}: no transition has a known next observation")
    returns = episode_returns(arrays)
    metadata = dict(metadata, format=metadata.get("format", "d4rl"), rows=len(arrays["rewards"]),
                    episodes=int(len(returns)))
    metadata.setdefault("env_id", infer_env_id(path))
    return TransitionDataset(paired["observations"], paired["actions"], paired["rewards"],
                             paired["next_observations"], paired["terminals"], source=source,
                             metadata=metadata)


def infer_env_id(path: str | Path) -> str | None:
    """Gymnasium v5 env id from a D4RL-style file name (hopper_medium-v2.hdf5 -> Hopper-v5)."""
    name = Path(path).name.lower()
    for prefix, env_id in (("halfcheetah", "HalfCheetah-v5"), ("hopper", "Hopper-v5"),
                           ("walker2d", "Walker2d-v5"), ("walker", "Walker2d-v5")):
        if name.startswith(prefix):
            return env_id
    return None


def save_hdf5(path: str | Path, arrays: dict, metadata: dict) -> Path:
    """Write D4RL keys plus the JSON metadata attribute atomically (temp file, then rename).

    Refuses to replace an existing file.
    """
    path = Path(path)
    if path.exists():
        raise DatasetError(f"{path} exists; choose another output path (nothing overwritten)")
    check_arrays({k: np.asarray(v) for k, v in arrays.items()}, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temporary_beside(path)
    os.close(fd)
    h5py = _h5py()
    try:
        with h5py.File(tmp, "w") as f:
            for key, value in arrays.items():
                f.create_dataset(key, data=np.asarray(value), compression="gzip",
                                 compression_opts=1)
            f.attrs[METADATA_ATTR] = json.dumps(dict(metadata, format="mqncqr"))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def minari_root() -> Path:
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


def load_minari(dataset_id: str) -> TransitionDataset:
    """A local Minari dataset (no download) as a TransitionDataset.

    Each episode holds T + 1 observations and T actions, rewards, terminations and
    truncations; every step's next observation is known, so no step is dropped.
    """
    source = f"minari:{dataset_id}"
    try:
        import minari
    except ImportError:
        raise DatasetError(f"{source}: the minari package is not installed "
                           "(pip install 'mqncqr[minari]')") from None
    download = "download it first with `minari download`, mqncqr never downloads at run time"
    if not minari_root().is_dir():  # Minari would make the folder: only read what is there
        raise DatasetError(f"{source}: no local Minari datasets ({minari_root()} does not "
                           f"exist); {download}")
    try:
        local = minari.list_local_datasets()
    except Exception as err:  # a damaged local directory
        raise DatasetError(f"{source}: cannot list local Minari datasets in {minari_root()} "
                           f"({err})") from None
    if dataset_id not in local:
        raise DatasetError(f"{source}: not found among the local Minari datasets in "
                           f"{minari_root()} (found: {sorted(local)[:10]}); {download}")
    try:
        dataset = minari.load_dataset(dataset_id)
        parts = {k: [] for k in ("observations", "actions", "rewards", "next_observations",
                                 "terminals")}
        returns = []
        for episode in dataset.iterate_episodes():
            obs = np.asarray(episode.observations)
            if obs.ndim != 2:
                raise DatasetError(f"{source}: episode {episode.id} has observations of shape "
                                   f"{obs.shape}; only flat (Box) observations are supported")
            parts["observations"].append(obs[:-1])
            parts["next_observations"].append(obs[1:])
            parts["actions"].append(np.asarray(episode.actions).reshape(len(obs) - 1, -1))
            parts["rewards"].append(np.asarray(episode.rewards, np.float64))
            parts["terminals"].append(np.asarray(episode.terminations, np.float32))
            returns.append(float(np.sum(episode.rewards)))
        env_id = dataset.spec.env_spec.id if dataset.spec.env_spec is not None else None
    except DatasetError:
        raise
    except Exception as err:  # minari and h5py raise many types on damaged files
        raise DatasetError(f"{source}: cannot be read ({err})") from None
    if not returns:
        raise DatasetError(f"{source}: the dataset has no episodes")
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    arrays["timeouts"] = np.zeros(len(arrays["rewards"]))
    check_arrays(arrays, source)
    return TransitionDataset(arrays["observations"], arrays["actions"], arrays["rewards"],
                             arrays["next_observations"], arrays["terminals"], source=source,
                             metadata={"format": "minari", "env_id": env_id,
                                       "episodes": len(returns), "rows": len(arrays["rewards"])})


def load_dataset_file(spec: str) -> TransitionDataset:
    """`minari:ID` or a path to a D4RL-format / project HDF5 file."""
    if spec.startswith("minari:"):
        return load_minari(spec.split(":", 1)[1])
    return load_hdf5(spec)


def d4rl_root() -> Path:
    return Path(os.environ.get("D4RL_DATASET_DIR", Path.home() / ".d4rl" / "datasets"))


def project_root() -> Path:
    return Path(os.environ.get("MQNCQR_DATA_DIR", Path.home() / ".mqncqr" / "datasets"))


def describe_hdf5(path: Path) -> dict:
    """Rows and env id of an HDF5 dataset without reading its arrays.

    Never raises for a bad file: what is wrong with it goes into `problem` (without the
    file name, which is `path`).
    """
    h5py = _h5py()
    try:
        with h5py.File(path, "r") as f:
            rows = None
            if "rewards" in f:
                rewards = f["rewards"]
                if not isinstance(rewards, h5py.Dataset):
                    raise ValueError("'rewards' is a group, expected an array")
                if len(rewards.shape) != 1:
                    raise ValueError(f"'rewards' must have rank 1, got shape {rewards.shape}")
                rows = int(rewards.shape[0])
            meta = {}
            if METADATA_ATTR in f.attrs:
                meta = decode_metadata(f.attrs[METADATA_ATTR])
    except (OSError, KeyError, ValueError, TypeError) as err:  # one line in a listing
        return {"path": str(path), "rows": None, "env_id": None,
                "problem": " ".join(str(err).split())}
    return {"path": str(path), "rows": rows, "env_id": meta.get("env_id") or infer_env_id(path),
            "stochastic": (meta.get("stochastic") or {}).get("variant"),
            "problem": None if rows is not None else "no 'rewards' key"}


def local_datasets() -> dict[str, list[dict]]:
    """Dataset files found in the D4RL, Minari and project directories."""
    found = {}
    for label, root in (("d4rl", d4rl_root()), ("mqncqr", project_root())):
        files = sorted(p for p in root.rglob("*.hdf5") if p.is_file()) if root.is_dir() else []
        found[label] = [describe_hdf5(p) for p in files]
    found["minari"] = []
    if not minari_root().is_dir():  # none; and listing them would make the folder
        return found
    try:
        import minari
    except ImportError:
        return found
    try:
        local = minari.list_local_datasets()
    except Exception as err:  # a damaged local directory: say so, list the rest
        found["minari"] = [{"path": str(minari_root()), "rows": None, "env_id": None,
                            "problem": str(err)}]
        return found
    for dataset_id, meta in sorted(local.items()):
        env_spec = meta.get("env_spec")
        env_id = None
        if isinstance(env_spec, str):
            try:
                env_id = json.loads(env_spec).get("id")
            except json.JSONDecodeError:
                env_id = None
        found["minari"].append({"path": f"minari:{dataset_id}", "rows": meta.get("total_steps"),
                                "env_id": env_id, "problem": None})
    return found
