"""A/B of glibc thresholds (`bench_k_sweep.tune_malloc`) on a bench case, in fresh processes.

glibc's settings hold for a whole process, so the two arms cannot share one: this runs
`scripts/bench_k_sweep.py` at one K in fresh processes, tuned and untuned in turn, `rounds`
times each, and collects their updates/s and page faults.

    python scripts/malloc_ab.py --case mqn-cqr-paper --k 16 --rounds 3 \\
        --json docs/results/ab_malloc_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

from mqncqr import bench
from mqncqr.io import write_json_atomic

HERE = os.path.dirname(os.path.abspath(__file__))


def one(case: str, k: int, calls: int, tuned: bool) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        out = os.path.join(folder, "sweep.json")
        command = [sys.executable, os.path.join(HERE, "bench_k_sweep.py"), "--case", case,
                   "--ks", str(k), "--calls", str(calls), "--json", out]
        subprocess.run(command + (["--tune-malloc"] if tuned else []), check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with open(out) as f:
            timing = json.load(f)["timings"][str(k)]
    return {"updates_per_s": timing["updates_per_s"],
            "minor_page_faults_per_call": timing["minor_page_faults_per_call"]}


def run(case: str, k: int, calls: int, rounds: int) -> dict:
    runs = {"tuned": [], "glibc-defaults": []}
    for _ in range(rounds):
        for label in runs:
            row = one(case, k, calls, label == "tuned")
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
