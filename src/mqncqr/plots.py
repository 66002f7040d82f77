"""`mqncqr plot`: figures of one or several run directories (PNG, labelled axes).

Runs with the same algorithm, dataset and risk are one group: several seeds are drawn as
their mean with a band from the lowest to the highest seed.
"""

from __future__ import annotations

import csv
import io
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from mqncqr.evaluate import worst_fraction_mean
from mqncqr.io import read_json, write_bytes_atomic


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV (empty cells -> nan)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except (UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path} cannot be read as CSV: {err}") from None
    if not rows:
        return {}
    out = {}
    for key in rows[0]:
        try:
            out[key] = np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])
        except ValueError:
            continue
    return out


class RunRecord:
    """What the figures need from a run directory; ValueError if it is not one. Runs with the
    same `label` are drawn as one curve (default: algorithm, risk and dataset; a study names
    its entries)."""

    def __init__(self, path: str | Path, label: str | None = None):
        self.path = Path(path)
        config_path = self.path / "config.json"
        if not config_path.is_file():
            raise ValueError(f"{config_path} not found: is {self.path} a run directory?")
        self.config = read_json(config_path)
        summary = self.path / "summary.json"
        self.summary = read_json(summary) if summary.is_file() else None
        self.progress = _read_csv(self.path / "progress.csv") if (
            self.path / "progress.csv").is_file() else {}
        self.evals = _read_csv(self.path / "eval.csv") if (
            self.path / "eval.csv").is_file() else {}
        run, cfg = self.config.get("run", {}), self.config.get("config", {})
        risk = cfg.get("risk", "neutral")
        dataset = Path(str(run.get("dataset"))).name  # a file's name, not its whole path
        self.label = label or f"{self.config.get('algo')} {risk} on {dataset}"
        self.seed = run.get("seed")


def _save(fig, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    _pyplot().close(fig)
    write_bytes_atomic(path, buffer.getvalue())
    return path


def _groups(runs: list[RunRecord]) -> dict[str, list[RunRecord]]:
    """Runs by label, those of one label split further where their configurations differ
    (seeds apart), the parts numbered: one curve is one configuration's seeds."""
    by_config = defaultdict(list)
    for run in runs:
        config = json.dumps(run.config.get("config", {}), sort_keys=True)
        by_config[(run.label, config)].append(run)
    counts = Counter(label for label, _ in by_config)
    numbers = Counter()
    groups = {}
    for (label, _), members in by_config.items():
        if counts[label] > 1:
            numbers[label] += 1
            label = f"{label} [{numbers[label]}]"
        groups[label] = members
    return groups


def _band(ax, series: list[tuple[np.ndarray, np.ndarray]], label: str) -> None:
    """Mean over runs on their common steps, with a min-max band when there are several."""
    series = [(x, y) for x, y in series if len(x)]
    if not series:
        return
    steps = series[0][0]
    for x, _ in series[1:]:
        steps = np.intersect1d(steps, x)
    if len(series) == 1 or len(steps) == 0:
        for i, (x, y) in enumerate(series):
            ax.plot(x, y, marker=".", label=label if i == 0 else None)
        return
    ys = np.stack([np.interp(steps, x, y) for x, y in series])
    line, = ax.plot(steps, ys.mean(0), marker=".", label=f"{label} ({len(series)} runs)")
    ax.fill_between(steps, ys.min(0), ys.max(0), color=line.get_color(), alpha=0.2)


def learning_curves(runs: list[RunRecord], out: Path) -> Path | None:
    plt = _pyplot()
    keys = ("mean_return", "worst_0.1_return")
    if not any("step" in r.evals and np.isfinite(r.evals.get(k, np.nan)).any()
               for r in runs for k in keys):
        return None  # no evaluation, or only non-finite ones (a diverged run)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for label, group in _groups(runs).items():
        for ax, key in zip(axes, keys, strict=True):
            _band(ax, [(r.evals["step"], r.evals[key]) for r in group if key in r.evals], label)
    for ax, title in zip(axes, ("mean return", "worst-0.1 return"), strict=True):
        ax.set_xlabel("update")
        ax.set_ylabel(title)
        ax.set_title(f"evaluation: {title}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, out / "learning_curves.png")


def return_histogram(runs: list[RunRecord], out: Path) -> Path | None:
    plt = _pyplot()
    finished = [r for r in runs if r.summary and r.summary.get("final_returns")]
    if not finished:
        return None
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, group in _groups(finished).items():
        returns = np.concatenate([r.summary["final_returns"] for r in group])
        _, _, patches = ax.hist(returns, bins=30, alpha=0.5, label=label)
        color = patches[0].get_facecolor()
        worst = worst_fraction_mean(returns, 0.1)
        ax.axvline(worst, color=color, alpha=1.0, linestyle="--",
                   label=f"worst-0.1 {worst:.2f}")
        ax.axvline(returns.mean(), color=color, alpha=1.0, linestyle=":",
                   label=f"mean {returns.mean():.2f}")
    ax.set_xlabel("episode return (final evaluation)")
    ax.set_ylabel("episodes")
    ax.set_title("final episode returns")
    ax.legend(fontsize=8)
    return _save(fig, out / "return_histogram.png")


def _panels(runs: list[RunRecord], keys: tuple, titles: tuple, ylabel: str, path: Path,
            width: float) -> Path:
    """One panel per progress column, each a mean with a min-max band per group of runs."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(width, 4), sharex=True, squeeze=False)
    axes = axes[0]
    for label, group in _groups(runs).items():
        for ax, key in zip(axes, keys, strict=True):
            _band(ax, [(r.progress["step"], r.progress[key]) for r in group], label)
    for ax, title in zip(axes, titles, strict=True):
        ax.set_xlabel("update")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, path)


def _with(runs: list[RunRecord], key: str) -> list[RunRecord]:
    return [r for r in runs if key in r.progress and np.isfinite(r.progress[key]).any()]


def diagnostics(runs: list[RunRecord], out: Path) -> list[Path]:
    """Z_low / Z_mean / Z_high (the paper's Fig. 6), the crossing ratio, and Q of dataset vs
    uniformly random actions (Fig. 8: a conservative critic keeps random actions below data)
    over training."""
    written = []
    if with_z := _with(runs, "z_low"):
        written.append(_panels(with_z, ("z_low", "z_mean", "z_high"),
                               ("Z_low = E[Z | tau < 0.1]", "Z_mean", "Z_high = E[Z | tau > 0.9]"),
                               "return quantile (dataset actions)", out / "z_tails.png", 14))
        written.append(_panels(with_z, ("crossing_ratio",), ("crossing ratio (32 fixed "
                                                              "fractions)",),
                               "fraction of adjacent quantile pairs that cross",
                               out / "crossing_ratio.png", 7))
    if with_q := _with(runs, "q_random"):
        written.append(_panels(with_q, ("q_data", "q_random"),
                               ("Q of dataset actions", "Q of uniformly random actions"),
                               "critic's mean return", out / "q_data_vs_random.png", 11))
    return written


def _load_policy_and_task(run: RunRecord):
    import jax
    import jax.numpy as jnp

    from mqncqr.tasks import get_task
    from mqncqr.train import load_run

    algo, config, run_args, state, _ = load_run(run.path)
    task = get_task(run_args.dataset, run_args.env, run_args.stochastic)
    act = jax.jit(lambda obs: algo.act(config, state, obs))
    policy = lambda obs: np.asarray(act(jnp.asarray(obs, jnp.float32)))  # noqa: E731
    return algo, config, run_args, state, task, policy


def quantile_functions(runs: list[RunRecord], out: Path, states: int = 4) -> Path | None:
    """Learned Z(s, a, tau) on 64 fixed fractions at a few dataset states (dataset action)."""
    import jax.numpy as jnp

    from mqncqr.fractions import fixed_fractions

    plt = _pyplot()
    trained = [r for r in runs if (r.path / "checkpoints" / "last.msgpack").is_file()]
    if not trained:
        return None
    fig, axes = plt.subplots(1, states, figsize=(3.8 * states, 3.6), squeeze=False,
                             layout="constrained")
    for run in trained:
        algo, config, run_args, state, task, _ = _load_policy_and_task(run)
        if algo.quantiles is None:
            continue
        dataset = task.make_dataset(run_args.dataset_size or task.default_size,
                                    run_args.dataset_seed)
        rows = np.linspace(0, len(dataset) - 1, states).astype(int)
        obs = jnp.asarray(dataset.observations[rows])
        act = jnp.asarray(dataset.actions[rows])
        fr = fixed_fractions(states, 64)
        z = np.asarray(jnp.min(algo.quantiles(config, state, obs, act, fr), axis=0))  # [S, 64]
        for i, ax in enumerate(axes[0]):
            ax.plot(np.asarray(fr.tau[i]), z[i], label=f"{run.label} seed {run.seed}")
            ax.set_title(f"dataset row {rows[i]}", fontsize=9)
    for ax in axes[0]:
        ax.set_xlabel("fraction tau")
        ax.set_ylabel("Z(s, a, tau)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    return _save(fig, out / "quantiles.png")


def trajectories(run_dir: str | Path, out: Path | None = None, episodes: int = 30,
                 seed: int = 7, name: str = "trajectories.png") -> Path | None:
    """Risky PointMass: the learned policy's paths over the risk disk (None for other tasks)."""
    from mqncqr.envs.pointmass import PointMass

    run = RunRecord(run_dir)
    _, _, run_args, _, task, policy = _load_policy_and_task(run)
    env = task.make_env()
    if not isinstance(env, PointMass):
        return None
    plt = _pyplot()
    rng = np.random.default_rng(seed)
    obs = env.reset(episodes, rng)
    paths, alive, hits = [obs[:, :2].copy()], np.ones(episodes, bool), np.zeros(episodes, int)
    for _ in range(env.max_steps):
        obs, _, done, info = env.step(policy(obs))
        hits += alive & info["hit"]
        paths.append(np.where(alive[:, None], obs[:, :2], np.nan))
        alive &= ~done
        if not alive.any():
            break
    paths = np.stack(paths, axis=1)  # [n, T, 2]
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.add_patch(plt.Circle(env.disk_center, env.disk_radius, color="tab:red", alpha=0.25,
                            label=f"risk disk (p={env.hit_prob}, cost {env.hit_cost})"))
    ax.add_patch(plt.Circle(env.goal, env.goal_radius, color="tab:green", alpha=0.3,
                            label="goal"))
    for i, path in enumerate(paths):
        ax.plot(path[:, 0], path[:, 1], color="tab:orange" if hits[i] else "tab:blue",
                alpha=0.6, lw=1, marker=".", ms=3)
    ax.plot([], [], color="tab:blue", label="episode without a hit")
    ax.plot([], [], color="tab:orange", label="episode with a hit")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    risk = run.config.get("config", {}).get("risk", "neutral")
    ax.set_title(f"{run.config.get('algo')} {risk}: {episodes} evaluation episodes")
    ax.legend(fontsize=7, loc="upper left")
    return _save(fig, Path(out or run.path) / name)


def plot_runs(run_dirs, out: str | Path | None = None) -> list[Path]:
    """Every figure for the given runs; returns the files written."""
    if not run_dirs:
        raise ValueError("give at least one run directory")
    runs = [RunRecord(d) for d in run_dirs]
    out = Path(out) if out else runs[0].path / "plots"
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create {out}: {err.strerror}") from None
    written = [learning_curves(runs, out), return_histogram(runs, out), *diagnostics(runs, out),
               quantile_functions(runs, out)]
    for run in runs:
        if (run.path / "checkpoints" / "last.msgpack").is_file():
            name = f"trajectories_{run.path.name}.png" if len(runs) > 1 else "trajectories.png"
            written.append(trajectories(run.path, out, name=name))
    written = [p for p in written if p is not None]
    if not written and created:
        out.rmdir()  # nothing to draw: leave no empty folder behind
    return written
