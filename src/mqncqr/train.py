"""The fused training loop shared by every algorithm, and the run directory of SPEC 7.

The dataset is moved to the device once; each compiled call runs `scan_steps` updates in
one `lax.scan`, drawing minibatch indices inside, and returns metrics averaged over them.
The host only logs, evaluates and checkpoints between those calls.
"""

from __future__ import annotations

import csv
import dataclasses
import json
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
    """Algorithm: mqn-cqr or iqn-cqr (alias codac)."""
    dataset: str = "two-paths"
    """Built-in dataset name (two-paths, two-paths-L)."""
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
    progress: bool = True
    """Show a progress bar."""

    def validate(self) -> None:
        for name in ("steps", "scan_steps", "final_episodes"):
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
        raise ValueError(f"output directory {path} exists and is not empty; choose another --out")
    try:
        (path / "checkpoints").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create output directory {path}: {err.strerror}") from None
    return path


class _CsvLog:
    """Append-only CSV with a fixed header; flushed after every row so a crash loses little."""

    def __init__(self, path: Path, columns):
        self.columns = list(columns)
        self.file = open(path, "w", newline="")  # noqa: SIM115
        self.writer = csv.DictWriter(self.file, self.columns, extrasaction="ignore")
        self.writer.writeheader()

    def write(self, row: dict) -> None:
        self.writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in self.columns})
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def train(algo: Algorithm, config, run: RunArgs, dataset: TransitionDataset, task, out: Path):
    """Train `algo` on `dataset`, evaluate on `task`'s env, write the run directory."""
    run.validate()
    config.validate()
    out = prepare_run_dir(out)
    risk = getattr(config, "risk", "neutral")
    write_json_atomic(out / "config.json", {
        "algo": algo.name, "run": dataclasses.asdict(run),
        "config": dataclasses.asdict(config), "dataset": {
            "source": dataset.source, "size": len(dataset), "obs_dim": dataset.obs_dim,
            "act_dim": dataset.act_dim, "metadata": dataset.metadata},
        "jax": {"version": jax.__version__, "backend": jax.default_backend()},
    })
    init_key, train_key, eval_seed = (*jax.random.split(jax.random.PRNGKey(run.seed)),
                                      run.seed)
    state = algo.init(config, dataset.obs_dim, dataset.act_dim, init_key)
    data = jax.device_put(dataset.as_batch())
    policy_fn = jax.jit(lambda state, obs: algo.act(config, state, obs))
    env = task.make_env()

    def policy_of(state):
        return lambda obs: np.asarray(policy_fn(state, jnp.asarray(obs, jnp.float32)))

    chunks = {}
    progress_log = eval_log = writer = bar = None
    done, last_eval = 0, None
    start = time.perf_counter()
    try:
        eval_log = _CsvLog(out / "eval.csv", ("step",) + EVAL_KEYS)
        writer = _tensorboard(out)
        bar = _progress_bar(run)
        chunk_index = 0
        while done < run.steps:
            n = min(run.scan_steps, run.steps - done)
            if n not in chunks:
                chunks[n] = make_train_chunk(algo, config, n)
            state, metrics = chunks[n](state, data, jax.random.fold_in(train_key, chunk_index))
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            chunk_index += 1
            done += n
            if progress_log is None:
                extra = [k for k in sorted(metrics) if k not in PROGRESS_COLUMNS]
                progress_log = _CsvLog(out / "progress.csv", PROGRESS_COLUMNS + tuple(extra)
                                       + ("wall_time",))
            row = dict(metrics, step=done, wall_time=time.perf_counter() - start)
            progress_log.write(row)
            if writer is not None:
                for k, v in metrics.items():
                    writer.add_scalar(f"train/{k}", v, done)
            if not all(np.isfinite(v) for v in metrics.values()):
                bad = [k for k, v in metrics.items() if not np.isfinite(v)]
                raise FloatingPointError(f"non-finite metrics at step {done}: {bad}")
            if run.eval_every and (done % run.eval_every < n or done == run.steps):
                last_eval = evaluate(env, policy_of(state), run.eval_episodes,
                                     eval_seed + done, task.max_steps, task.reference)
                eval_log.write(dict(last_eval, step=done))
                if writer is not None:
                    for k in ("mean_return", "worst_0.1_return", "violation_ratio"):
                        writer.add_scalar(f"eval/{k}", last_eval[k], done)
            if bar is not None:
                bar.update(n)
                post = {"upd/s": f"{done / (time.perf_counter() - start):.0f}",
                        "critic": f"{metrics['critic_loss']:.3g}"}
                if last_eval is not None:
                    post["mean"] = f"{last_eval['mean_return']:.2f}"
                    post["worst0.1"] = f"{last_eval['worst_0.1_return']:.2f}"
                bar.set_postfix(post)
    finally:
        for handle in (progress_log, eval_log, writer, bar):
            if handle is not None:
                handle.close()
    train_time = time.perf_counter() - start
    write_bytes_atomic(out / "checkpoints" / "last.msgpack", serialization.to_bytes(state))
    final = evaluate(env, policy_of(state), run.final_episodes, eval_seed + 10**6,
                     task.max_steps, task.reference)
    summary = {"algo": algo.name, "dataset": run.dataset, "risk": risk, "steps": run.steps,
               "seed": run.seed, "final": final, "train_time_s": train_time,
               "updates_per_s": run.steps / train_time}
    write_json_atomic(out / "summary.json", summary)
    return state, summary


def _tensorboard(out: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # optional: CSV is the record of truth
        return None
    return SummaryWriter(str(out / "tb"))


def _progress_bar(run: RunArgs):
    if not run.progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=run.steps, unit="upd", dynamic_ncols=True)


def load_run(run_dir: str | Path):
    """(algo, config, run args, trained state) of a finished run directory.

    Raises ValueError with the file and the problem when something is missing or malformed.
    """
    from mqncqr.algos import get_algorithm

    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    checkpoint = run_dir / "checkpoints" / "last.msgpack"
    for path in (config_path, checkpoint):
        if not path.is_file():
            raise ValueError(f"{path} not found: is {run_dir} a finished run directory?")
    try:
        saved = json.loads(config_path.read_text())
        algo = get_algorithm(saved["algo"])
        config = algo.config_cls(**saved["config"])
        run = RunArgs(**{**saved["run"], "preset": tuple(saved["run"].get("preset", ()))})
        dims = saved["dataset"]["obs_dim"], saved["dataset"]["act_dim"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{config_path} is malformed: {err}") from None
    template = algo.init(config, *dims, jax.random.PRNGKey(0))
    try:
        state = serialization.from_bytes(template, checkpoint.read_bytes())
    except Exception as err:  # msgpack raises several types on damaged input
        raise ValueError(f"{checkpoint} cannot be read: {err}") from None
    return algo, config, run, state


def evaluate_run(run_dir: str | Path, episodes: int = 100, seed: int | None = None) -> dict:
    """Evaluate a finished run's policy and write RUN_DIR/evaluation.json (SPEC 5 keys)."""
    from mqncqr.tasks import get_task

    if episodes < 1:
        raise ValueError(f"--episodes must be positive, got {episodes}")
    algo, config, run, state = load_run(run_dir)
    task = get_task(run.dataset)
    policy_fn = jax.jit(lambda obs: algo.act(config, state, obs))
    result = evaluate(task.make_env(),
                      lambda obs: np.asarray(policy_fn(jnp.asarray(obs, jnp.float32))),
                      episodes, run.seed + 2 * 10**6 if seed is None else seed,
                      task.max_steps, task.reference)
    write_json_atomic(Path(run_dir) / "evaluation.json", result)
    return result
