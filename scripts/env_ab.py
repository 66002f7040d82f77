"""A/B of an environment variable (XLA_FLAGS, say) on a `mqncqr bench` case, in fresh
processes: `scripts/bench_k_sweep.py` at one K with the variable unset and set, in turn.

    python scripts/env_ab.py --case mqn-cqr-paper \\
        --set XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=-reduce --rounds 3 \\
        --json docs/results/ab_xla_no_ynn_reduce_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse
import os

from bench_k_sweep import alternate_processes  # scripts/ is on sys.path when run as a script

from mqncqr import bench
from mqncqr.io import write_json_atomic


def run(case: str, name: str, value: str, k: int | None, calls: int, rounds: int) -> dict:
    k = k or bench.CASES[case].scan_steps
    clean = {key: v for key, v in os.environ.items() if key != name}  # the variable unset
    arms = {"without": {"base_env": clean},
            f"{name}={value}": {"base_env": clean, "env": {name: value}}}
    return {"case": case, "k": k, "calls": calls, "rounds": rounds, "variable": name,
            "value": value, **alternate_processes(case, k, calls, rounds, arms),
            "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="mqn-cqr-paper", choices=list(bench.CASES))
    parser.add_argument("--set", required=True, help="NAME=VALUE for the second arm")
    parser.add_argument("--k", type=int, help="updates per call (default: the case's)")
    parser.add_argument("--calls", type=int, default=4, help="timed calls per process")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", help="write the runs here")
    args = parser.parse_args()
    name, sep, value = args.set.partition("=")
    if not sep or not name:
        parser.error(f"--set {args.set!r}: expected NAME=VALUE")
    result = run(args.case, name, value, args.k, args.calls, args.rounds)
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
