"""A/B of glibc thresholds (`bench_k_sweep.tune_malloc`) on a bench case, in fresh processes.

glibc's settings hold for a whole process, so the two arms cannot share one: this runs
`scripts/bench_k_sweep.py` at one K in fresh processes, tuned and untuned in turn, `rounds`
times each, and collects their updates/s and page faults.

    python scripts/malloc_ab.py --case mqn-cqr-paper --k 16 --rounds 3 \\
        --json docs/results/ab_malloc_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse

import numpy as np
from bench_k_sweep import in_fresh_process  # scripts/ is on sys.path when run as a script

from mqncqr import bench
from mqncqr.io import write_json_atomic


def run(case: str, k: int, calls: int, rounds: int) -> dict:
    runs = {"tuned": [], "glibc-defaults": []}
    for _ in range(rounds):
        for label in runs:
            row = in_fresh_process(case, k, calls, ("--tune-malloc",) if label == "tuned" else ())
            runs[label].append(row)
            print(f"{case} K={k} {label}: {row['updates_per_s']:.3f} updates/s, "
                  f"{row['minor_page_faults_per_call']:.0f} page faults per call", flush=True)
    means = {label: float(np.mean([r["updates_per_s"] for r in rows]))
             for label, rows in runs.items()}
    print("mean updates/s:", {label: round(m, 3) for label, m in means.items()})
    return {"case": case, "k": k, "calls": calls, "rounds": rounds, "runs": runs,
            "mean_updates_per_s": means, "machine": bench.machine()}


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
