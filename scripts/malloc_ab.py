"""A/B of glibc thresholds (`bench_k_sweep.tune_malloc`) on a bench case, in fresh processes.

glibc's settings hold for a whole process, so the two arms cannot share one: this runs
`scripts/bench_k_sweep.py` at one K in fresh processes, tuned and untuned in turn, `rounds`
times each, and collects their updates/s and page faults.

    python scripts/malloc_ab.py --case mqn-cqr-paper --k 16 --rounds 3 \\
        --json docs/results/ab_malloc_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse

from bench_k_sweep import alternate_processes  # scripts/ is on sys.path when run as a script

from mqncqr import bench
from mqncqr.io import write_json_atomic


def run(case: str, k: int, calls: int, rounds: int) -> dict:
    arms = {"tuned": {"extra": ("--tune-malloc",)}, "glibc-defaults": {}}
    return {"case": case, "k": k, "calls": calls, "rounds": rounds,
            **alternate_processes(case, k, calls, rounds, arms), "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="mqn-cqr-paper", choices=list(bench.CASES))
    parser.add_argument("--k", type=int, default=16, help="updates per compiled call")
    parser.add_argument("--calls", type=int, default=6, help="timed calls per process")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", help="write the runs here")
    args = parser.parse_args()
    result = run(args.case, args.k, args.calls, args.rounds)
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
