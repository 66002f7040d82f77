"""Updates/s of a `mqncqr bench` case against K, the updates per compiled call.

Every call of the compiled block pays fixed costs: the dispatch, and the CPU runtime's large
temporary buffers, which it maps anew on every call and the kernel then faults in page by
page (counted here as minor page faults per call). A chunk of K updates pays them once, so
a small K understates what training at the trainer's K = 250 gets. The programs for every
K are compiled first and timed in alternation (`bench.paired_ms`).

    python scripts/bench_k_sweep.py --case mqn-cqr-paper --ks 1 2 4 8 16 \\
        --json docs/results/k_sweep_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import os
import subprocess
import sys
import tempfile

from bench_ab import program  # scripts/ is on sys.path when run as a script

from mqncqr import bench
from mqncqr.io import write_json_atomic


def tune_malloc() -> dict:
    """glibc only: serve requests up to 32 MB (the most it allows) from the heap and never
    trim it, so that freed buffers stay mapped between calls. An experiment
    (docs/results/ab_malloc_mqn_cqr_paper.json, docs/performance.md#fixed-costs-of-a-call):
    it made the page faults per call deterministic but not the updates faster, so the library
    does not do it."""
    if not sys.platform.startswith("linux"):
        return {}
    libc = ctypes.CDLL("libc.so.6")
    done = {}
    for name, param, value in (("mmap_threshold", -3, 32 * 2**20),  # M_MMAP_THRESHOLD
                               ("trim_threshold", -1, 2**31 - 1)):  # M_TRIM_THRESHOLD
        if libc.mallopt(ctypes.c_int(param), ctypes.c_int(value)) == 1:
            done[name] = value
    return done


def run(case_name: str, ks: list[int], calls: int, tuned_malloc: bool) -> dict:
    tuned = tune_malloc() if tuned_malloc else {}
    case = bench.CASES[case_name]
    programs, per_call = {}, {}
    for k in ks:
        fn, args, per_call[str(k)] = program(dataclasses.replace(case, scan_steps=k))
        programs[str(k)] = (fn, args)
    timings = bench.paired_ms(programs, calls)
    for k, timing in timings.items():  # seed-updates for a vmapped case
        timing["updates_per_s"] = per_call[k] / timing["median_ms"] * 1e3
        print(f"{case_name} K={k}: {timing['updates_per_s']:.3f} updates/s, "
              f"{timing['minor_page_faults_per_call']:.0f} minor page faults per call",
              flush=True)
    return {"case": case_name, "ks": ks, "calls": calls, "timings": timings,
            "malloc_tuned": tuned, "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
            "machine": bench.machine()}


def in_fresh_process(case: str, k: int, calls: int, extra: tuple = (), env: dict | None = None,
                     base_env: dict | None = None) -> dict:
    """This script at one K in a new Python process (`extra` arguments, `env` variables added
    to `base_env`, by default this process's environment): {"updates_per_s",
    "minor_page_faults_per_call"}. For A/Bs of what holds for a whole process (the
    allocator's settings, XLA's flags, the library's code on sys.path)."""
    with tempfile.TemporaryDirectory() as folder:
        out = os.path.join(folder, "sweep.json")
        command = [sys.executable, os.path.abspath(__file__), "--case", case, "--ks", str(k),
                   "--calls", str(calls), "--json", out, *extra]
        environment = dict(os.environ if base_env is None else base_env, **(env or {}))
        subprocess.run(command, check=True, env=environment,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with open(out) as f:
            timing = json.load(f)["timings"][str(k)]
    return {"updates_per_s": timing["updates_per_s"],
            "minor_page_faults_per_call": timing["minor_page_faults_per_call"]}


def alternate_processes(case: str, k: int, calls: int, rounds: int, arms: dict) -> dict:
    """Each arm in a fresh process (`in_fresh_process`), the arms in turn, `rounds` times:
    {"runs": {label: [row, ...]}, "mean_updates_per_s": {label: mean}}. `arms` maps a label
    to the keyword arguments of `in_fresh_process` (extra, env, base_env)."""
    runs = {label: [] for label in arms}
    for _ in range(rounds):
        for label, kwargs in arms.items():
            row = in_fresh_process(case, k, calls, **kwargs)
            runs[label].append(row)
            print(f"{case} K={k} {label}: {row['updates_per_s']:.3f} updates/s, "
                  f"{row['minor_page_faults_per_call']:.0f} page faults per call", flush=True)
    means = {label: sum(r["updates_per_s"] for r in rows) / len(rows)
             for label, rows in runs.items()}
    print("mean updates/s:", {label: round(m, 3) for label, m in means.items()})
    return {"runs": runs, "mean_updates_per_s": means}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="mqn-cqr-paper", choices=list(bench.CASES))
    parser.add_argument("--ks", nargs="+", type=int, default=[1, 2, 4, 8, 16])
    parser.add_argument("--calls", type=int, default=6, help="timed calls per K")
    parser.add_argument("--tune-malloc", action="store_true",
                        help="set glibc's mmap and trim thresholds first (tune_malloc)")
    parser.add_argument("--json", help="write the timings here")
    args = parser.parse_args()
    from mqncqr.train import request_cpu_devices  # here: older trees lack it (commit_ab.py)

    request_cpu_devices(bench.CASES[args.case].batch_devices)  # a -Ndev case's N
    result = run(args.case, args.ks, args.calls, args.tune_malloc)
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
