"""`mqncqr compare`: every algorithm on every seed, same data and evaluation, one table.

The only thing that differs between two rows is the algorithm: each run gets the task's
defaults for the fields its config has (widths, batch, learning rates...), the same
dataset, seeds, step count and evaluation episodes. Runs live in DIR/runs/ALGO-seedS;
finished ones are skipped, interrupted ones resume from their last checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mqncqr.algos import get_algorithm
from mqncqr.io import read_json, write_bytes_atomic, write_json_atomic
from mqncqr.risk import RiskMeasure
from mqncqr.tasks import get_task
from mqncqr.train import RunArgs, TrainingInterrupted, train

METRICS = ("mean_return", "worst_0.1_return", "normalized_mean", "normalized_worst_0.1",
           "violation_ratio")
# files a run writes before its first checkpoint: such a run can restart from scratch
_EARLY_FILES = {"config.json", "progress.csv", "eval.csv", "tb", "checkpoints"}


@dataclasses.dataclass(frozen=True)
class PlannedRun:
    algo: str
    seed: int
    config: object
    run: RunArgs
    path: Path


def plan(algos, dataset: str, risk: str, seeds, steps: int | None, out,
         progress: bool = True) -> list[PlannedRun]:
    """Validate everything up front and return the runs, algorithm-major."""
    if not algos:
        raise ValueError("--algos needs at least one algorithm")
    if not seeds:
        raise ValueError("--seeds needs at least one seed")
    names = [get_algorithm(a).name for a in algos]
    for label, values in (("--algos", names), ("--seeds", list(seeds))):
        repeated = sorted({v for v in values if values.count(v) > 1})
        if repeated:
            raise ValueError(f"{label} repeats {repeated}")
    RiskMeasure.parse(risk)
    task = get_task(dataset)
    runs = []
    for name in names:
        algo = get_algorithm(name)
        config = task.configure(algo.default_config())
        if hasattr(config, "risk"):
            config = dataclasses.replace(config, risk=risk)
        config.validate()
        for seed in seeds:
            overrides = dict(task.run_overrides, algo=name, dataset=task.name, seed=int(seed),
                             progress=progress)
            if steps is not None:
                overrides["steps"] = steps
            run = RunArgs(**overrides)
            run.validate()
            path = Path(out) / "runs" / f"{name}-seed{seed}"
            runs.append(PlannedRun(name, int(seed), config, dataclasses.replace(
                run, out=str(path)), path))
    return runs


def _saved_matches(planned: PlannedRun) -> str | None:
    """None if the run directory was made by this plan, else what differs."""
    saved = read_json(planned.path / "config.json")
    if saved.get("algo") != planned.algo:
        return f"algorithm {saved.get('algo')!r}"
    if saved.get("config") != json.loads(json.dumps(dataclasses.asdict(planned.config))):
        return "hyperparameters"
    wanted = dataclasses.asdict(planned.run)
    for key in ("dataset", "seed", "dataset_size", "dataset_seed", "eval_every",
                "eval_episodes", "final_episodes"):
        if saved.get("run", {}).get(key) != wanted[key]:
            return f"{key} {saved.get('run', {}).get(key)!r}"
    return None


def status(planned: PlannedRun) -> str:
    """'done', 'resume' or 'new' (a directory left before any checkpoint is cleared)."""
    path = planned.path
    if not path.exists() or not any(path.iterdir()):
        return "new"
    if not (path / "config.json").is_file():
        raise ValueError(f"{path} exists but is not a run directory; move it away")
    differs = _saved_matches(planned)
    if differs is not None:
        raise ValueError(f"{path} holds a run with a different {differs}; use another --out")
    summary = path / "summary.json"
    if summary.is_file():
        done_steps = read_json(summary).get("steps")
        if done_steps != planned.run.steps:
            raise ValueError(f"{path} finished {done_steps} steps but --steps is "
                             f"{planned.run.steps}; use another --out")
        return "done"
    if (path / "checkpoints" / "last.msgpack").is_file():
        return "resume"
    if {p.name for p in path.iterdir()} <= _EARLY_FILES:
        shutil.rmtree(path)  # stopped before its first checkpoint: nothing to keep
        return "new"
    raise ValueError(f"{path} has unexpected files; move it away")


def compare(algos, dataset: str, risk: str, seeds, steps: int | None, out,
            progress: bool = True, log: Callable[[str], None] = print,
            command: str | None = None) -> dict:
    """Train what is missing, then write DIR/results.json, results.md, learning_curves.png."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; compare writes a folder of runs there")
    runs = plan(algos, dataset, risk, seeds, steps, out, progress)
    states = [status(p) for p in runs]  # every directory checked before any training
    task = get_task(dataset)
    data = None
    for i, (planned, state) in enumerate(zip(runs, states, strict=True)):
        where = f"[{i + 1}/{len(runs)}] {planned.algo} seed {planned.seed}"
        if state == "done":
            log(f"{where}: finished earlier, skipped")
            continue
        log(f"{where}: {'resuming' if state == 'resume' else 'training'} -> {planned.path}")
        if data is None:
            data = task.make_dataset(planned.run.dataset_size or task.default_size,
                                     planned.run.dataset_seed)
        try:
            train(get_algorithm(planned.algo), planned.config, planned.run, data, task,
                  planned.path, resume=state == "resume")
        except TrainingInterrupted as err:
            raise TrainingInterrupted(
                f"{where}: {str(err).split(';')[0]}; run the same `mqncqr compare` command "
                "again to continue (finished runs are skipped, this one resumes)") from None
    results = summarize(runs, risk, dataset)
    if command:
        results = {"command": command, **results}
    write_json_atomic(out / "results.json", results)
    write_bytes_atomic(out / "results.md", results_markdown(results).encode())
    figure = _learning_curves(runs, out)
    if figure is not None:
        results["figure"] = str(figure)
    return results


def _mean_std(values) -> dict | None:
    """Mean and sample standard deviation (ddof 1; 0 for a single run); None if any is None."""
    if any(v is None for v in values):
        return None
    values = np.asarray(values, np.float64)
    std = float(values.std(ddof=1)) if len(values) > 1 else 0.0
    return {"mean": float(values.mean()), "std": std}


def summarize(runs: list[PlannedRun], risk: str, dataset: str) -> dict:
    """SPEC 7 results: one row per algorithm, mean and std over its seeds."""
    rows, per_run = [], []
    for name in dict.fromkeys(p.algo for p in runs):
        group = [p for p in runs if p.algo == name]
        finals = []
        for p in group:
            summary = read_json(p.path / "summary.json")
            finals.append(summary["final"])
            per_run.append({"algo": name, "seed": p.seed, "path": str(p.path),
                            "risk": summary["risk"], **{k: summary["final"][k] for k in METRICS},
                            "best_step": summary["best"]["step"],
                            "train_time_s": summary["train_time_s"]})
        row = {"algo": name, "risk": getattr(group[0].config, "risk", "neutral (no risk option)"),
               "runs": len(group), "seeds": [p.seed for p in group]}
        row.update({k: _mean_std([f[k] for f in finals]) for k in METRICS})
        rows.append(row)
    first = runs[0].run
    return {"dataset": dataset, "risk": risk, "steps": first.steps,
            "final_episodes": first.final_episodes, "std": "sample standard deviation over seeds",
            "rows": rows, "runs": per_run,
            "configs": {p.algo: dataclasses.asdict(p.config) for p in runs}}


def _cell(stat: dict | None, digits: int = 2) -> str:
    return "n/a" if stat is None else f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def results_markdown(results: dict) -> str:
    lines = [f"# Comparison on `{results['dataset']}` (risk `{results['risk']}`)", "",
             f"{results['steps']} updates per run; final evaluation of the last policy on "
             f"{results['final_episodes']} episodes; mean ± {results['std']}.", "",
             *([f"Made by: `{results['command']}`", ""] if results.get("command") else []),
             "| algo | risk | runs | mean return | worst-0.1 return | normalized mean | "
             "normalized worst-0.1 | violation ratio |",
             "|---|---|---|---|---|---|---|---|"]
    for row in results["rows"]:
        lines.append(f"| {row['algo']} | {row['risk']} | {row['runs']} | "
                     f"{_cell(row['mean_return'])} | {_cell(row['worst_0.1_return'])} | "
                     f"{_cell(row['normalized_mean'])} | {_cell(row['normalized_worst_0.1'])} | "
                     f"{_cell(row['violation_ratio'], 3)} |")
    lines += ["", "## Runs", "",
              "| algo | seed | mean return | worst-0.1 return | violation ratio | best eval step |"
              " train time (s) |", "|---|---|---|---|---|---|---|"]
    for r in results["runs"]:
        lines.append(f"| {r['algo']} | {r['seed']} | {r['mean_return']:.2f} | "
                     f"{r['worst_0.1_return']:.2f} | {r['violation_ratio']:.3f} | "
                     f"{r['best_step']} | {r['train_time_s']:.0f} |")
    return "\n".join(lines) + "\n"


def _learning_curves(runs: list[PlannedRun], out: Path):
    from mqncqr.plots import RunRecord, learning_curves

    return learning_curves([RunRecord(p.path) for p in runs], out)
