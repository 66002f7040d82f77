"""Paired A/B of XLA compile options on a `mqncqr bench` case, in one process.

Each arm compiles the case's chunk of updates with the library's own options
(`train.compiler_options`) updated by one JSON object of XLA debug options, passed to that
compile only (`jax.jit(compiler_options=...)`), so the arms run side by side on the same data
and keys (`bench_ab.paired_updates`), unlike `env_ab.py`'s XLA_FLAGS in fresh processes.
The first arm, `library`, is the program `mqncqr train` and `mqncqr bench` compile.

    python scripts/options_ab.py --case mqn-cqr-pointmass --calls 8 \\
        --options '{"xla_disable_hlo_passes": "tree_reduction_rewriter"}' \\
                  '{"xla_cpu_multi_thread_eigen": false}' \\
        --json docs/results/ab_options_mqn_cqr_pointmass.json
"""

from __future__ import annotations

import argparse
import contextlib
import json

from bench_ab import paired_updates  # scripts/ is on sys.path when run as a script

from mqncqr import bench, train
from mqncqr.io import write_json_atomic
from mqncqr.train import request_cpu_devices


@contextlib.contextmanager
def added_options(options: dict):
    """While inside, `train.compiler_options` returns the library's options and `options`."""
    library = train.compiler_options
    train.compiler_options = lambda *args, **kwargs: {**library(*args, **kwargs), **options}
    try:
        yield
    finally:
        train.compiler_options = library


def run(case_name: str, option_sets: list[dict], calls: int) -> dict:
    case = bench.CASES[case_name]
    request_cpu_devices(case.batch_devices)
    arms = {"library": (case, added_options({}))}
    for options in option_sets:
        arms[json.dumps(options, sort_keys=True)] = (case, added_options(options))
    timings = paired_updates(arms, calls)
    for label, timing in timings.items():
        print(f"{case_name} {label}: {timing['updates_per_s']:.2f} updates/s "
              f"(median of {calls} calls)", flush=True)
    return {"case": case_name, "calls": calls, "option_sets": option_sets,
            "timings": timings, "machine": bench.machine()}


def _options(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise argparse.ArgumentTypeError(
            f"--options takes JSON objects: {text!r}: {error}") from None
    if not isinstance(value, dict) or not value:
        raise argparse.ArgumentTypeError(f"--options takes non-empty JSON objects, got {text!r}")
    return value


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", required=True, choices=list(bench.CASES))
    parser.add_argument("--options", required=True, nargs="+", type=_options,
                        help="one JSON object of XLA options per arm")
    parser.add_argument("--calls", type=int, default=8, help="timed calls per arm")
    parser.add_argument("--json", help="write the timings here")
    args = parser.parse_args()
    result = run(args.case, args.options, args.calls)
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
