"""Command-line interface: `mqncqr train | presets`.

Bad input gets one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
import sys
import time
from pathlib import Path
from typing import Annotated

import tyro

from mqncqr.data.dataset import DatasetError
from mqncqr.train import SEED_LIMIT, TrainingDiverged, TrainingInterrupted
from mqncqr.validation import FieldError, cli_flags

USAGE = """usage: mqncqr COMMAND [options]

commands:
  train      train an algorithm on a dataset (no arguments: the built-in default)
  evaluate   evaluate a finished run's policy, writing RUN_DIR/evaluation.json
  export     a run's policy as a file that loads with NumPy alone (RUN_DIR/policy.npz)
  ope        a policy's mean and CVaR estimated from the dataset alone (RUN_DIR/ope.json)
  compare    every algorithm on every seed, then one results table and figure
  plot       figures of one or several runs (learning curves, returns, quantiles)
  presets    list the named hyperparameter presets
  datasets   list the built-in datasets and the dataset files found locally
  collect    make a D4RL-style dataset for a Gymnasium v5 env with the built-in SAC
  relabel    add the stochastic (risky) rewards of the paper's Section V-B to a dataset file
  bench      throughput of the training step (updates/s, GFLOP/s)
Run `mqncqr COMMAND --help` for the options of a command."""


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (CliError) instead of usage text."""

    def error(self, message):
        raise CliError(f"{self.prog}: {message} (see {self.prog} --help)")


_BOX = "│╭╮╰╯─┃━┏┓┗┛"


def _tyro_cli(command, argv: list[str], prog: str, description: str):
    """tyro.cli, with its boxed error panel (5-13 lines) turned into one line (CliError)."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            parsed = tyro.cli(command, args=argv, prog=prog, description=description)
    except SystemExit as exit_:
        if exit_.code in (0, None):  # --help
            sys.stderr.write(captured.getvalue())
            raise
        # the panel (box characters on a terminal, ASCII elsewhere): a title, then the
        # message, wrapped over lines, up to a rule
        lines = [line.strip(_BOX + " ") for line in captured.getvalue().splitlines()
                 if line.strip()]
        first = []
        for line in lines[1:]:  # after the title
            if set(line) <= set("-─━ "):  # a rule ("" once its box characters are gone)
                if first:
                    break
                continue
            first.append(line)
        message = " ".join(first) or "invalid arguments"
        raise CliError(f"{message} (see {prog} --help)") from None
    sys.stderr.write(captured.getvalue())  # warnings of a successful parse
    return parsed


def _seed(text: str) -> int:
    """argparse type of a --seed: an integer in [0, 2**32), as NumPy's and JAX's seeds."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**32), got {text!r}")
    return value


def _validate_with_flags(config, flags: dict[str, str] | None = None) -> None:
    """config.validate(), its refusal naming the flag that set the field (`flags`: field ->
    flag; default: every field is its own flag, as `train`'s tyro parser makes them)."""
    try:
        config.validate()
    except FieldError as err:
        raise CliError(err.for_flags(cli_flags(config) if flags is None else flags)) from None


def actor_frozen_note(config, steps: int) -> str | None:
    """What to tell a user whose --steps run past the end of the actor's learning-rate decay
    (the actor then stays as it is), or None."""
    length = getattr(config, "actor_lr_decay_steps", 0)
    end = getattr(config, "actor_lr_decay_start", 0) + length
    if length <= 0 or steps <= end:
        return None
    return (f"the actor's learning rate decays to 0 at update {end} (--actor-lr-decay-start "
            f"+ --actor-lr-decay-steps), so the actor stays as it is for the last "
            f"{steps - end} of --steps {steps}")


def _fail(message: str) -> int:
    print(f"mqncqr: error: {message}", file=sys.stderr)
    return 2


def cmd_train(argv: list[str]) -> int:
    from mqncqr.algos import get_algorithm
    from mqncqr.algos.presets import PRESETS, apply_presets, run_presets
    from mqncqr.tasks import get_task, is_builtin
    from mqncqr.train import RunArgs, check_run_dir, request_cpu_devices, train, train_seeds

    if "--resume" in argv:
        return _resume(argv)
    # First pass: algorithm, dataset and presets decide the defaults the full parser shows.
    # Order: algorithm defaults -> the task's defaults -> presets -> explicit flags.
    pre = _Parser(prog="mqncqr train", add_help=False)  # its errors as one line too
    pre.add_argument("--algo", default=RunArgs.algo)
    pre.add_argument("--dataset", default=RunArgs.dataset)
    pre.add_argument("--preset", nargs="*", default=[])
    pre.add_argument("--env", default=None)
    pre.add_argument("--stochastic", default=None)
    pre.add_argument("--config", default=None)
    pre.add_argument("--critic", default=None)  # a task's defaults may depend on it
    known, _ = pre.parse_known_args(argv)
    if known.config:  # a saved configuration: its values are the defaults the flags override
        algo, config, run_defaults = _saved_configuration(known.config, argv, known)
        task = get_task(run_defaults.dataset, run_defaults.env, run_defaults.stochastic)
        argv = _without_option(argv, "--config")
    else:
        algo = get_algorithm(known.algo)
        task = get_task(known.dataset, known.env, known.stochastic)
        config = apply_presets(task.configure(algo.default_config(), known.critic),
                               known.preset)
        if "--risk" not in argv and hasattr(config, "risk") and not any(
                "risk" in PRESETS.get(name, {}) for name in known.preset):
            config = dataclasses.replace(config, risk="cvar:0.1")  # the front door: risk-averse
        run_defaults = RunArgs(**dict(task.run_overrides, **run_presets(known.preset),
                                      algo=algo.name, dataset=task.name,
                                      preset=tuple(known.preset), env=known.env,
                                      stochastic=known.stochastic))

    fields = [
        ("run", Annotated[RunArgs, tyro.conf.OmitArgPrefixes],
         dataclasses.field(default_factory=lambda: run_defaults)),
        ("config", Annotated[algo.config_cls, tyro.conf.OmitArgPrefixes],
         dataclasses.field(default_factory=lambda: config)),
    ]
    command = dataclasses.make_dataclass("TrainCommand", fields)
    parsed = _tyro_cli(command, argv, "mqncqr train",
                       f"Train {algo.name}: {algo.description}.")
    run, config = parsed.run, parsed.config
    run.validate()
    _validate_with_flags(config)
    if note := actor_frozen_note(config, run.steps):
        print(f"mqncqr: note: {note}", file=sys.stderr)
    generated = (("--dataset-size", run.dataset_size is not None),
                 ("--dataset-seed", run.dataset_seed != RunArgs.dataset_seed))
    ignored = [flag for flag, given in generated if given]
    if ignored and not is_builtin(task.name):  # a file is what it is: say so, not ignore
        raise CliError(f"{' and '.join(ignored)} apply to the built-in datasets, which are "
                       f"generated; {task.name} is a dataset file")
    if not is_builtin(task.name) and "mujoco-cpu" not in run.preset:
        print("mqncqr: note: at the paper's sizes an update takes about a second on a CPU; "
              "--preset mujoco-cpu is the CPU-scale protocol (docs/stochastic_mujoco.md)",
              file=sys.stderr)
    dataset = task.make_dataset(run.dataset_size or task.default_size, run.dataset_seed)
    request_cpu_devices(_cpu_devices(run.batch_devices, algo, config, dataset))  # JAX unstarted
    risk = getattr(config, "risk", "neutral").replace(":", "")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    if not run.seeds:
        out = Path(run.out) if run.out else Path("runs") / (
            f"{_label(run.dataset)}-{algo.name}-{risk}-seed{run.seed}-{stamp}")
        _, summary = train(algo, config, run, dataset, task, out)
        _print_summary(algo, config, run, summary, out)
        return 0
    root = Path(run.out) if run.out else Path("runs") / (
        f"{_label(run.dataset)}-{algo.name}-{risk}-seeds{'-'.join(map(str, run.seeds))}-{stamp}")
    check_run_dir(root)  # as a single run's --out: not into a finished run or other seeds'
    runs = [dataclasses.replace(run, seed=s, seeds=(), out=str(root / f"seed{s}"))
            for s in run.seeds]
    _, summaries = train_seeds(algo, config, runs, dataset, task, [r.out for r in runs])
    for r, summary in zip(runs, summaries, strict=True):
        _print_summary(algo, config, r, summary, Path(r.out))
    return 0


def _without_option(argv: list[str], flag: str) -> list[str]:
    """argv without `flag VALUE` / `flag=VALUE`."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == flag:
            skip = True
        elif not arg.startswith(flag + "="):
            out.append(arg)
    return out


def _saved_configuration(path: str, argv: list[str], known):
    """(algo, config, run defaults) of `train --config FILE`: a run's config.json or a file
    written by `mqncqr presets --show`. Presets and data flags given beside it apply on top;
    the new run gets its own directory (--out, or a new default)."""
    from mqncqr.algos import get_algorithm
    from mqncqr.algos.presets import apply_presets, run_presets
    from mqncqr.train import read_config_file

    algo, config, run = read_config_file(path)
    if "--algo" in argv and get_algorithm(known.algo).name != algo.name:
        raise CliError(f"--config {path} is a {algo.name} configuration; --algo "
                       f"{known.algo} cannot change it")
    given = {flag: getattr(known, flag[2:]) for flag in ("--dataset", "--env", "--stochastic")
             if any(a == flag or a.startswith(flag + "=") for a in argv)}
    dataset = given.get("--dataset", run.dataset)
    config = apply_presets(config, known.preset)
    run = dataclasses.replace(run, **run_presets(known.preset))
    run = dataclasses.replace(run, dataset=dataset, env=given.get("--env", run.env),
                              stochastic=given.get("--stochastic", run.stochastic),
                              preset=run.preset + tuple(known.preset), out=None, seeds=())
    return algo, config, run


def _cpu_devices(batch_devices, algo, config, dataset) -> int:
    """The CPU devices a run needs, found before JAX starts (`auto`: `auto_split_devices`)."""
    from mqncqr.train import auto_split_devices

    if batch_devices != "auto":
        return batch_devices
    return auto_split_devices(algo, config, dataset.obs_dim, dataset.act_dim)


def _label(dataset: str) -> str:
    """A file-name-safe name of a dataset: the file's stem, or the Minari id with / as -."""
    if dataset.startswith("minari:"):
        return dataset.split(":", 1)[1].replace("/", "-")
    return Path(dataset).stem if "/" in dataset or "." in dataset else dataset


def _figures(out: Path) -> list[Path]:
    """The end-of-run picture where the task has one (PointMass trajectories)."""
    from mqncqr.plots import trajectories

    path = trajectories(out)
    return [] if path is None else [path]


def _print_summary(algo, config, run, summary, out) -> None:
    from mqncqr.train import format_rate

    final = summary["final"]
    split = summary.get("batch_devices", 1)
    print(f"{algo.name} on {run.dataset} ({config.risk if hasattr(config, 'risk') else ''}), "
          f"{run.steps} updates in {summary['train_time_s']:.1f} s "
          f"({format_rate(summary['updates_per_s'])}"
          + (f", each minibatch split across {split} devices)" if split > 1 else ")"))
    print(f"  {final['episodes']} episodes: mean {final['mean_return']:.3f}, "
          f"worst-0.1 {final['worst_0.1_return']:.3f}, "
          f"violation ratio {final['violation_ratio']:.3f}")
    best = summary.get("best") or {}
    if best.get("step") is not None:
        print(f"  best evaluation during training: worst-0.1 {best['worst_0.1_return']:.3f} "
              f"over {run.eval_episodes} episodes at step {best['step']} "
              "(checkpoints/best.msgpack)")
    for picture in _figures(out):
        print(f"  figure: {picture}")
    print(f"  run directory: {out}")


def _resume(argv: list[str]) -> int:
    """`train --resume --out DIR [--steps N] [--no-progress]`: continue with the saved config."""
    from mqncqr.tasks import get_task
    from mqncqr.train import read_run_config, request_cpu_devices, train_seeds

    parser = _Parser(prog="mqncqr train --resume", allow_abbrev=False,  # as `train` itself
                     description="Continue the run in --out (or every seed of a --seeds run) "
                     "from its last checkpoint, with the configuration it saved.")
    parser.add_argument("--resume", action="store_true", help="continue a run")
    parser.add_argument("--out", help="the run directory (or the --seeds run's parent)")
    parser.add_argument("--steps", type=int, help="train up to this many updates in all "
                        "(default: the run's own)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    known, unknown = parser.parse_known_args(argv)
    if unknown:
        raise CliError(f"--resume continues the run in --out with its saved configuration; "
                       f"only --steps and --no-progress may be given with it, not {unknown}")
    if not known.out:
        raise CliError("--resume needs --out RUN_DIR, the run to continue")
    if known.steps is not None and known.steps < 1:
        raise CliError(f"--steps must be positive, got {known.steps}")
    out = Path(known.out)
    # a run directory, or the parent of the seed directories of a `--seeds` run
    dirs = [out] if (out / "config.json").is_file() else sorted(
        p.parent for p in out.glob("seed*/config.json"))
    if not dirs:
        raise CliError(f"{out / 'config.json'} not found: nothing to resume in {out}")
    saved = [read_run_config(d) for d in dirs]
    algo, config, run, _ = saved[0]
    if any(a.name != algo.name or c != config for a, c, _, _ in saved[1:]):
        raise CliError(f"the runs in {out} do not share one configuration")
    runs = [dataclasses.replace(r, steps=known.steps or r.steps,
                                progress=r.progress and not known.no_progress)
            for _, _, r, _ in saved]
    task = get_task(runs[0].dataset, runs[0].env, runs[0].stochastic)
    dataset = task.make_dataset(runs[0].dataset_size or task.default_size, runs[0].dataset_seed)
    request_cpu_devices(_cpu_devices(runs[0].batch_devices, algo, config, dataset))
    _, summaries = train_seeds(algo, config, runs, dataset, task, dirs, resume=True)
    for r, summary, d in zip(runs, summaries, dirs, strict=True):
        _print_summary(algo, config, r, summary, d)
    return 0


def cmd_presets(argv: list[str]) -> int:
    from mqncqr.algos.presets import PRESETS, RUN_PRESETS, SHARED

    parser = _Parser(prog="mqncqr presets", description="Every named preset and the fields "
                     "it sets (apply with mqncqr train --preset NAME ...).")
    parser.add_argument("--show", metavar="NAME", help="print one preset as a configuration "
                        "file for `mqncqr train --config FILE` (the algorithm's defaults with "
                        "the preset applied)")
    parser.add_argument("--algo", default="mqn-cqr", help="the algorithm of --show")
    args = parser.parse_args(argv)
    if args.show:
        import json

        from mqncqr.train import preset_configuration

        print(json.dumps(preset_configuration(args.show, args.algo), indent=2))
        return 0
    for name, overrides in PRESETS.items():
        runs = ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in RUN_PRESETS.get(name,
                                                                                  {}).items())
        print(f"{name:32s} " + ", ".join(f"{k}={v}" for k, v in overrides.items())
              + (f"; runs: {runs}" if runs else "")
              + ("; each algorithm takes the fields it has" if name in SHARED else ""))
    return 0


def cmd_bench(argv: list[str]) -> int:
    import jax

    from mqncqr import bench
    from mqncqr.io import write_json_atomic
    from mqncqr.train import request_cpu_devices

    parser = _Parser(prog="mqncqr bench",
                                     description="Throughput of the training step.")
    parser.add_argument("--json", help="also write the results to this JSON file")
    parser.add_argument("--cases", nargs="*", default=None,
                        help=f"cases to run, from {', '.join(bench.CASES)} (default: "
                        f"the headline cases {', '.join(bench.HEADLINE_CASES)})")
    parser.add_argument("--all", action="store_true",
                        help=f"every case but {' and '.join(bench.TOO_LARGE_FOR_CPU)}, which "
                        "need tens of GB, and the -8dev cases, best run on their own (their "
                        "8 CPU devices slow the 1-device cases)")
    parser.add_argument("--scan-steps", type=int, default=None,
                        help="updates per compiled call (default: each case's own)")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per case")
    args = parser.parse_args(argv)
    if args.all and args.cases is not None:
        raise CliError("--all and --cases: give one")
    named = args.cases is not None
    if not named:
        args.cases = list(bench.ALL_CASES if args.all else bench.HEADLINE_CASES)
    unknown = [c for c in args.cases if c not in bench.CASES]
    if unknown:
        raise CliError(f"unknown bench case(s) {unknown}; choose from {list(bench.CASES)}")
    if (args.scan_steps is not None and args.scan_steps < 1) or args.repeats < 1:
        raise CliError("--scan-steps and --repeats must be positive")
    if not args.cases:
        raise CliError("--cases needs at least one case")
    if args.json:  # found out now, not after the first case's minutes
        parent = Path(args.json).resolve().parent
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise CliError(f"--json {args.json}: {parent} is not a writable directory")
    request_cpu_devices(max(bench.CASES[name].batch_devices for name in args.cases))
    have = len(jax.devices())
    split = [c for c in args.cases if bench.CASES[c].batch_devices > have]
    if split and named:
        raise CliError(f"case(s) {split} split the batch across more devices than the "
                       f"{have} {jax.default_backend()} device(s) JAX has")
    if split:  # the --all list on an accelerator: the -2dev cases are for CPUs
        print(f"skipping {', '.join(split)}: more devices than the {have} "
              f"{jax.default_backend()} device(s) here")
        args.cases = [c for c in args.cases if c not in split]
    ceiling = bench.matmul_ceiling()
    print(f"fp32 matmul ceiling: {ceiling:.1f} GFLOP/s")
    bf16_ceiling = None  # the roofline of the -bf16 cases' matmuls, measured where they run
    if any(bench.CASES[name].matmul_dtype == "bfloat16" for name in args.cases):
        bf16_ceiling = bench.matmul_ceiling(dtype="bfloat16")
        print(f"bf16 matmul ceiling (fp32 result): {bf16_ceiling:.1f} GFLOP/s")
    # elementwise work is bound by memory traffic: in cache (4 MB) or main memory (256 MB)
    bandwidth = {"in_cache_4mb": bench.memory_bandwidth(4),
                 "main_memory_256mb": bench.memory_bandwidth(256)}
    print(f"memory bandwidth (read + write): {bandwidth['in_cache_4mb']:.0f} GB/s in cache "
          f"(4 MB), {bandwidth['main_memory_256mb']:.0f} GB/s from main memory (256 MB)")
    results = []
    for name in args.cases:
        row = bench.bench_case(name, bench.CASES[name], args.scan_steps, args.repeats)
        gf = row["gflop_per_update"]
        row["fraction_of_ceiling"] = None if gf is None else row["achieved_gflops"] / ceiling
        if bf16_ceiling and bench.CASES[name].matmul_dtype == "bfloat16" and gf is not None:
            row["fraction_of_bf16_ceiling"] = row["achieved_gflops"] / bf16_ceiling
        results.append(row)
        share = "" if gf is None else (f", {gf:.2f} GFLOP/update, {row['achieved_gflops']:.1f}"
                                       f" GFLOP/s = {row['fraction_of_ceiling']:.0%} of "
                                       "ceiling")
        if "fraction_of_bf16_ceiling" in row:
            share += f" ({row['fraction_of_bf16_ceiling']:.0%} of the bf16 one)"
        memory = "" if row["peak_memory_mb"] is None else f", peak {row['peak_memory_mb']:.0f} MB"
        calls = row["call_updates_per_s"]
        spread = f" (calls {min(calls):.2f}-{max(calls):.2f})" if len(calls) > 1 else ""
        print(f"{name:22s} {row['updates_per_s']:8.2f} updates/s{spread}{share}{memory}",
              flush=True)
        if args.json:  # written after every case: a long benchmark loses nothing
            write_json_atomic(args.json, {"machine": dict(bench.machine(),
                                                          ceiling_gflops=ceiling,
                                                          ceiling_bf16_gflops=bf16_ceiling,
                                                          memory_gbps=bandwidth),
                                          "results": results})
    return 0


def cmd_evaluate(argv: list[str]) -> int:
    import json

    from mqncqr.train import evaluate_run

    parser = _Parser(prog="mqncqr evaluate",
                                     description="Evaluate a run's policy (mean, worst-0.1, "
                     "normalized scores, violation ratio; see docs/algorithm.md).")
    parser.add_argument("run_dir", help="a run directory written by `mqncqr train`")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    parser.add_argument("--seed", type=_seed, default=None, help="episode seed")
    parser.add_argument("--checkpoint", default="last", choices=("last", "best"),
                        help="which checkpoint: the last state or the best evaluated one")
    args = parser.parse_args(argv)
    result = evaluate_run(args.run_dir, args.episodes, args.seed, args.checkpoint)
    print(json.dumps(result, indent=2))
    return 0


def cmd_export(argv: list[str]) -> int:
    from mqncqr.export import export_run

    parser = _Parser(prog="mqncqr export", description="Write a run's evaluation policy as a "
                     "versioned .npz file that `mqncqr.policy_file.load_policy` reads with "
                     "NumPy alone (no JAX); its actions equal `mqncqr evaluate`'s.")
    parser.add_argument("run_dir", help="a run directory written by `mqncqr train`")
    parser.add_argument("--out", help="the file to write (default RUN_DIR/policy.npz)")
    parser.add_argument("--checkpoint", default="last", choices=("last", "best"),
                        help="which checkpoint, as for `mqncqr evaluate`")
    parser.add_argument("--stochastic", action="store_true",
                        help="also the stochastic policy, for `policy.sample(obs, rng)`")
    args = parser.parse_args(argv)
    path, info = export_run(args.run_dir, args.out, args.checkpoint, args.stochastic)
    heads = "deterministic and stochastic" if args.stochastic else "deterministic"
    print(f"wrote {path}: {info['algorithm']} policy ({heads}) of checkpoints/"
          f"{args.checkpoint}.msgpack at step {info['checkpoint']['step']}")
    return 0


def cmd_ope(argv: list[str]) -> int:
    from mqncqr import ope
    from mqncqr.io import write_json_atomic

    parser = _Parser(prog="mqncqr ope", description="Estimate a policy's return distribution "
                     "(mean, CVaR and the other risk measures, with an ensemble interval) "
                     "from a dataset alone, by distributional fitted evaluation "
                     "(docs/ope.md). Reads the policy; never writes its checkpoints.")
    parser.add_argument("source", help="a run directory, or a policy file (`mqncqr export`)")
    parser.add_argument("--checkpoint", default="last", choices=("last", "best"),
                        help="a run directory's checkpoint")
    parser.add_argument("--dataset", help="a built-in dataset or a dataset file (default: the "
                        "run's own, as it trained on it; needed for a policy file)")
    parser.add_argument("--dataset-size", type=int, help="rows of a built-in dataset")
    parser.add_argument("--dataset-seed", type=_seed, default=0, help="a built-in dataset's seed")
    parser.add_argument("--risk", nargs="+", default=list(ope.DEFAULT_RISKS),
                        help="risk measures to report (neutral, cvar:ETA, wang:B, cpw:ETA, "
                        "pow:ETA)")
    parser.add_argument("--seed", type=_seed, default=0, help="the ensemble's seed")
    parser.add_argument("--out", help="the file to write (default RUN_DIR/ope.json, or "
                        "POLICY.ope.json beside a policy file)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    defaults = ope.OPEConfig()
    for field in dataclasses.fields(ope.OPEConfig):  # the estimator's settings (docs/ope.md)
        flag = "--" + field.name.replace("_", "-")
        if field.type == "bool":
            parser.add_argument("--no-" + flag[2:], dest=field.name, action="store_false",
                                help=f"turn off {field.name}")
        elif field.name == "gamma":
            parser.add_argument(flag, type=float, help="the run's gamma (0.99 for a policy file)")
        else:
            kind = {"int": int, "float": float, "str": str}[field.type]
            default = getattr(defaults, field.name)
            parser.add_argument(flag, type=kind, default=default, help=f"default {default}")
    args = parser.parse_args(argv)
    policy, described, trained = ope.load_policy_source(args.source, args.checkpoint)
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(ope.OPEConfig)}
    if values["gamma"] is None:
        values["gamma"] = ope.run_gamma(trained)
    config = ope.OPEConfig(**values)
    config.validate()
    if args.dataset is None and trained is None:
        raise CliError(f"{args.source} is a policy file: give the data with --dataset")
    task, dataset = ope.source_dataset(trained, args.dataset, args.dataset_size,
                                       args.dataset_seed)
    ope.check_dimensions(described, dataset)
    result = ope.evaluate_policy(policy, dataset, config, args.seed,
                                 ope.initial_states(task, seed=args.seed), tuple(args.risk),
                                 progress=not args.no_progress)
    result = dict(policy=described, **result)
    out = Path(args.out) if args.out else ope.default_out(args.source)
    write_json_atomic(out, result)
    print(f"{described['algorithm']} policy, {result['dataset']['start_states']} start states "
          f"of {dataset.source} (gamma {config.gamma:g}, {config.ensemble} critics):")
    for where in ("start_states", "initial_states"):
        for risk, value in result.get(where, {}).items():
            print(f"  {where.replace('_', ' '):14s} {risk:10s} {value['estimate']:10.3f}  "
                  f"[{value['low']:.3f}, {value['high']:.3f}]")
    print(f"wrote {out}")
    return 0


def cmd_plot(argv: list[str]) -> int:
    from mqncqr.plots import plot_runs

    parser = _Parser(
        prog="mqncqr plot", description="Figures of one or several runs (PNG): learning "
        "curves, final return histogram, learned quantiles, Z tails, crossing ratio.")
    parser.add_argument("run_dirs", nargs="+", help="run directories written by mqncqr train")
    parser.add_argument("--out", help="folder for the PNG files (default RUN_DIR/plots)")
    args = parser.parse_args(argv)
    written = plot_runs(args.run_dirs, args.out)
    if not written:
        raise CliError(f"nothing to plot in {' '.join(args.run_dirs)}: no finite values in "
                       "progress.csv or eval.csv, no summary and no checkpoint")
    for path in written:
        print(path)
    return 0


def cmd_compare(argv: list[str]) -> int:
    from mqncqr.algos import ALGORITHMS, get_algorithm
    from mqncqr.compare import TrialsFailed, failed_trial, results_markdown, run_study
    from mqncqr.study import cli_study, load_study
    from mqncqr.train import RunArgs, request_cpu_devices

    parser = _Parser(
        prog="mqncqr compare",
        description="Train every algorithm on every seed (and every dataset of a --study "
        "file) with the same data, steps and evaluation, the seeds of one algorithm in one "
        "vmapped program (finished runs are skipped, interrupted ones resume), then write "
        "OUT/results.md, OUT/results.json and the learning curves.")
    parser.add_argument("--study", help="a study file (TOML or JSON: datasets x algorithms x "
                        "seeds x overrides; see studies/); replaces the flags below but --out "
                        "and --only")
    parser.add_argument("--only", nargs="+", default=(), metavar="DATASET[/LABEL]",
                        help="with --study: train and tabulate only these datasets or cells")
    parser.add_argument("--algos", nargs="+",
                        help=f"algorithms ({', '.join(ALGORITHMS)}; alias codac)")
    parser.add_argument("--dataset", default=RunArgs.dataset,
                        help="built-in dataset name, a D4RL-format or project HDF5 file, or "
                        "minari:ID (as `mqncqr train --dataset`)")
    parser.add_argument("--env", help="evaluation env of a dataset file (as `mqncqr train`)")
    parser.add_argument("--stochastic", help="its risky wrapper: official, paper or none")
    parser.add_argument("--preset", nargs="+", default=(), metavar="[ALGO=]NAME",
                        help="presets, for every algorithm or for ALGO only (see `mqncqr "
                        "presets`)")
    parser.add_argument("--set", nargs="+", default=(), dest="assignments",
                        metavar="[ALGO.]FIELD=VALUE",
                        help="config field overrides (no ALGO: every algorithm that has the "
                        "field; run.FIELD: a run setting such as run.eval_episodes=20)")
    parser.add_argument("--risk", default="cvar:0.1",
                        help="risk measure for the algorithms that have one (default cvar:0.1)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2],
                        help="training seeds (default 0 1 2)")
    parser.add_argument("--steps", type=int, help="updates per run (default: the task's)")
    parser.add_argument("--out", required=True, help="folder for the runs and the results")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local (default): the trials (the seeds of one dataset and "
                        "algorithm, trained together) one after the other in this process; "
                        "ray: each trial a Ray task (pip install 'mqncqr[ray]'), the same "
                        "runs and results, no progress bars; a trial that fails is reported "
                        "and the others go on, and the exit status is 1")
    parser.add_argument("--address", help="with --backend ray: an existing Ray cluster "
                        "(e.g. auto or HOST:6379; default: a Ray instance started here with "
                        "this machine's CPUs). The --out folder and the dataset files must be "
                        "on a filesystem every node shares, with mqncqr installed on each")
    parser.add_argument("--cpus-per-trial", type=float, metavar="N",
                        help="with --backend ray: the CPUs each trial declares (default: all "
                        "of a node's, one trial per node at a time)")
    parser.add_argument("--select", choices=("last", "ope"), default="last",
                        help="ope: also estimate each run's CVaR from its dataset alone "
                        "(`mqncqr ope`, kept in RUN/ope.json) and report which run that "
                        "estimate, the runs' own critics and the rollouts would each pick "
                        "(docs/ope.md#choosing-among-runs)")
    parser.add_argument("--ope-steps", type=int, metavar="N",
                        help="with --select ope: updates of each estimate (default "
                        "`mqncqr ope`'s)")
    args = parser.parse_args(argv)
    if args.ope_steps is not None and args.select != "ope":
        raise CliError("--ope-steps goes with --select ope")
    if args.backend != "ray" and (args.address or args.cpus_per_trial is not None):
        raise CliError("--address and --cpus-per-trial go with --backend ray")
    backend = None
    if args.backend == "ray":
        from mqncqr.ray_backend import RayBackend

        backend = RayBackend(args.address, args.cpus_per_trial)
    if args.study:
        given = [flag for flag, value in (("--algos", args.algos), ("--preset", args.preset),
                                          ("--set", args.assignments), ("--env", args.env),
                                          ("--stochastic", args.stochastic)) if value]
        given += [f for f in ("--dataset", "--risk", "--seeds", "--steps")
                  if any(a == f or a.startswith(f + "=") for a in argv)]
        if given:
            raise CliError(f"--study {args.study} defines the study; {', '.join(given)} "
                           "cannot be given with it (edit the file, or use --only)")
        study = load_study(args.study)
    else:
        if args.only:
            raise CliError("--only selects datasets of a --study file")
        if not args.algos:
            raise CliError("mqncqr compare: give --algos ALGO ... or --study FILE (see "
                           "mqncqr compare --help)")
        study = cli_study(args.algos, args.dataset, args.risk, args.seeds, args.steps,
                          args.env, args.stochastic, args.preset, args.assignments)
    if any(get_algorithm(e.algo).split_batch for e in study.entries):  # the runs' auto,
        request_cpu_devices(2)  # before JAX starts: 2, measured not to slow the 1-device runs
    try:
        results = run_study(study, args.out, progress=not args.no_progress,
                            log=lambda m: print(m, flush=True),
                            command=" ".join(["mqncqr", "compare", *argv]),
                            only=tuple(args.only), backend=backend, select=args.select,
                            ope_config=_ope_config(args.ope_steps))
    except TrialsFailed as err:
        failed = [f.record() for f in err.failures]
    else:
        failed = results.get("failed", [])
        print(results_markdown(results), end="")
        for name in ("results.md", "results.json"):
            print(f"wrote {Path(args.out) / name}")
        for figure in results.get("figures", []):
            print(f"wrote {figure}")
    for f in failed:  # one line per failed trial
        print(f"mqncqr: trial failed: {failed_trial(f)}", file=sys.stderr)
    return 1 if failed else 0


def _ope_config(steps: int | None):
    from mqncqr.ope import OPEConfig

    config = OPEConfig() if steps is None else OPEConfig(steps=steps)
    config.validate()  # before any training
    return config


# the SACConfig fields `collect` sets from flags of other names, or none (batch_size...)
COLLECT_FLAGS = {"train_steps": "--sac-steps", "start_steps": "--start-steps",
                 "eval_every": "--eval-every", "checkpoint_every": "--checkpoint-every",
                 "hidden": "--hidden", "seed": "--seed"}


def cmd_collect(argv: list[str]) -> int:
    from mqncqr.collect.pipeline import LEVELS, collect
    from mqncqr.collect.sac import SACConfig

    d = SACConfig()
    parser = _Parser(prog="mqncqr collect", description="A D4RL-style dataset for a Gymnasium "
                     "v5 env (D4RL recipe): one SAC run (resumable: rerun the same command), then "
                     "rollouts of the level's policy. Levels: " + ", ".join(LEVELS) + ".")
    parser.add_argument("--env", required=True, help="Hopper-v5, HalfCheetah-v5, Walker2d-v5")
    parser.add_argument("--level", required=True, choices=LEVELS)
    parser.add_argument("--size", type=int, default=1_000_000, help="transitions (default 1M; "
                        "medium-replay is the SAC buffer up to the medium policy instead)")
    parser.add_argument("--out", required=True, help="output HDF5 file (never overwritten)")
    parser.add_argument("--seed", type=_seed, default=d.seed)
    parser.add_argument("--sac-steps", type=int, default=d.train_steps,
                        help="environment steps of SAC training")
    parser.add_argument("--start-steps", type=int, default=d.start_steps)
    parser.add_argument("--eval-every", type=int, default=d.eval_every)
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    parser.add_argument("--hidden", type=int, default=d.hidden)
    parser.add_argument("--work", help="SAC run directory, shared by the levels of one env and "
                        "seed (default: next to --out)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    config = SACConfig(env_id=args.env, seed=args.seed, train_steps=args.sac_steps,
                       start_steps=min(args.start_steps, args.sac_steps - 1),
                       eval_every=args.eval_every, checkpoint_every=args.checkpoint_every,
                       hidden=args.hidden)
    _validate_with_flags(config, COLLECT_FLAGS)
    try:
        meta = collect(args.env, args.level, args.size, args.out, config, args.work,
                       progress=not args.no_progress)
    except KeyboardInterrupt as err:
        raise TrainingInterrupted(str(err) or "interrupted; rerun the same command to "
                                  "resume") from None
    print(f"wrote {args.out}: {meta['rows']} transitions of {args.env} {args.level}, "
          f"mean episode return {meta['mean_return']}")
    return 0


def cmd_relabel(argv: list[str]) -> int:
    from mqncqr.data.formats import check_arrays, read_hdf5_arrays, save_hdf5
    from mqncqr.data.relabel import HALFCHEETAH_REWARDS, PITCH_RULES, relabel
    from mqncqr.envs.stochastic import ENV_IDS, TASKS, VARIANTS

    parser = _Parser(prog="mqncqr relabel", description="Write a copy of a D4RL-format file "
                     "with the stochastic rewards of the paper's Section V-B (see "
                     "docs/algorithm.md; the input is never modified).")
    parser.add_argument("path", help="input D4RL-format or project HDF5 file")
    parser.add_argument("--task", required=True, choices=TASKS)
    parser.add_argument("--variant", default="official", choices=VARIANTS)
    parser.add_argument("--seed", type=_seed, default=0, help="seed of the penalty draws")
    parser.add_argument("--out", required=True, help="output HDF5 file (must not exist)")
    parser.add_argument("--pitch", choices=PITCH_RULES, help="hopper, walker2d: next "
                        "(default): the pitch of the next observation, while healthy by v5's "
                        "rule, as the live wrapper; current: the released code's and O-RAAC's "
                        "rule, the row's own observation with no health check")
    parser.add_argument("--halfcheetah-reward", choices=HALFCHEETAH_REWARDS, help="halfcheetah: "
                        "the reward the penalty applies to, the file's own (default) or, as "
                        "the released code writes every row, the re-simulated one")
    args = parser.parse_args(argv)
    halfcheetah = args.task.startswith("halfcheetah")
    if (args.pitch if halfcheetah else args.halfcheetah_reward) is not None:
        raise CliError(f"{'--pitch' if halfcheetah else '--halfcheetah-reward'} does not "
                       f"apply to --task {args.task}")
    src, out = Path(args.path), Path(args.out)
    if out.exists() or (src.exists() and out.resolve() == src.resolve()):
        raise CliError(f"{out} exists; relabel never overwrites a file (choose another --out)")
    if not out.parent.is_dir():
        raise CliError(f"--out {out}: its folder {out.parent} does not exist")
    arrays, metadata = read_hdf5_arrays(src)
    check_arrays(arrays, str(src))
    result = relabel(arrays, args.task, args.variant, args.seed, source=str(src),
                     metadata=metadata, pitch=args.pitch,
                     halfcheetah_reward=args.halfcheetah_reward)
    meta = dict(metadata, env_id=ENV_IDS[args.task], stochastic=result.metadata,
                relabelled_from=str(src))
    save_hdf5(out, result.data, meta)
    m = result.metadata
    rule = f"pitch {m['pitch']}" if "pitch" in m else f"{m['halfcheetah_reward']} reward"
    print(f"wrote {out}: {m['rows']} rows, {m['risky_rows']} risky, {m['penalized_rows']} "
          f"penalized ({args.task}, {args.variant}, {rule}, seed {args.seed})")
    return 0


def cmd_datasets(argv: list[str]) -> int:
    from mqncqr.data.formats import d4rl_root, local_datasets, minari_root, project_root
    from mqncqr.tasks import BUILTIN, get_task

    if argv in (["-h"], ["--help"]):
        print("usage: mqncqr datasets\n\nThe built-in datasets and the dataset files found "
              "in the local data folders.")
        return 0
    if argv:
        raise CliError("`mqncqr datasets` takes no arguments")
    print("built-in (generated on the fly, deterministic given --dataset-seed):")
    for name in BUILTIN:
        task = get_task(name.replace("-L", "-3"))
        steps = "L + 1" if name.endswith("-L") else task.max_steps
        print(f"  {name:28s} {task.default_size:>10,d} transitions  env: {name} "
              f"(max {steps} steps)")
    found = local_datasets()
    roots = {"d4rl": f"D4RL files in {d4rl_root()} ($D4RL_DATASET_DIR)",
             "minari": f"Minari datasets in {minari_root()} ($MINARI_DATASETS_PATH)",
             "mqncqr": f"project files in {project_root()} ($MQNCQR_DATA_DIR)"}
    for label, title in roots.items():
        print(f"{title}:")
        if not found[label]:
            print("  (none)")
        for item in found[label]:
            if item["problem"]:
                print(f"  {item['path']}  unreadable: {item['problem']}")
                continue
            rows = "?" if item["rows"] is None else f"{item['rows']:,d}"
            extra = f", stochastic {item['stochastic']}" if item.get("stochastic") else ""
            print(f"  {item['path']}  {rows} rows  env: {item['env_id'] or '?'}{extra}")
    return 0


COMMANDS = {"train": cmd_train, "evaluate": cmd_evaluate, "presets": cmd_presets,
            "datasets": cmd_datasets, "bench": cmd_bench, "plot": cmd_plot,
            "compare": cmd_compare, "collect": cmd_collect, "relabel": cmd_relabel,
            "export": cmd_export, "ope": cmd_ope}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        return _fail(f"unknown command {command!r}; choose one of {', '.join(COMMANDS)}")
    try:
        return COMMANDS[command](rest)
    except BrokenPipeError:  # the reader left (mqncqr ... | head): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no flush error
        return 0
    except (CliError, DatasetError, ValueError, TrainingDiverged) as err:
        return _fail(str(err))
    except OSError as err:  # a missing file, a directory where a file goes, a full disk...
        return _fail(str(err))
    except TrainingInterrupted as err:
        print(f"mqncqr: {err}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("mqncqr: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
