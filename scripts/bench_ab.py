"""Interleaved A/B of one config field on a `mqncqr bench` case.

This VM's timings move by 10-30% between runs, so a single bench run cannot tell a 10%
change. This runs the case with each value of the field in turn, `rounds` times over
(value A, value B, value A, ...), and reports every run and the mean per value.

    python scripts/bench_ab.py --case mqn-cqr-paper --field critic_batch_blocks --values 1 8 \\
        --rounds 3 --json docs/results/ab_critic_batch_blocks_mqn_cqr_paper.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from mqncqr import bench
from mqncqr.io import write_json_atomic


def _parse(value: str):
    return json.loads(value) if value.lower() not in ("true", "false") else value == "true"


def run(case_name: str, field: str, values: list, rounds: int, repeats: int) -> dict:
    case = bench.CASES[case_name]
    runs = {str(v): [] for v in values}
    for _ in range(rounds):
        for value in values:
            variant = dataclasses.replace(case, overrides=case.overrides + ((field, value),))
            out = bench.bench_case(case_name, variant, repeats=repeats)
            runs[str(value)].append({"updates_per_s": out["updates_per_s"],
                                     "peak_memory_mb": out["peak_memory_mb"]})
            print(f"{case_name} {field}={value}: {out['updates_per_s']:.3f} updates/s, "
                  f"peak {out['peak_memory_mb']:.0f} MB", flush=True)
    means = {v: sum(r["updates_per_s"] for r in rs) / len(rs) for v, rs in runs.items()}
    print("mean updates/s:", {v: round(m, 3) for v, m in means.items()})
    return {"case": case_name, "field": field, "values": values, "rounds": rounds,
            "repeats": repeats, "runs": runs, "mean_updates_per_s": means,
            "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", required=True, choices=list(bench.CASES))
    parser.add_argument("--field", required=True, help="a field of the case's config")
    parser.add_argument("--values", required=True, nargs="+", type=_parse,
                        help="values to compare (JSON: 1, 8, \"bfloat16\", true)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per run")
    parser.add_argument("--json", help="write the runs here")
    args = parser.parse_args()
    result = run(args.case, args.field, args.values, args.rounds, args.repeats)
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
