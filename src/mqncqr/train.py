"""The fused training loop shared by every algorithm, and the run directory
(docs/algorithm.md#the-run-directory-and-the-command-line).

The dataset is moved to the device once; each compiled call runs `scan_steps` updates in
one `lax.scan`, drawing minibatch indices inside, and returns metrics averaged over them.
The host only logs, evaluates and checkpoints between those calls.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import hashlib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from mqncqr.algos import Algorithm
from mqncqr.data.dataset import Batch, TransitionDataset
from mqncqr.evaluate import EVAL_KEYS, evaluate
from mqncqr.fast.blocks import batch_split
from mqncqr.fast.cpu import split_steps
from mqncqr.io import read_json, write_bytes_atomic, write_json_atomic
from mqncqr.provenance import this_source

PROGRESS_COLUMNS = ("step", "critic_loss", "actor_loss", "crossing_ratio", "z_low", "z_mean",
                    "z_high", "q_data", "q_random")


SEED_LIMIT = 2**32  # seeds lie in [0, SEED_LIMIT): NumPy's and JAX's 32-bit seeds


@dataclasses.dataclass
class RunArgs:
    """What to train on and how long; the algorithm's own hyperparameters live in its config."""

    algo: str = "mqn-cqr"
    """Algorithm: mqn-cqr, iqn-cqr (alias codac), cql, oraac or bc."""
    dataset: str = "pointmass"
    """Built-in dataset (pointmass, two-paths, two-paths-L), a D4RL-format or project HDF5
    file, or minari:DATASET_ID (see `mqncqr datasets`)."""
    env: str | None = None
    """Evaluation env of a dataset file (Hopper-v5, HalfCheetah-v5, Walker2d-v5); default: the
    file's metadata or a D4RL-style file name."""
    stochastic: str | None = None
    """Risky wrapper of that env: official, paper or none; default: the file's metadata, else
    none."""
    steps: int = 20_000
    """Number of gradient updates."""
    seed: int = 0
    """Training seed (network initialisation, minibatches, evaluation episodes)."""
    seeds: tuple[int, ...] = ()
    """Train these seeds together in one compiled program (vmap), one run directory per seed
    (OUT/seedS); replaces --seed. Seed i gives what a single run with --seed i gives."""
    out: str | None = None
    """Run directory; default runs/<dataset>-<algo>-<risk>-seed<seed>-<time>."""
    preset: tuple[str, ...] = ()
    """Presets applied in order before the explicit flags (e.g. released hopper-medium-cvar0.1)."""
    dataset_size: int | None = None
    """Transitions generated for a built-in dataset (default: the task's own)."""
    dataset_seed: int = 0
    """Seed of the built-in dataset generator (kept apart so seeds share the same data)."""
    scan_steps: int = 250
    """Updates fused into one compiled call (one progress row per call)."""
    eval_every: int = 5_000
    """Updates between evaluations during training (0: only the final one)."""
    eval_episodes: int = 10
    """Episodes per evaluation during training."""
    final_episodes: int = 100
    """Episodes of the final evaluation written to summary.json."""
    checkpoint_every: int = 5_000
    """Updates between checkpoints of the latest state (also saved at every evaluation)."""
    progress: bool = True
    """Show a progress bar."""
    batch_devices: int | Literal["auto"] = "auto"
    """Split each minibatch across this many devices in one program (data parallel, SPMD):
    the same update to float rounding. On a CPU, JAX is given that many CPU devices sharing
    its cores, whose programs then run side by side: that pays for large MQN-CQR updates and
    costs for small ones (docs/performance.md#splitting-the-batch-over-cpu-devices). auto: on
    a CPU with 2 or more cores, 2, 4 or 8 CPU devices for the algorithms measured to gain
    (MQN-CQR, IQN-CQR), by their update's size and the CPU's L2 cache
    (`auto_split_devices`), else 1."""
    wandb: bool = False
    """Mirror the TensorBoard scalars and the summary to Weights & Biases (pip install
    'mqncqr[wandb]'): a W&B run per run directory, in RUN_DIR/wandb, continued by --resume;
    WANDB_MODE=offline needs no account (`wandb sync` uploads later). A W&B failure is said
    in one line and the run goes on without it."""
    wandb_project: str = "mqncqr"
    """The W&B project of --wandb."""

    def validate(self) -> None:
        for name in ("steps", "scan_steps", "final_episodes", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, "
                                 f"got {getattr(self, name)}")
        if self.eval_every < 0 or self.eval_episodes < 1:
            raise ValueError("--eval-every must be >= 0 and --eval-episodes positive")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"--seeds repeats a seed: {list(self.seeds)}")
        for seed in (self.seed, *self.seeds):
            if not 0 <= seed < SEED_LIMIT:
                raise ValueError(f"seeds must lie in [0, 2**32), got {seed}")
        if not 0 <= self.dataset_seed < SEED_LIMIT:
            raise ValueError(f"--dataset-seed must lie in [0, 2**32), got {self.dataset_seed}")
        if self.dataset_size is not None and self.dataset_size < 1:
            raise ValueError(f"--dataset-size must be positive, got {self.dataset_size}")
        if self.batch_devices != "auto" and (
                not isinstance(self.batch_devices, int) or isinstance(self.batch_devices, bool)
                or self.batch_devices < 1):
            raise ValueError(f"--batch-devices must be a positive integer or auto, got "
                             f"{self.batch_devices!r}")


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


_GFLOP_CACHE: dict = {}

def auto_split_devices(algo: Algorithm, config, obs_dim: int, act_dim: int) -> int:
    """The CPU devices `--batch-devices auto` splits `algo`'s minibatch across on this machine:
    the devices of the last of its `split_batch` steps that one update's matmul FLOP reach
    (`cost.update_matmul_flops`, its jaxpr traced on shapes alone) and whose device count
    the batch divides, with 2 or more usable cores; else 1. It does not start JAX's backend,
    so the CLI asks JAX for exactly that many CPU devices: extra devices slow a program that
    runs on one (docs/performance.md#the-default---batch-devices-auto)."""
    steps = split_steps(algo)
    if not steps or usable_cores() < 2:
        return 1
    size = update_gflop(algo, config, obs_dim, act_dim)
    return max([1] + [count for gflop, count in steps
                      if size >= gflop and config.batch_size % count == 0])


def update_gflop(algo: Algorithm, config, obs_dim: int, act_dim: int) -> float:
    """Matmul GFLOP of one update (`cost.update_matmul_flops`, traced on shapes alone, so JAX's
    backend is not started), the size the CPU policies go by; cached: several ask."""
    from mqncqr.fast.cost import update_matmul_flops

    key = (algo.name, repr(config), obs_dim, act_dim)
    if key not in _GFLOP_CACHE:
        _GFLOP_CACHE[key] = update_matmul_flops(algo, config, obs_dim, act_dim) / 1e9
    return _GFLOP_CACHE[key]


def request_cpu_devices(count: int) -> None:
    """Ask JAX for `count` CPU devices, for `batch_devices` on a CPU (`auto`:
    :func:`auto_split_devices`). Only possible before JAX's first computation (the CLI calls
    it first thing); later, :func:`batch_mesh` says how many there are."""
    if count > 1 and jax.config.jax_num_cpu_devices < count:
        try:
            jax.config.update("jax_num_cpu_devices", count)
        except RuntimeError:  # JAX already started: batch_mesh explains what to do
            pass


def auto_batch_devices(algo: Algorithm, config, obs_dim: int, act_dim: int) -> int:
    """What `--batch-devices auto` means here: on a CPU backend, :func:`auto_split_devices`,
    or the largest of the algorithm's reached steps that JAX has the devices for (1 if none;
    a library caller who made fewer CPU devices gets fewer, not an error). Accelerators get
    1: one GPU has nothing to split, and several are unmeasured."""
    if jax.default_backend() != "cpu":
        return 1
    wanted = auto_split_devices(algo, config, obs_dim, act_dim)
    have = len(jax.devices())
    return max([1] + [count for _, count in split_steps(algo) if count <= min(wanted, have)
                      and config.batch_size % count == 0])


def batch_mesh(devices: int, batch_size: int) -> jax.sharding.Mesh | None:
    """The 1-D mesh ("batch",) of the default backend's first `devices` devices that a
    minibatch is split across (None for 1 device)."""
    if devices == 1:
        return None
    if batch_size % devices:
        raise ValueError(f"batch_size {batch_size} does not split across --batch-devices "
                         f"{devices}: choose a divisor of it")
    have = jax.devices()
    if len(have) < devices:
        raise ValueError(
            f"--batch-devices {devices} needs {devices} {jax.default_backend()} devices but "
            f"JAX has {len(have)}; on a CPU, set jax.config.update('jax_num_cpu_devices', "
            f"{devices}) (or XLA_FLAGS=--xla_force_host_platform_device_count={devices}) "
            "before JAX's first computation")
    return jax.sharding.Mesh(np.array(have[:devices]), ("batch",),
                             axis_types=(jax.sharding.AxisType.Auto,))


def replicated(tree, mesh: jax.sharding.Mesh | None):
    """`tree` on every device of `mesh` (on the default device without one)."""
    if mesh is None:
        return jax.device_put(tree)
    return jax.device_put(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


def compiler_options(algo: Algorithm, config, devices: int, obs_dim: int, act_dim: int
                     ) -> dict:
    """The XLA options `algo`'s chunk of updates compiles with: on a CPU backend, its
    `cpu_compiler_options` for the config, devices per minibatch and update size, if this
    XLA accepts them (an experimental option may go in a later one: then XLA's defaults),
    else none."""
    if jax.default_backend() != "cpu" or algo.cpu_compiler_options is None:
        return {}
    options = algo.cpu_compiler_options(  # the size only traced if the rule asks for it
        config, devices, lambda: update_gflop(algo, config, obs_dim, act_dim))
    return dict(options) if options and _xla_accepts(tuple(sorted(options.items()))) else {}


@functools.cache
def _xla_accepts(options: tuple) -> bool:
    try:
        jax.jit(lambda x: x + 1).lower(np.float32(1)).compile(dict(options))
    except Exception:  # noqa: BLE001 - whatever XLA refuses with, compile without them
        return False
    return True


def make_train_chunk(algo: Algorithm, config, num_updates: int, num_seeds: int | None = None,
                     mesh: jax.sharding.Mesh | None = None, options: dict | None = None):
    """Compiled (state, data, key) -> (state, mean metrics) running `num_updates` updates.

    With `num_seeds`, state and key carry a leading seed axis and the whole scan is vmapped
    over it; the dataset is shared. With a `mesh` (:func:`batch_mesh`), each minibatch is
    split across its devices and XLA partitions the update (the parameters' gradients are
    summed across them); give it state and data placed by :func:`replicated`. `options`:
    XLA compile options (:func:`compiler_options`).
    """
    sharding = None if mesh is None else jax.sharding.NamedSharding(
        mesh, jax.sharding.PartitionSpec("batch"))

    def chunk(state, data: Batch, key):
        size = data.rewards.shape[0]

        def body(state, step_key):
            index_key, update_key = jax.random.split(step_key)
            index = jax.random.randint(index_key, (config.batch_size,), 0, size)  # [B]
            batch = jax.tree.map(lambda x: x[index], data)
            if sharding is not None:  # the draw itself is the same on every device
                batch = jax.lax.with_sharding_constraint(batch, sharding)
            return algo.update(config, state, batch, update_key)

        with batch_split(mesh):  # blocked passes: one sum across devices each
            state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_updates))
        return state, jax.tree.map(jnp.mean, metrics)

    if num_seeds is not None:
        chunk = jax.vmap(chunk, in_axes=(0, None, 0))
    return jax.jit(chunk, compiler_options=options or None)


LOCK_FILE = ".writer.lock"  # in a run directory: held by the process that writes it


class RunDirBusy(ValueError):
    """Another live process writes this run directory."""


class RunDirLock:
    """An exclusive OS lock (flock) on OUT/.writer.lock for as long as a run writes OUT: a
    second writer is refused at once, and the OS releases the lock when the writer ends,
    crash or not. Readers (`evaluate`, `plot`) take no lock. Creates OUT if need be."""

    def __init__(self, out: str | Path, create: bool = True):
        self.out, self.create = Path(out), create
        self.fd = None

    def __enter__(self):
        try:
            import fcntl
        except ImportError:  # not a POSIX system: no lock
            return self
        try:
            if self.create:
                self.out.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise ValueError(f"cannot create output directory {self.out}: "
                             f"{err.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise RunDirBusy(f"{self.out} is being written by process {holder} (a live "
                             "`mqncqr train` or `compare`); wait for it or stop it: "
                             "`mqncqr evaluate` and `plot` can read the run meanwhile") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)  # closing releases the flock
            self.fd = None


def check_run_dir(out: str | Path) -> Path:
    """Refuse an output directory that exists and is not empty (nothing is overwritten)."""
    path = Path(out)
    if path.exists() and (not path.is_dir() or any(p.name != LOCK_FILE
                                                   for p in path.iterdir())):
        raise ValueError(f"output directory {path} exists and is not empty; choose another "
                         "--out, or add --resume to continue the run in it")
    return path


def prepare_run_dir(out: str | Path) -> Path:
    """Create the run directory; refuse a non-empty one so nothing is overwritten."""
    path = check_run_dir(out)
    try:
        (path / "checkpoints").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create output directory {path}: {err.strerror}") from None
    if not os.access(path, os.W_OK):
        raise ValueError(f"output directory {path} is not writable")
    return path


class _CsvLog:
    """CSV with a fixed header, flushed after every row so a crash loses little.

    On resume the file is cut back to the rows of steps <= `keep_until` (rows written after
    the checkpoint was taken are recomputed identically) and appended to.
    """

    def __init__(self, path: Path, columns, keep_until: int | None = None):
        self.columns = list(columns)
        kept = []
        if keep_until is not None and path.exists():
            try:
                with open(path, newline="", encoding="utf-8") as f:
                    reader = csv.DictReader(f)
                    self.columns = list(reader.fieldnames or self.columns)
                    kept = [r for r in reader if r.get("step") and int(r["step"]) <= keep_until]
            except (ValueError, csv.Error) as err:  # a damaged row, bytes that are not UTF-8
                raise ValueError(f"{path} cannot be read to resume the run: {err}") from None
        self.file = open(path, "w", newline="")  # noqa: SIM115
        self.writer = csv.DictWriter(self.file, self.columns, extrasaction="ignore")
        self.writer.writeheader()
        self.writer.writerows(kept)
        self.file.flush()

    def write(self, row: dict) -> None:
        self.writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in self.columns})
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class TrainingInterrupted(Exception):
    """Ctrl-C during training: a checkpoint was saved; the message says how to resume."""


class TrainingDiverged(FloatingPointError):
    """A chunk of updates gave non-finite metrics; the message says what is kept."""


class _StopOnSigint:
    """The first Ctrl-C asks the loop to stop after the current compiled call; the second
    one interrupts at once (without a checkpoint)."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\nmqncqr: stopping after the current chunk of updates to save a checkpoint "
              "(Ctrl-C again to abort without one)", file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def dataset_fingerprint(dataset: TransitionDataset) -> str:
    """sha256 of the arrays: a resumed run must see exactly the data it started with."""
    digest = hashlib.sha256()
    for key in ("observations", "actions", "rewards", "next_observations", "dones"):
        digest.update(np.ascontiguousarray(getattr(dataset, key)).tobytes())
    return digest.hexdigest()


def save_checkpoint(path: Path, state, loop: dict) -> None:
    """Atomically write {state, loop} as msgpack (no pickle)."""
    payload = {"state": serialization.to_state_dict(state), "loop": loop}
    write_bytes_atomic(path, serialization.msgpack_serialize(payload))


def load_checkpoint(path: Path, template):
    """(state, loop dict) from a checkpoint; ValueError naming the file if it is unreadable."""
    if not path.is_file():
        raise ValueError(f"{path} not found")
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        state = serialization.from_state_dict(template, raw["state"])
        loop = dict(raw["loop"])
    except Exception as err:  # msgpack and flax raise several types on damaged input
        raise ValueError(f"{path} cannot be read: {err}") from None
    # flax restores whatever shapes the file holds: a config.json edited after the run (a
    # hidden size, say) must be refused here, not crash deep inside the network
    for (where, want), got in zip(jax.tree_util.tree_flatten_with_path(template)[0],
                                  jax.tree.leaves(state), strict=True):
        if np.shape(want) != np.shape(got):
            raise ValueError(f"{path}: {jax.tree_util.keystr(where)} has shape {np.shape(got)}"
                             f" but the run's config.json implies {np.shape(want)}")
    return state, loop


class _RunHost:
    """The host side of one run directory: its loop position, logs, checkpoints, best score."""

    def __init__(self, algo: Algorithm, config, run: RunArgs, dataset: TransitionDataset,
                 out: Path, resume: bool, fingerprint: str, vmapped_seeds: tuple = (),
                 batch_devices: int = 1, options: dict | None = None):
        self.run, self.out = run, Path(out)
        self.loop = {"step": 0, "chunk": 0, "best_step": None, "best_score": None}
        self.resume = resume
        saved = None
        if not resume:
            self.out = prepare_run_dir(self.out)
        else:
            saved = read_json(self.out / "config.json")
            if saved["dataset"].get("fingerprint") != fingerprint:
                raise ValueError(f"{self.out}: the dataset differs from the one the run "
                                 "started with")
        record = {
            "algo": algo.name, "run": dataclasses.asdict(run),
            "config": dataclasses.asdict(config), "dataset": {
                "source": dataset.source, "size": len(dataset), "obs_dim": dataset.obs_dim,
                "act_dim": dataset.act_dim, "fingerprint": fingerprint,
                "metadata": dataset.metadata},
            "jax": {"version": jax.__version__, "backend": jax.default_backend(),
                    "batch_devices": batch_devices,  # what --batch-devices came to
                    "compiler_options": options or {}},
        }
        if vmapped_seeds:
            record["vmapped_with_seeds"] = list(vmapped_seeds)
        # the code that started the run (None: a run older than this record), and the code of
        # its latest resume where that differs
        record["source"] = this_source() if saved is None else saved.get("source")
        if record["source"] != this_source():
            record["resumed_with_source"] = this_source()
        self.record = record
        self.progress_log = self.eval_log = self.writer = self.mirror = None
        self.last_eval = None
        self.saved_step = None  # of checkpoints/last.msgpack, once there is one

    def restore(self, template):
        last = self.out / "checkpoints" / "last.msgpack"
        if not last.is_file():
            raise ValueError(f"{self.out} has no checkpoint to resume from (the run stopped "
                             "before its first one): remove it or choose another --out")
        state, self.loop = load_checkpoint(last, template)
        self.saved_step = self.loop["step"]
        if self.loop["step"] > self.run.steps:
            raise ValueError(f"{self.out} is already at step {self.loop['step']} > --steps "
                             f"{self.run.steps}")
        if self.loop["step"] == self.run.steps and (self.out / "summary.json").is_file():
            raise ValueError(f"{self.out} finished at step {self.run.steps} (summary.json "
                             "kept); pass --steps with more to train it longer")
        return state

    def open(self):
        keep = self.loop["step"] if self.resume else None
        self.eval_log = _CsvLog(self.out / "eval.csv", ("step",) + EVAL_KEYS, keep)
        if self.resume and (self.out / "progress.csv").exists():
            self.progress_log = _CsvLog(self.out / "progress.csv", PROGRESS_COLUMNS, keep)
        self.writer = _tensorboard(self.out, keep)
        # after the logs were read back: a resume refused for a damaged log leaves the
        # run's config.json as it was
        write_json_atomic(self.out / "config.json", self.record)
        if self.run.wandb:
            from mqncqr.wandb_sink import WandbSink

            self.mirror = WandbSink(self.out, self.record, self.run.wandb_project)

    def checkpoint(self, state, name: str = "last.msgpack") -> None:
        save_checkpoint(self.out / "checkpoints" / name, state, self.loop)
        if name == "last.msgpack":
            self.saved_step = self.loop["step"]

    def log(self, metrics: dict, done: int) -> None:
        if self.progress_log is None:
            extra = [k for k in sorted(metrics) if k not in PROGRESS_COLUMNS]
            self.progress_log = _CsvLog(self.out / "progress.csv", PROGRESS_COLUMNS + tuple(extra))
        self.progress_log.write(dict(metrics, step=done))  # the diverged row too: the record
        bad = [k for k, v in metrics.items() if not np.isfinite(v)]
        if bad:
            kept = ("no checkpoint had been saved yet" if self.saved_step is None else
                    f"checkpoints/last.msgpack (step {self.saved_step}) is kept")
            raise TrainingDiverged(f"{self.out}: training diverged, non-finite {', '.join(bad)} "
                                   f"at step {done}; {kept}. Lower the learning rates or check "
                                   "the scale of the dataset's rewards")
        self.scalars({f"train/{k}": v for k, v in metrics.items()}, done)

    def evaluate(self, state, policy, env, task, done: int) -> None:
        self.last_eval = evaluate(env, policy, self.run.eval_episodes, self.run.seed + done,
                                  task.max_steps, task.reference)
        self.eval_log.write(dict(self.last_eval, step=done))
        self.scalars({f"eval/{k}": self.last_eval[k]
                      for k in ("mean_return", "worst_0.1_return", "violation_ratio")}, done)
        score = self.last_eval["worst_0.1_return"]
        if self.loop["best_score"] is None or score > self.loop["best_score"]:
            self.loop.update(best_step=done, best_score=score)
            self.checkpoint(state, "best.msgpack")

    def scalars(self, values: dict, step: int) -> None:
        """TensorBoard's scalars, mirrored to W&B with --wandb."""
        if self.writer is not None:
            for k, v in values.items():
                self.writer.add_scalar(k, v, step)
        if self.mirror is not None:
            self.mirror.log(values, step)

    def end_mirror(self, summary: dict | None = None) -> None:
        """End the W&B run: with the summary, or (None) as failed."""
        if self.mirror is not None:
            self.mirror.finish(summary)
            self.mirror = None

    def close(self) -> None:
        for handle in (self.progress_log, self.eval_log, self.writer):
            if handle is not None:
                handle.close()

    def finish(self, algo, config, state, policy, env, task, first: int, train_time: float):
        returns = evaluate(env, policy, self.run.final_episodes, self.run.seed + 10**6,
                           task.max_steps, task.reference, with_returns=True)
        summary = {"algo": algo.name, "dataset": self.run.dataset,
                   "risk": getattr(config, "risk", "neutral"), "steps": self.run.steps,
                   "seed": self.run.seed,
                   "final": {k: v for k, v in returns.items() if k != "returns"},
                   "best": {"step": self.loop["best_step"],
                            "worst_0.1_return": self.loop["best_score"]},
                   "train_time_s": train_time,
                   "updates_per_s": (self.run.steps - first) / train_time,
                   "batch_devices": self.record["jax"]["batch_devices"],
                   "compiler_options": self.record["jax"]["compiler_options"],
                   "final_returns": [float(r) for r in returns["returns"]]}
        if "vmapped_with_seeds" in self.record:
            summary["vmapped_with_seeds"] = self.record["vmapped_with_seeds"]
        write_json_atomic(self.out / "summary.json", summary)
        self.end_mirror(summary)
        return summary


def _stack(trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def _member(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def train(algo: Algorithm, config, run: RunArgs, dataset: TransitionDataset, task, out: Path,
          resume: bool = False):
    """Train `algo` on `dataset`, evaluate on `task`'s env, write the run directory.

    With `resume`, continue the run in `out` from checkpoints/last.msgpack: parameters, step,
    random stream and logs continue exactly as if the run had never stopped.
    Ctrl-C saves a checkpoint and raises TrainingInterrupted. Returns (state, summary).
    """
    states, summaries = train_seeds(algo, config, [run], dataset, task, [out], resume)
    return states[0], summaries[0]


def train_seeds(algo: Algorithm, config, runs: list[RunArgs], dataset: TransitionDataset,
                task, outs: list, resume: bool = False):
    """Train several seeds of one configuration in one compiled program (vmap over seeds).

    `runs` differ only in their seed; each seed gets its own run directory in `outs`, and
    seed i gives what a single run with seed i gives (up to float rounding: vmap may
    reorder reductions). One run is trained without vmap. Returns (states, summaries).
    """
    if len(runs) != len(outs) or not runs:
        raise ValueError("give one output directory per run")
    for run in runs:
        run.validate()
        if dataclasses.replace(run, seed=runs[0].seed, out=runs[0].out) != runs[0]:
            raise ValueError("runs trained together may differ only in their seed")
        if run.dataset != task.name:
            raise ValueError(f"RunArgs.dataset is {run.dataset!r} but the task is {task.name!r}")
    seeds = [run.seed for run in runs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds trained together must differ, got {seeds}")
    config.validate()
    run = runs[0]
    if run.wandb:  # before any directory is made
        from mqncqr.wandb_sink import require

        require()
    devices = run.batch_devices
    if devices == "auto":
        devices = auto_batch_devices(algo, config, dataset.obs_dim, dataset.act_dim)
    mesh = batch_mesh(devices, config.batch_size)
    options = compiler_options(algo, config, devices, dataset.obs_dim, dataset.act_dim)
    fingerprint = dataset_fingerprint(dataset)
    if not resume:  # every seed's directory is checked before any is created
        for out in outs:
            check_run_dir(out)
    env = task.make_env()  # before any directory is made: an env that cannot be built
    with contextlib.ExitStack() as locks:  # one writer per run directory, until the summary
        for out in outs:
            locks.enter_context(RunDirLock(out, create=not resume))
        return _train_locked(algo, config, runs, dataset, task, outs, resume, env, seeds,
                             devices, mesh, options, fingerprint)


def _train_locked(algo: Algorithm, config, runs: list[RunArgs], dataset: TransitionDataset,
                  task, outs: list, resume: bool, env, seeds: list, devices: int, mesh,
                  options: dict, fingerprint: str):
    """`train_seeds` once its run directories are locked."""
    run, multi = runs[0], len(runs) > 1
    hosts = [_RunHost(algo, config, r, dataset, o, resume, fingerprint,
                      tuple(seeds) if multi else (), devices, options)
             for r, o in zip(runs, outs, strict=True)]
    key_pairs = [jax.random.split(jax.random.PRNGKey(s)) for s in seeds]
    states = [algo.init(config, dataset.obs_dim, dataset.act_dim, k[0]) for k in key_pairs]
    train_keys = [k[1] for k in key_pairs]
    if resume:
        states = [h.restore(s) for h, s in zip(hosts, states, strict=True)]
        if len({(h.loop["step"], h.loop["chunk"]) for h in hosts}) > 1:
            raise ValueError("the seeds' checkpoints are at different steps: "
                             + ", ".join(f"{h.out} at {h.loop['step']}" for h in hosts))
    state = replicated(_stack(states) if multi else states[0], mesh)
    data = replicated(dataset.as_batch(), mesh)
    policy_fn = jax.jit(lambda state, obs: algo.act(config, state, obs))

    def member(i):
        return _member(state, i) if multi else state

    def policy_of(s):
        return lambda obs: np.asarray(policy_fn(s, jnp.asarray(obs, jnp.float32)))

    def checkpoint_all():
        for i, host in enumerate(hosts):
            host.checkpoint(member(i))

    chunks = {}
    loop = hosts[0].loop
    done = first = loop["step"]
    bar = None
    start = time.perf_counter()
    since_checkpoint = 0
    chunk_ends = []  # (time, step) after each compiled call, for the duration estimate
    try:
        with _StopOnSigint() as stop:
            for host in hosts:
                host.open()
            bar = _progress_bar(run, done)
            while done < run.steps:
                if stop.requested:
                    checkpoint_all()
                    parents = {h.out.parent for h in hosts}
                    where = (str(hosts[0].out) if not multi else str(parents.pop())
                             if len(parents) == 1 else " ".join(str(h.out) for h in hosts))
                    raise TrainingInterrupted(
                        f"interrupted at step {done} of {run.steps}; checkpoint saved. Resume "
                        f"with: mqncqr train --resume --out {where}")
                n = min(run.scan_steps, run.steps - done)
                if n not in chunks:
                    chunks[n] = make_train_chunk(algo, config, n, len(runs) if multi else None,
                                                 mesh=mesh, options=options)
                chunk_keys = [jax.random.fold_in(k, loop["chunk"]) for k in train_keys]
                state, metrics = chunks[n](state, data,
                                           jnp.stack(chunk_keys) if multi else chunk_keys[0])
                metrics = jax.device_get(metrics)
                done += n
                since_checkpoint += n
                evaluate_now = bool(run.eval_every) and (done % run.eval_every < n
                                                         or done == run.steps)
                for i, host in enumerate(hosts):
                    host.loop.update(step=done, chunk=host.loop["chunk"] + 1)
                    host.log({k: float(v[i] if multi else v) for k, v in metrics.items()}, done)
                    if evaluate_now:
                        host.evaluate(member(i), policy_of(member(i)), env, task, done)
                if evaluate_now or since_checkpoint >= run.checkpoint_every or done == run.steps:
                    checkpoint_all()
                    since_checkpoint = 0
                chunk_ends.append((time.perf_counter(), done))
                if len(chunk_ends) == 2:  # the first call compiled: time the second
                    _announce_duration(run, chunk_ends, bar)
                if bar is not None:
                    bar.update(n)
                    speed = (done - first) / (time.perf_counter() - start)
                    loss = metrics.get("critic_loss", metrics["actor_loss"])
                    post = {"speed": format_rate(speed), "loss": f"{float(np.mean(loss)):.3g}"}
                    evals = [h.last_eval for h in hosts if h.last_eval is not None]
                    if evals:
                        post["mean"] = f"{np.mean([e['mean_return'] for e in evals]):.2f}"
                        post["worst0.1"] = f"{np.mean([e['worst_0.1_return'] for e in evals]):.2f}"
                    bar.set_postfix(post)
    except BaseException:
        for host in hosts:
            host.end_mirror()  # the W&B run ends as failed; the directory's files stay
        raise
    finally:
        for handle in [*hosts, bar]:
            if handle is not None:
                handle.close()
    train_time = time.perf_counter() - start
    finals = [member(i) for i in range(len(hosts))]
    summaries = [host.finish(algo, config, s, policy_of(s), env, task, first, train_time)
                 for host, s in zip(hosts, finals, strict=True)]
    return finals, summaries


def format_rate(updates_per_s: float) -> str:
    """A rate that reads well from hours per update to thousands per second."""
    if updates_per_s >= 10:
        return f"{updates_per_s:.0f} updates/s"
    if updates_per_s >= 1:
        return f"{updates_per_s:.1f} updates/s"
    if updates_per_s > 0:
        return f"{1 / updates_per_s:.1f} s/update"
    return "no updates yet"


def format_duration(seconds: float) -> str:
    minutes = seconds / 60
    if minutes < 1:
        return f"{seconds:.0f} s"
    if minutes < 90:
        return f"{minutes:.0f} min"
    if minutes < 48 * 60:
        return f"{minutes / 60:.1f} h"
    return f"{minutes / 60 / 24:.1f} days"


def _announce_duration(run: RunArgs, chunk_ends: list, bar) -> None:
    """After the second compiled call (the first one compiles): how long the rest will take,
    said once when it is more than a minute (evaluations are not counted)."""
    (t1, s1), (t2, s2) = chunk_ends[:2]
    rate = (s2 - s1) / max(t2 - t1, 1e-9)
    left = (run.steps - s2) / rate
    if left < 60:
        return
    text = (f"mqncqr: note: {format_rate(rate)}: the remaining {run.steps - s2} updates take "
            f"about {format_duration(left)} (evaluations not counted)")
    if bar is not None:
        bar.write(text, file=sys.stderr)
    else:
        print(text, file=sys.stderr, flush=True)


def _tensorboard(out: Path, purge_step: int | None = None):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # optional: CSV is the record of truth
        return None
    return SummaryWriter(str(out / "tb"), purge_step=purge_step)


def _progress_bar(run: RunArgs, initial: int = 0):
    if not run.progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=run.steps, initial=initial, unit="upd", dynamic_ncols=True)


CHECKPOINTS = ("last", "best")


def read_run_config(run_dir: str | Path):
    """(algo, config, run args, dataset dims) saved in RUN_DIR/config.json.

    Raises ValueError naming the file when it is missing or malformed.
    """
    config_path = Path(run_dir) / "config.json"
    if not config_path.is_file():
        raise ValueError(f"{config_path} not found: is {run_dir} a run directory?")
    saved = _read_configuration_json(config_path)
    algo, config, run = _configuration_of(saved, str(config_path))
    try:
        dims = saved["dataset"]["obs_dim"], saved["dataset"]["act_dim"]
    except (KeyError, TypeError) as err:
        raise ValueError(f"{config_path} is malformed: {err}") from None
    return algo, config, run, dims


def _read_configuration_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is malformed: {err}") from None


def _configuration_of(saved: dict, source: str):
    """(algo, config, run args) of a configuration record {"algo", "config", "run"}."""
    from mqncqr.algos import get_algorithm

    if not isinstance(saved, dict):
        raise ValueError(f"{source} is malformed: not a JSON object")
    try:
        algo = get_algorithm(saved["algo"])
        fields = {f.name: f for f in dataclasses.fields(algo.config_cls)}
        values = {k: tuple(v) if isinstance(v, list) and k in fields else v
                  for k, v in algo.upgrade_config(saved["config"]).items()}
        config = algo.config_cls(**values)
        run = saved.get("run", {})
        run = RunArgs(**{**run, "preset": tuple(run.get("preset", ())),
                         "seeds": tuple(run.get("seeds", ()))})
        run.validate()  # a hand-edited value of the wrong type fails here, not later
        config.validate()
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"{source} is malformed: {err}") from None
    return algo, config, run


def read_config_file(path: str | Path):
    """(algo, config, run args) of a run directory's config.json (the directory itself may be
    given) or of a file `mqncqr presets --show` wrote."""
    path = Path(path)
    if path.is_dir():
        path = path / "config.json"
    if not path.is_file():
        raise ValueError(f"--config {path}: no such file")
    return _configuration_of(_read_configuration_json(path), str(path))


def preset_configuration(name: str, algo_name: str = "mqn-cqr") -> dict:
    """A configuration record of `algo_name`'s defaults with preset `name` applied (and the
    run settings it sets), for `mqncqr train --config`."""
    from mqncqr.algos import get_algorithm
    from mqncqr.algos.presets import apply_presets, run_presets

    algo = get_algorithm(algo_name)
    config = apply_presets(algo.default_config(), [name])
    run = RunArgs(algo=algo.name, preset=(name,), **run_presets([name]))
    return {"algo": algo.name, "config": dataclasses.asdict(config),
            "run": dataclasses.asdict(run)}


def load_run(run_dir: str | Path, checkpoint: str = "last"):
    """(algo, config, run args, state, loop) of a run directory's `last` or `best` checkpoint.

    Raises ValueError with the file and the problem when something is missing or malformed.
    """
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"--checkpoint must be one of {CHECKPOINTS}, got {checkpoint!r}")
    path = Path(run_dir) / "checkpoints" / f"{checkpoint}.msgpack"
    algo, config, run, dims = read_run_config(run_dir)
    if not path.is_file():
        if checkpoint == "best" and (path.parent / "last.msgpack").is_file():
            raise ValueError(f"{path} not found: the best checkpoint is saved at evaluations, "
                             f"and {run_dir} had none (--eval-every 0?); use --checkpoint last")
        raise ValueError(f"{path} not found: is {run_dir} a run directory?")
    template = algo.init(config, *dims, jax.random.PRNGKey(0))
    state, loop = load_checkpoint(path, template)
    return algo, config, run, state, loop


def evaluate_run(run_dir: str | Path, episodes: int = 100, seed: int | None = None,
                 checkpoint: str = "last") -> dict:
    """Evaluate a run's policy and write RUN_DIR/evaluation.json (`evaluate.EVAL_KEYS`)."""
    from mqncqr.tasks import get_task, is_builtin

    if episodes < 1:
        raise ValueError(f"--episodes must be positive, got {episodes}")
    algo, config, run, state, loop = load_run(run_dir, checkpoint)
    recorded = None  # a file's record in config.json: the file itself need not be there
    if not is_builtin(run.dataset):
        recorded = read_json(Path(run_dir) / "config.json").get("dataset") or {}
        if not {"obs_dim", "act_dim", "size"} <= set(recorded):
            recorded = None  # a record without them: read the file
    task = get_task(run.dataset, run.env, run.stochastic, recorded)
    policy_fn = jax.jit(lambda obs: algo.act(config, state, obs))
    result = evaluate(task.make_env(),
                      lambda obs: np.asarray(policy_fn(jnp.asarray(obs, jnp.float32))),
                      episodes, run.seed + 2 * 10**6 if seed is None else seed,
                      task.max_steps, task.reference)
    result = dict(result, checkpoint=checkpoint, step=loop["step"])
    write_json_atomic(Path(run_dir) / "evaluation.json", result)
    return result
