"""`mqncqr compare`: a study (`mqncqr.study`) trained and tabulated.

Within one dataset the only thing that differs between two rows is the entry (algorithm,
presets, overrides): each run gets the task's defaults for the fields its config has, the
same data, seeds, step count and evaluation episodes. The seeds of one (dataset, entry) train
together in one vmapped program (`train.train_seeds`). Runs live in OUT/runs/LABEL-seedS
(a study file's: OUT/runs/DATASET/LABEL-seedS); finished ones are skipped, interrupted ones
resume from their last checkpoint, and a directory made with other settings is refused.
Training is one pluggable step (`run_study`'s `backend`): `train_locally` trains the trials
one after the other in this process, `ray_backend.RayBackend` as Ray tasks; planning,
skipping, tabulating and writing the results are the same for both.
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
from mqncqr.study import DatasetSpec, Study, StudyError, cli_study, entry_presets
from mqncqr.tasks import get_task
from mqncqr.train import (
    LOCK_FILE,
    RunArgs,
    TrainingDiverged,
    TrainingInterrupted,
    train_seeds,
)

METRICS = ("mean_return", "worst_0.1_return", "normalized_mean", "normalized_worst_0.1",
           "violation_ratio", "mean_velocity", "mean_abs_angle")
# files a run writes before its first checkpoint: such a run can restart from scratch
_EARLY_FILES = {"config.json", "progress.csv", "eval.csv", "tb", "checkpoints", "wandb",
                LOCK_FILE}
DIVERGED = "diverged.json"  # a run that stopped on non-finite numbers: its error, kept


@dataclasses.dataclass(frozen=True)
class PlannedRun:
    algo: str
    seed: int
    config: object
    run: RunArgs
    path: Path
    label: str = ""
    dataset: str | None = None  # the study's name of the dataset (None: the only one)
    task: object = dataclasses.field(default=None, compare=False, repr=False)

    @property
    def group(self) -> tuple:
        """Runs of one group differ only in their seed: they train in one vmapped program."""
        return (self.dataset, self.label)


def plan_study(study: Study, out, progress: bool = True, only=()) -> list[PlannedRun]:
    """Validate everything up front and return the runs, dataset-major then entry-major.

    Each run's config: the algorithm's defaults, the dataset's task defaults, the study's
    risk, the entry's presets, then its field overrides (as `mqncqr train` orders them).
    `only`: dataset names or DATASET/LABEL pairs to keep (the rest are not run)."""
    from mqncqr.algos.presets import PRESETS, apply_presets, run_presets

    runs = []
    for spec in study.datasets:
        where = f"{study.source}: dataset {spec.name or spec.path!r}"
        if only and spec.name not in only and not any(o.startswith(f"{spec.name}/")
                                                      for o in only):
            continue  # not selected: its file need not exist yet
        try:
            task = get_task(spec.path, spec.env, spec.stochastic)
        except ValueError as err:
            raise StudyError(f"{where}: {err}" if spec.name else str(err)) from None
        for entry in study.entries:
            if not entry.runs_on(spec) or (only and spec.name not in only
                                            and f"{spec.name}/{entry.label}" not in only):
                continue
            algo = get_algorithm(entry.algo)
            config = task.configure(algo.default_config(), dict(entry.overrides).get("critic"))
            presets = entry_presets(entry, spec)
            if hasattr(config, "risk") and not any("risk" in PRESETS.get(p, {})
                                                   for p in presets):
                config = dataclasses.replace(config, risk=study.risk)
            try:
                config = apply_presets(config, presets)
                config = dataclasses.replace(config, **dict(entry.overrides))
                config.validate()
            except ValueError as err:
                raise StudyError(f"{where}, {entry.label}: {err}") from None
            folder = Path(out) / "runs" / (spec.name or "")
            for seed in study.seeds:
                overrides = dict({**dict(task.run_overrides), **run_presets(presets),
                                  **dict(study.run)}, algo=entry.algo,
                                 dataset=task.name, env=spec.env, stochastic=spec.stochastic,
                                 seed=int(seed), progress=progress,
                                 preset=presets)
                if study.steps is not None:
                    overrides["steps"] = study.steps
                run = RunArgs(**overrides)
                run.validate()
                path = folder / f"{entry.label}-seed{seed}"
                runs.append(PlannedRun(entry.algo, int(seed), config, dataclasses.replace(
                    run, out=str(path)), path, entry.label, spec.name, task))
    if only and not runs:
        raise StudyError(f"--only {' '.join(only)}: matches no dataset or DATASET/LABEL of "
                         f"{study.source}")
    return runs


def _saved_matches(planned: PlannedRun) -> str | None:
    """None if the run directory was made by this plan, else what differs. A config field
    added since the run was made matches at its default (a new field's default is what the
    code computed before it)."""
    from mqncqr.train import read_run_config

    saved = read_json(planned.path / "config.json")
    if saved.get("algo") != planned.algo:
        return f"algorithm {saved.get('algo')!r}"
    _, saved_config, _, _ = read_run_config(planned.path)
    ours, theirs = (json.loads(json.dumps(dataclasses.asdict(c)))
                    for c in (planned.config, saved_config))
    if ours != theirs:
        differ = sorted(k for k, v in ours.items() if theirs.get(k) != v)
        return f"hyperparameters ({', '.join(differ) or 'fields'})"
    wanted = dataclasses.asdict(planned.run)
    for key in ("dataset", "seed", "dataset_size", "dataset_seed", "eval_every",
                "eval_episodes", "final_episodes", "env", "stochastic"):
        if saved.get("run", {}).get(key) != wanted[key]:
            return f"{key} {saved.get('run', {}).get(key)!r}"
    return None


def status(planned: PlannedRun) -> str:
    """'done', 'resume' or 'new' (a directory left before any checkpoint is cleared)."""
    path = planned.path
    if not path.exists() or not any(p.name != LOCK_FILE for p in path.iterdir()):
        return "new"
    if (path / DIVERGED).is_file() and not (path / "summary.json").is_file():
        return "diverged"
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


def _check_study_dir(study: Study, out: Path) -> None:
    """Refuse a study directory whose recorded settings differ; record them if new."""
    record = out / "study.json"
    settings = json.loads(json.dumps(study.settings()))
    if record.is_file():
        saved = read_json(record)
        differ = sorted(k for k in settings if saved.get(k) != settings[k])
        if differ:
            raise ValueError(f"{out} was made by a study with other settings ("
                             + ", ".join(f"{k} {json.dumps(saved.get(k))} here, "
                                         f"{json.dumps(settings[k])} now" for k in differ)
                             + "); use another --out")


@dataclasses.dataclass(frozen=True)
class Trial:
    """One training job: the seeds of one (dataset, entry) in one state ('new' or 'resume'),
    trained in one `train_seeds` call (one trial per seed where the study does not vmap
    seeds). `announce`: the lines a backend logs as it starts it."""
    state: str
    members: tuple[PlannedRun, ...]
    spec: DatasetSpec
    announce: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        first = self.members[0]
        return _trial_name(first.dataset, first.label or first.algo,
                           [p.seed for p in self.members])


def _trial_name(dataset: str | None, label: str, seeds) -> str:
    where = f"{dataset} " if dataset else ""
    return f"{where}{label} seed{'s' * (len(seeds) > 1)} {' '.join(str(s) for s in seeds)}"


@dataclasses.dataclass(frozen=True)
class TrialFailure:
    """A trial that raised (a backend that goes on with the others reports it)."""
    trial: Trial
    error: str  # "ExceptionType: message"

    def record(self) -> dict:
        first = self.trial.members[0]
        return {"dataset": first.dataset, "label": first.label,
                "seeds": [p.seed for p in self.trial.members], "error": self.error}


def failed_trial(record: dict) -> str:
    """A failed trial's line (`TrialFailure.record`): DATASET LABEL seeds S...: its error."""
    return f"{_trial_name(record['dataset'], record['label'], record['seeds'])}: {record['error']}"


class TrialsFailed(RuntimeError):
    """Every trial that was to train failed and no run of the study is finished: nothing to
    tabulate. `failures`: one line each in the message."""

    def __init__(self, failures: list[TrialFailure]):
        self.failures = failures
        super().__init__("; ".join(failed_trial(f.record()) for f in failures))


def _trials(runs: list[PlannedRun], states: list[str], study: Study) -> list[Trial]:
    """Runs to train together: the seeds of one (dataset, entry) in the same state."""
    groups = {}
    for planned, state in zip(runs, states, strict=True):
        if state in ("done", "diverged"):
            continue
        key = ((planned.group, state) if study.vmap_seeds
               else (planned.group, state, planned.seed))
        groups.setdefault(key, []).append(planned)
    index = {id(p): i for i, p in enumerate(runs)}
    trials = []
    for key, members in groups.items():
        state = key[1]
        together = (f" (seeds {' '.join(str(p.seed) for p in members)} in one program)"
                    if len(members) > 1 else "")
        trials.append(Trial(state, tuple(members), next(
            d for d in study.datasets if d.name == members[0].dataset), tuple(
            f"[{index[id(p)] + 1}/{len(runs)}] {_name(p)}: "
            f"{'resuming' if state == 'resume' else 'training'} -> {p.path}{together}"
            for p in members)))
    return trials


def make_dataset(trial: Trial):
    """The trial's dataset, as its task makes it."""
    first = trial.members[0]
    return first.task.make_dataset(first.run.dataset_size or first.task.default_size,
                                   first.run.dataset_seed)


def train_trial(trial: Trial, dataset=None, log: Callable[[str], None] = print) -> None:
    """Train one trial into its run directories (`dataset`: made here if not given). A run
    that diverges is kept with its error in DIVERGED (a rerun does not retry it). The same
    code for every backend: in this process or in a Ray worker."""
    if trial.members[0].task is None:  # sent to a worker without it: made again there
        task = get_task(trial.spec.path, trial.spec.env, trial.spec.stochastic)
        trial = dataclasses.replace(trial, members=tuple(
            dataclasses.replace(p, task=task) for p in trial.members))
    first = trial.members[0]
    try:
        train_seeds(get_algorithm(first.algo), first.config, [p.run for p in trial.members],
                    make_dataset(trial) if dataset is None else dataset, first.task,
                    [p.path for p in trial.members], resume=trial.state == "resume")
    except TrainingDiverged as err:  # reported; the study goes on with the other cells
        log(f"{_name(first)}: {err}")
        for p in trial.members:  # not retried by a rerun: the same seeds diverge the same way
            p.path.mkdir(parents=True, exist_ok=True)
            write_json_atomic(p.path / DIVERGED, {"error": str(err)})
    except TrainingInterrupted as err:
        raise TrainingInterrupted(
            f"{_name(first)}: {str(err).split(';')[0]}; run the same `mqncqr compare` "
            "command again to continue (finished runs are skipped, this one "
            "resumes)") from None


def train_locally(trials: list[Trial], log: Callable[[str], None]) -> list[TrialFailure]:
    """The local backend: the trials one after the other in this process (one dataset in
    memory at a time); an error other than divergence stops the study."""
    data = {}
    for trial in trials:
        for line in trial.announce:
            log(line)
        if trial.spec.name not in data:
            data = {trial.spec.name: make_dataset(trial)}  # one at a time
        train_trial(trial, data[trial.spec.name], log)
    return []


def compare(algos, dataset: str, risk: str, seeds, steps: int | None, out,
            progress: bool = True, log: Callable[[str], None] = print,
            command: str | None = None, select: str = "last", ope_config=None) -> dict:
    """`mqncqr compare --algos ... --dataset ...`: see `run_study`."""
    return run_study(cli_study(algos, dataset, risk, seeds, steps), out, progress, log,
                     command, select=select, ope_config=ope_config)


def run_study(study: Study, out, progress: bool = True, log: Callable[[str], None] = print,
              command: str | None = None, only=(), backend=None, select: str = "last",
              ope_config=None) -> dict:
    """Train what is missing (the seeds of one dataset and entry in one vmapped program),
    then write OUT/results.json, results.md and the learning curves (one figure per
    dataset). `select="ope"` adds the choice among the runs by their off-policy estimates
    (:func:`ope_selection`, `ope_config` its estimator). `backend(trials, log)` trains the
    trials and returns the ones that failed (default `train_locally`); their runs are left
    out of the tables and listed under "failed" (raises TrialsFailed if no run of the study
    is finished)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; compare writes a folder of runs there")
    runs = plan_study(study, out, progress, only)
    states = [status(p) for p in runs]  # every directory checked before any training
    _check_study_dir(study, out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "study.json", dict(json.loads(json.dumps(study.settings())),
                                               source=study.source))
    for i, (planned, state) in enumerate(zip(runs, states, strict=True)):
        if state == "done":
            log(f"[{i + 1}/{len(runs)}] {_name(planned)}: finished earlier, skipped")
        elif state == "diverged":
            log(f"[{i + 1}/{len(runs)}] {_name(planned)}: diverged earlier "
                f"({planned.path / DIVERGED}; move the directory away to train it again), "
                "skipped")
    failures = (backend or train_locally)(_trials(runs, states, study), log)
    tabulated = study_runs(study, out, runs)
    diverged = []
    for p in tabulated:
        if (p.path / DIVERGED).is_file() and not (p.path / "summary.json").is_file():
            diverged.append({"dataset": p.dataset, "label": p.label, "seed": p.seed,
                             "error": read_json(p.path / DIVERGED).get("error")})
    finished = [p for p in tabulated if (p.path / "summary.json").is_file()]
    if not finished and failures:
        raise TrialsFailed(failures)
    if not finished:
        raise TrainingDiverged("every run diverged: " + "; ".join(f["error"] for f in diverged))
    results = summarize(finished, study)
    if select == "ope":
        results["selection"] = ope_selection(finished, study, ope_config, log, progress)
    results["diverged"] = diverged
    if failures:  # the key only where a trial failed: else the same file for every backend
        results["failed"] = [f.record() for f in failures]
    if command:
        results = {"command": command, **results}
    write_json_atomic(out / "results.json", results)
    write_bytes_atomic(out / "results.md", results_markdown(results).encode())
    figures = _learning_curves(finished, out)
    if figures:
        results["figure"] = str(figures[0])
        results["figures"] = [str(f) for f in figures]
    return results


SELECT = ("last", "ope")
SELECTION_RULES = ("rollouts", "ope", "own_critic")


def _selection_risk(study: Study) -> str:
    """The estimate a selection ranks by: the study's CVaR, else CVaR_0.1."""
    from mqncqr.risk import RiskMeasure

    risk = RiskMeasure.parse(study.risk)
    return str(risk) if risk.kind == "cvar" else "cvar:0.1"


def ope_selection(runs: list[PlannedRun], study: Study, config, log, progress: bool) -> dict:
    """Which run each rule would deploy, per cell (the seeds of one dataset and entry) and per
    dataset (all its runs), judged by the runs' final worst-0.1 return (the rollouts, which
    the other rules do not see): `rollouts` (the truth's own choice), `ope` (the highest
    off-policy CVaR estimate, `ope.evaluate_run_dir`, cached in RUN/ope.json) and
    `own_critic` (the run's critic's own CVaR at the same states; only where every candidate
    has a quantile critic). Each pick's regret is the best worst-0.1 minus its own; `random`
    is the expected regret of a uniform pick."""
    from mqncqr import ope

    risk = _selection_risk(study)
    candidates = []
    for i, p in enumerate(runs):
        log(f"[ope {i + 1}/{len(runs)}] {_name(p)}: off-policy estimate of its last policy")
        result = ope.evaluate_run_dir(p.path, config, risks=(risk,), progress=progress)
        critic = result.get("own_critic")
        candidates.append(dict(
            run=str(p.path), dataset=p.dataset, label=p.label, seed=p.seed,
            truth=read_json(p.path / "summary.json")["final"]["worst_0.1_return"],
            ope=ope.headline(result)[risk]["estimate"],
            own_critic=None if critic is None else critic[risk]))
    cells, datasets = {}, {}
    for c in candidates:
        cells.setdefault(f"{c['dataset']}/{c['label']}" if c["dataset"] else c["label"],
                         []).append(c)
        datasets.setdefault(f"{c['dataset'] or 'the study'}: every run", []).append(c)
    groups = dict(cells)
    if len(cells) > 1:  # else the dataset's group is the cell again
        groups.update(datasets)
    score = lambda m, rule: m["truth" if rule == "rollouts" else rule]  # noqa: E731
    decisions = []
    for name, members in groups.items():
        if len(members) < 2:
            continue
        best = max(m["truth"] for m in members)
        picks = {}
        for rule in SELECTION_RULES:
            if all(score(m, rule) is not None for m in members):
                chosen = max(members, key=lambda m, r=rule: score(m, r))
                picks[rule] = dict(run=chosen["run"], truth=chosen["truth"],
                                   regret=best - chosen["truth"])
        decisions.append(dict(group=name, candidates=len(members), picks=picks,
                              random_regret=best - float(np.mean([m["truth"]
                                                                  for m in members]))))
    totals = {}
    for rule in SELECTION_RULES[1:]:
        made = [d for d in decisions if rule in d["picks"]]
        if made:
            totals[rule] = dict(decisions=len(made), mean_regret=float(np.mean(
                [d["picks"][rule]["regret"] for d in made])), matches_rollouts=sum(
                d["picks"][rule]["run"] == d["picks"]["rollouts"]["run"] for d in made))
    if decisions:
        totals["random"] = dict(decisions=len(decisions), mean_regret=float(np.mean(
            [d["random_regret"] for d in decisions])))
    return dict(risk=risk, truth="final worst_0.1_return", config=dataclasses.asdict(
        config or ope.OPEConfig()), candidates=candidates, decisions=decisions, totals=totals)


def selection_markdown(selection: dict) -> list[str]:
    lines = ["## Selection without the simulator", "",
             f"Each group's run picked by the final rollouts (the truth), by the off-policy "
             f"estimate of {selection['risk']} (`mqncqr ope`) and by the run's own critic; "
             "each pick's final worst-0.1 return, and its regret (the best one's minus it).",
             "", "| group | runs | rollouts | ope | own critic | random (expected regret) |",
             "|---|---|---|---|---|---|"]
    for d in selection["decisions"]:
        cells = [f"{Path(d['picks'][r]['run']).name}: {d['picks'][r]['truth']:.2f} "
                 f"(regret {d['picks'][r]['regret']:.2f})" if r in d["picks"] else "n/a"
                 for r in SELECTION_RULES]
        lines.append(f"| {d['group']} | {d['candidates']} | {' | '.join(cells)} | "
                     f"{d['random_regret']:.2f} |")
    lines.append("")
    for rule, total in selection["totals"].items():
        matched = (f", the rollouts' pick in {total['matches_rollouts']} of "
                   f"{total['decisions']}" if "matches_rollouts" in total else "")
        lines.append(f"* {rule}: mean regret {total['mean_regret']:.2f} over "
                     f"{total['decisions']} decisions{matched}")
    return lines + [""]


def study_runs(study: Study, out: Path, planned: list[PlannedRun]) -> list[PlannedRun]:
    """Every run of the study that is planned now or was trained before (with --only, the
    table still shows the cells finished earlier), in the study's order; the others' settings
    are read back from their config.json."""
    from mqncqr.train import read_run_config

    by_path = {p.path: p for p in planned}
    found = []
    for spec in study.datasets:
        for entry in [e for e in study.entries if e.runs_on(spec)]:
            for seed in study.seeds:
                path = Path(out) / "runs" / (spec.name or "") / f"{entry.label}-seed{seed}"
                if path in by_path:
                    found.append(by_path[path])
                elif (path / "summary.json").is_file() or (path / DIVERGED).is_file():
                    algo, config, run, _ = read_run_config(path)
                    found.append(PlannedRun(algo.name, seed, config, run, path, entry.label,
                                            spec.name))
    return found


def _name(planned: PlannedRun) -> str:
    where = f"{planned.dataset} " if planned.dataset else ""
    return f"{where}{planned.label or planned.algo} seed {planned.seed}"


def _mean_std(values) -> dict | None:
    """Mean and sample standard deviation (ddof 1; 0 for a single run); None if any is None."""
    if any(v is None for v in values):
        return None
    values = np.asarray(values, np.float64)
    std = float(values.std(ddof=1)) if len(values) > 1 else 0.0
    return {"mean": float(values.mean()), "std": std}


def summarize(runs: list[PlannedRun], study: Study) -> dict:
    """`results.json`'s rows: one row per (dataset, entry), mean and std over its seeds
    (docs/algorithm.md#the-run-directory-and-the-command-line)."""
    rows, per_run = [], []
    for group in dict.fromkeys(p.group for p in runs):
        members = [p for p in runs if p.group == group]
        first, finals = members[0], []
        for p in members:
            summary = read_json(p.path / "summary.json")
            finals.append(summary["final"])
            per_run.append({"dataset": p.dataset, "label": p.label, "algo": p.algo,
                            "seed": p.seed, "path": str(p.path), "risk": summary["risk"],
                            **{k: summary["final"].get(k) for k in METRICS},
                            "best_step": summary["best"]["step"],
                            "train_time_s": summary["train_time_s"]})
        row = {"dataset": first.dataset, "label": first.label, "algo": first.algo,
               "risk": getattr(first.config, "risk", "neutral (no risk option)"),
               "runs": len(members), "seeds": [p.seed for p in members],
               "steps": first.run.steps}
        row.update({k: _mean_std([f.get(k) for f in finals]) for k in METRICS})
        spec = next(d for d in study.datasets if d.name == first.dataset)
        paper = dict(spec.paper).get(first.label)
        if paper is not None:
            row["paper"] = {"normalized_mean": paper[0], "normalized_worst_0.1": paper[1]}
        rows.append(row)
    first = runs[0].run
    names = [d.name for d in study.datasets if any(p.dataset == d.name for p in runs)]
    return {"dataset": first.dataset if names == [None] else names, "risk": study.risk,
            "steps": first.steps, "final_episodes": first.final_episodes,
            "std": "sample standard deviation over seeds", "rows": rows, "runs": per_run,
            "configs": {(f"{p.dataset}/" if p.dataset else "") + p.label:
                        dataclasses.asdict(p.config) for p in runs}}


def _cell(stat: dict | None, digits: int = 2) -> str:
    return "n/a" if stat is None else f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _value(value, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def results_markdown(results: dict) -> str:
    datasets = results["dataset"] if isinstance(results["dataset"], list) else [None]
    title = (f"`{results['dataset']}`" if datasets == [None]
             else ", ".join(f"`{d}`" for d in datasets))
    lines = [f"# Comparison on {title} (risk `{results['risk']}`)", "",
             f"{results['steps']} updates per run; final evaluation of the last policy on "
             f"{results['final_episodes']} episodes; mean ± {results['std']}.", "",
             *([f"Made by: `{results['command']}`", ""] if results.get("command") else [])]
    paper = any("paper" in row for row in results["rows"])
    for dataset in datasets:
        rows = [r for r in results["rows"] if r.get("dataset") == dataset]
        if dataset is not None:
            lines += [f"## {dataset}", ""]
        lines += ["| algo | risk | runs | mean return | worst-0.1 return | normalized mean | "
                  "normalized worst-0.1 | violation ratio | mean velocity / abs angle |"
                  + (" paper (mean / worst-0.1) |" if paper else ""),
                  "|---|---|---|---|---|---|---|---|---|" + ("---|" if paper else "")]
        for row in rows:
            motion = row.get("mean_velocity") or row.get("mean_abs_angle")
            cited = row.get("paper")
            lines.append(
                f"| {row.get('label') or row['algo']} | {row['risk']} | {row['runs']} | "
                f"{_cell(row['mean_return'])} | {_cell(row['worst_0.1_return'])} | "
                f"{_cell(row['normalized_mean'])} | {_cell(row['normalized_worst_0.1'])} | "
                f"{_cell(row['violation_ratio'], 3)} | {_cell(motion, 3)} |"
                + ((f" {cited['normalized_mean']} / {cited['normalized_worst_0.1']} |"
                    if cited else " |") if paper else ""))
        lines.append("")
    if results.get("selection"):
        lines += selection_markdown(results["selection"])
    for f in results.get("diverged", []):
        lines += [f"**Diverged**: {f['dataset'] or ''} {f['label']} seed {f['seed']}: "
                  f"{f['error']}", ""]
    for f in results.get("failed", []):
        lines += [f"**Failed**: {failed_trial(f)}", ""]
    lines += ["## Runs", "",
              "| dataset | algo | seed | mean return | worst-0.1 return | violation ratio | "
              "best eval step | train time (s) |", "|---|---|---|---|---|---|---|---|"]
    for r in results["runs"]:
        lines.append(f"| {r.get('dataset') or results['dataset']} | "
                     f"{r.get('label') or r['algo']} | {r['seed']} | "
                     f"{_value(r['mean_return'])} | {_value(r['worst_0.1_return'])} | "
                     f"{_value(r['violation_ratio'], 3)} | {r['best_step']} | "
                     f"{r['train_time_s']:.0f} |")
    return "\n".join(lines) + "\n"


def _learning_curves(runs: list[PlannedRun], out: Path) -> list[Path]:
    """Figures per dataset (in OUT, or OUT/DATASET for a study's): the learning curves, then
    Z_low / Z_mean / Z_high (Fig. 6) and Q of dataset vs random actions (Fig. 8)."""
    from mqncqr.plots import RunRecord, diagnostics, learning_curves

    figures = []
    for dataset in dict.fromkeys(p.dataset for p in runs):
        folder = out / dataset if dataset else out
        folder.mkdir(parents=True, exist_ok=True)
        records = [RunRecord(p.path, f"{p.label} ({p.config.risk})" if hasattr(
            p.config, "risk") else p.label) for p in runs if p.dataset == dataset]
        figure = learning_curves(records, folder)
        figures += ([figure] if figure is not None else []) + diagnostics(records, folder)
    return figures
