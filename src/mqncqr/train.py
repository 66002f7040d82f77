"""The fused training loop shared by every algorithm, and the run directory of SPEC 7.

The dataset is moved to the device once; each compiled call runs `scan_steps` updates in
one `lax.scan`, drawing minibatch indices inside, and returns metrics averaged over them.
The host only logs, evaluates and checkpoints between those calls.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from mqncqr.algos import Algorithm
from mqncqr.data.dataset import Batch, TransitionDataset
from mqncqr.evaluate import EVAL_KEYS, evaluate
from mqncqr.io import write_bytes_atomic, write_json_atomic

PROGRESS_COLUMNS = ("step", "critic_loss", "actor_loss", "crossing_ratio", "z_low", "z_mean",
                    "z_high", "q_data", "q_random")


@dataclasses.dataclass
class RunArgs:
    """What to train on and how long; the algorithm's own hyperparameters live in its config."""

    algo: str = "mqn-cqr"
    """Algorithm: mqn-cqr, iqn-cqr (alias codac), cql, oraac or bc."""
    dataset: str = "pointmass"
    """Built-in dataset name (pointmass, two-paths, two-paths-L)."""
    steps: int = 20_000
    """Number of gradient updates."""
    seed: int = 0
    """Training seed (network initialisation, minibatches, evaluation episodes)."""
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

    def validate(self) -> None:
        for name in ("steps", "scan_steps", "final_episodes", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, "
                                 f"got {getattr(self, name)}")
        if self.eval_every < 0 or self.eval_episodes < 1:
            raise ValueError("--eval-every must be >= 0 and --eval-episodes positive")
        if self.dataset_size is not None and self.dataset_size < 1:
            raise ValueError(f"--dataset-size must be positive, got {self.dataset_size}")


def make_train_chunk(algo: Algorithm, config, num_updates: int):
    """Compiled (state, data, key) -> (state, mean metrics) running `num_updates` updates."""

    def chunk(state, data: Batch, key):
        size = data.rewards.shape[0]

        def body(state, step_key):
            index_key, update_key = jax.random.split(step_key)
            index = jax.random.randint(index_key, (config.batch_size,), 0, size)  # [B]
            batch = jax.tree.map(lambda x: x[index], data)
            return algo.update(config, state, batch, update_key)

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_updates))
        return state, jax.tree.map(jnp.mean, metrics)

    return jax.jit(chunk)


def prepare_run_dir(out: str | Path) -> Path:
    """Create the run directory; refuse a non-empty one so nothing is overwritten."""
    path = Path(out)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ValueError(f"output directory {path} exists and is not empty; choose another "
                         "--out, or add --resume to continue the run in it")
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
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                self.columns = list(reader.fieldnames or self.columns)
                kept = [r for r in reader if r.get("step") and int(r["step"]) <= keep_until]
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
    return state, loop


def train(algo: Algorithm, config, run: RunArgs, dataset: TransitionDataset, task, out: Path,
          resume: bool = False):
    """Train `algo` on `dataset`, evaluate on `task`'s env, write the run directory.

    With `resume`, continue the run in `out` from checkpoints/last.msgpack: parameters, step,
    random stream and logs continue exactly as if the run had never stopped.
    Ctrl-C saves a checkpoint and raises TrainingInterrupted.
    """
    run.validate()
    config.validate()
    if run.dataset != task.name:
        raise ValueError(f"RunArgs.dataset is {run.dataset!r} but the task is {task.name!r}")
    out = Path(out)
    fingerprint = dataset_fingerprint(dataset)
    risk = getattr(config, "risk", "neutral")
    init_key, train_key = jax.random.split(jax.random.PRNGKey(run.seed))
    state = algo.init(config, dataset.obs_dim, dataset.act_dim, init_key)
    loop = {"step": 0, "chunk": 0, "best_step": None, "best_score": None}
    if resume:
        saved = json.loads((out / "config.json").read_text())
        if saved["dataset"].get("fingerprint") != fingerprint:
            raise ValueError(f"{out}: the dataset differs from the one the run started with")
        state, loop = load_checkpoint(out / "checkpoints" / "last.msgpack", state)
        if loop["step"] > run.steps:
            raise ValueError(f"{out} is already at step {loop['step']} > --steps {run.steps}")
    else:
        out = prepare_run_dir(out)
    write_json_atomic(out / "config.json", {
        "algo": algo.name, "run": dataclasses.asdict(run),
        "config": dataclasses.asdict(config), "dataset": {
            "source": dataset.source, "size": len(dataset), "obs_dim": dataset.obs_dim,
            "act_dim": dataset.act_dim, "fingerprint": fingerprint,
            "metadata": dataset.metadata},
        "jax": {"version": jax.__version__, "backend": jax.default_backend()},
    })
    eval_seed = run.seed
    data = jax.device_put(dataset.as_batch())
    policy_fn = jax.jit(lambda state, obs: algo.act(config, state, obs))
    env = task.make_env()

    def policy_of(state):
        return lambda obs: np.asarray(policy_fn(state, jnp.asarray(obs, jnp.float32)))

    def checkpoint(name="last.msgpack"):
        save_checkpoint(out / "checkpoints" / name, state, loop)

    chunks = {}
    done = first = loop["step"]
    keep = done if resume else None
    progress_log = eval_log = writer = bar = None
    last_eval = None
    start = time.perf_counter()
    since_checkpoint = 0
    try:
        with _StopOnSigint() as stop:
            eval_log = _CsvLog(out / "eval.csv", ("step",) + EVAL_KEYS, keep)
            if resume and (out / "progress.csv").exists():
                progress_log = _CsvLog(out / "progress.csv", PROGRESS_COLUMNS, keep)
            writer = _tensorboard(out, done if resume else None)
            bar = _progress_bar(run, done)
            while done < run.steps:
                if stop.requested:
                    checkpoint()
                    raise TrainingInterrupted(
                        f"interrupted at step {done} of {run.steps}; checkpoint saved. Resume "
                        f"with: mqncqr train --resume --out {out}")
                n = min(run.scan_steps, run.steps - done)
                if n not in chunks:
                    chunks[n] = make_train_chunk(algo, config, n)
                state, metrics = chunks[n](state, data, jax.random.fold_in(train_key,
                                                                           loop["chunk"]))
                metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
                done += n
                since_checkpoint += n
                loop.update(step=done, chunk=loop["chunk"] + 1)
                if progress_log is None:
                    extra = [k for k in sorted(metrics) if k not in PROGRESS_COLUMNS]
                    progress_log = _CsvLog(out / "progress.csv", PROGRESS_COLUMNS + tuple(extra))
                progress_log.write(dict(metrics, step=done))
                if writer is not None:
                    for k, v in metrics.items():
                        writer.add_scalar(f"train/{k}", v, done)
                if not all(np.isfinite(v) for v in metrics.values()):
                    bad = [k for k, v in metrics.items() if not np.isfinite(v)]
                    raise FloatingPointError(f"non-finite metrics at step {done}: {bad}; the "
                                             "last good checkpoint is kept")
                evaluated = False
                if run.eval_every and (done % run.eval_every < n or done == run.steps):
                    last_eval = evaluate(env, policy_of(state), run.eval_episodes,
                                         eval_seed + done, task.max_steps, task.reference)
                    eval_log.write(dict(last_eval, step=done))
                    evaluated = True
                    if writer is not None:
                        for k in ("mean_return", "worst_0.1_return", "violation_ratio"):
                            writer.add_scalar(f"eval/{k}", last_eval[k], done)
                    score = last_eval["worst_0.1_return"]
                    if loop["best_score"] is None or score > loop["best_score"]:
                        loop.update(best_step=done, best_score=score)
                        checkpoint("best.msgpack")
                if evaluated or since_checkpoint >= run.checkpoint_every or done == run.steps:
                    checkpoint()
                    since_checkpoint = 0
                if bar is not None:
                    bar.update(n)
                    speed = (done - first) / (time.perf_counter() - start)
                    post = {"upd/s": f"{speed:.0f}",
                            "loss": f"{metrics.get('critic_loss', metrics['actor_loss']):.3g}"}
                    if last_eval is not None:
                        post["mean"] = f"{last_eval['mean_return']:.2f}"
                        post["worst0.1"] = f"{last_eval['worst_0.1_return']:.2f}"
                    bar.set_postfix(post)
    finally:
        for handle in (progress_log, eval_log, writer, bar):
            if handle is not None:
                handle.close()
    train_time = time.perf_counter() - start
    returns = evaluate(env, policy_of(state), run.final_episodes, eval_seed + 10**6,
                       task.max_steps, task.reference, with_returns=True)
    final = {k: v for k, v in returns.items() if k != "returns"}
    summary = {"algo": algo.name, "dataset": run.dataset, "risk": risk, "steps": run.steps,
               "seed": run.seed, "final": final,
               "best": {"step": loop["best_step"], "worst_0.1_return": loop["best_score"]},
               "train_time_s": train_time,
               "updates_per_s": (run.steps - first) / train_time,
               "final_returns": [float(r) for r in returns["returns"]]}
    write_json_atomic(out / "summary.json", summary)
    return state, summary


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
    from mqncqr.algos import get_algorithm

    config_path = Path(run_dir) / "config.json"
    if not config_path.is_file():
        raise ValueError(f"{config_path} not found: is {run_dir} a run directory?")
    try:
        saved = json.loads(config_path.read_text())
        algo = get_algorithm(saved["algo"])
        config = algo.config_cls(**saved["config"])
        run = RunArgs(**{**saved["run"], "preset": tuple(saved["run"].get("preset", ()))})
        dims = saved["dataset"]["obs_dim"], saved["dataset"]["act_dim"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{config_path} is malformed: {err}") from None
    return algo, config, run, dims


def load_run(run_dir: str | Path, checkpoint: str = "last"):
    """(algo, config, run args, state, loop) of a run directory's `last` or `best` checkpoint.

    Raises ValueError with the file and the problem when something is missing or malformed.
    """
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"--checkpoint must be one of {CHECKPOINTS}, got {checkpoint!r}")
    path = Path(run_dir) / "checkpoints" / f"{checkpoint}.msgpack"
    algo, config, run, dims = read_run_config(run_dir)
    if not path.is_file():
        raise ValueError(f"{path} not found: is {run_dir} a run directory?")
    template = algo.init(config, *dims, jax.random.PRNGKey(0))
    state, loop = load_checkpoint(path, template)
    return algo, config, run, state, loop


def evaluate_run(run_dir: str | Path, episodes: int = 100, seed: int | None = None,
                 checkpoint: str = "last") -> dict:
    """Evaluate a run's policy and write RUN_DIR/evaluation.json (SPEC 5 keys)."""
    from mqncqr.tasks import get_task

    if episodes < 1:
        raise ValueError(f"--episodes must be positive, got {episodes}")
    algo, config, run, state, loop = load_run(run_dir, checkpoint)
    task = get_task(run.dataset)
    policy_fn = jax.jit(lambda obs: algo.act(config, state, obs))
    result = evaluate(task.make_env(),
                      lambda obs: np.asarray(policy_fn(jnp.asarray(obs, jnp.float32))),
                      episodes, run.seed + 2 * 10**6 if seed is None else seed,
                      task.max_steps, task.reference)
    result = dict(result, checkpoint=checkpoint, step=loop["step"])
    write_json_atomic(Path(run_dir) / "evaluation.json", result)
    return result
