"""What one cell of the stochastic-MuJoCo study costs: `mqncqr bench`'s timing of the
compiled update under the `mujoco-cpu` protocol, 3 vmapped seeds, at hopper's sizes, for
every algorithm of the table, and two larger MQN-CQR protocols beside it (width 128; N = 16
with 15 penalty actions). Written to --json with the machine and the commit.

    python scripts/protocol_cost.py --json docs/results/stochastic_mujoco/protocol_cost.json
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from mqncqr import bench
from mqncqr.algos import get_algorithm
from mqncqr.algos.presets import RUN_PRESETS, apply_presets
from mqncqr.io import write_json_atomic
from mqncqr.provenance import commit as source_commit

PROTOCOL = "mujoco-cpu"
ENTRIES = {  # label: (algorithm, presets, overrides)
    "mqn-cqr": ("mqn-cqr", ("hopper-medium-cvar0.1", PROTOCOL), {}),
    "mqn-cqr-released": ("mqn-cqr", ("hopper-medium-cvar0.1", PROTOCOL, "released"), {}),
    "iqn-cqr": ("iqn-cqr", ("hopper-medium-cvar0.1", PROTOCOL), {}),
    "cql": ("cql", ("hopper-medium-neutral", PROTOCOL), {}),
    "oraac": ("oraac", (PROTOCOL,), {}),
    "bc": ("bc", (PROTOCOL,), {}),
    "mqn-cqr-width128": ("mqn-cqr", ("hopper-medium-cvar0.1", PROTOCOL), {"hidden": 128}),
    "mqn-cqr-n16-m5": ("mqn-cqr", ("hopper-medium-cvar0.1", PROTOCOL),
                       {"n_quantiles": 16, "n_target_quantiles": 16, "n_risk_quantiles": 16,
                        "num_penalty_actions": 5}),
}


def case(algo_name: str, presets, overrides: dict, seeds: int) -> bench.Case:
    algo = get_algorithm(algo_name)
    default = algo.default_config()
    config = dataclasses.replace(apply_presets(default, presets), **overrides)
    changed = tuple((f.name, getattr(config, f.name)) for f in dataclasses.fields(config)
                    if getattr(config, f.name) != getattr(default, f.name))
    return bench.Case(algo_name, changed, seeds=seeds, scan_steps=50)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--only", nargs="*", default=list(ENTRIES))
    args = parser.parse_args()
    steps = RUN_PRESETS[PROTOCOL]["steps"]
    commit = source_commit()
    rows = []
    for label in args.only:
        row = bench.bench_case(label, case(*ENTRIES[label], args.seeds), repeats=3)
        row["cell_minutes_training"] = args.seeds * steps / row["updates_per_s"] / 60
        rows.append(row)
        print(f"{label:18s} {row['updates_per_s']:7.1f} seed-updates/s, "
              f"{row['gflop_per_update'] or float('nan'):.2f} GFLOP/update: a cell of "
              f"{args.seeds} seeds x {steps} updates trains in "
              f"{row['cell_minutes_training']:.0f} min", flush=True)
        if args.json:
            write_json_atomic(args.json, {"machine": bench.machine(), "commit": commit,
                                          "seeds": args.seeds, "steps": steps, "results": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
