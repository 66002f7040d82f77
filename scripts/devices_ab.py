"""How many CPU devices should a case's minibatch be split across on this host? The case and
its -2dev / -4dev / -8dev variants (`--batch-devices`), each in a fresh process, in turn,
`rounds` times.

A process's unused CPU devices slow a program that runs on one
(docs/performance.md#the-default---batch-devices-auto), so
the paired A/B of `scripts/bench_ab.py --field batch_devices`, which compiles every device
count in one process, handicaps the smaller counts; here every count gets a process with
exactly its devices (`scripts/bench_k_sweep.py` at the case's K).

    python scripts/devices_ab.py --case mqn-cqr-paper --devices 1 2 4 8 --rounds 2 \\
        --json docs/results/devices_ab_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse

from bench_k_sweep import in_fresh_process  # scripts/ is on sys.path when run as a script

from mqncqr import bench
from mqncqr.io import write_json_atomic


def case_name(case: str, devices: int) -> str:
    return case if devices == 1 else f"{case}-{devices}dev"


def run(case: str, devices: list[int], calls: int, rounds: int, json_path: str | None) -> dict:
    names = [case_name(case, d) for d in devices]
    missing = [n for n in names if n not in bench.CASES]
    if missing:
        raise SystemExit(f"no bench case {missing[0]!r}: {case!r} has no such variant")
    runs = {n: [] for n in names}
    result = {"case": case, "devices": devices, "calls": calls, "rounds": rounds, "runs": runs,
              "machine": bench.machine()}
    for _ in range(rounds):
        for name in names:
            row = in_fresh_process(name, bench.CASES[name].scan_steps, calls)
            runs[name].append(row)
            print(f"{name}: {row['updates_per_s']:.3f} updates/s", flush=True)
            result["mean_updates_per_s"] = {
                n: sum(r["updates_per_s"] for r in rows) / len(rows)
                for n, rows in runs.items() if rows}
            if json_path:  # after every process: an interrupted sweep keeps what it measured
                write_json_atomic(json_path, result)
    print("mean updates/s:", {n: round(m, 3) for n, m in result["mean_updates_per_s"].items()})
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="mqn-cqr-paper", choices=list(bench.CASES))
    parser.add_argument("--devices", nargs="+", type=int, default=[1, 2, 4, 8])
    parser.add_argument("--calls", type=int, default=4, help="timed calls per process")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", help="write the runs here (after every process)")
    args = parser.parse_args()
    run(args.case, args.devices, args.calls, args.rounds, args.json)


if __name__ == "__main__":
    main()
