"""How the actor's learning-rate schedule decides where the quick start's policy ends.

Trains `mqncqr train` (PointMass, cvar:0.1) for five seeds in one vmapped program per
schedule and writes every seed's evaluations (worst-0.1 return every 1000 updates, and the
final 100-episode evaluation) to OUT.json:

* `constant`: `--actor-lr-decay-steps 0` (no decay);
* `whole`: a cosine decay over the whole run (`--actor-lr-decay-start 0
  --actor-lr-decay-steps 12000`);
* `late`: held for 8000 updates, then a cosine decay to 0 over the last 4000 (the task's
  default).

    python scripts/pointmass_actor_decay.py --schedules whole late \
        --out docs/results/pointmass_actor_decay
    python scripts/pointmass_actor_decay.py --schedules constant late \
        --seeds 0 1 2 3 4 5 6 7 8 9 --out docs/results/pointmass_actor_decay_10seeds

Run directories go under OUT_runs/. With `--tabulate SCHEDULE=DIR ...` it only reads
finished `--seeds` run directories (one per schedule) and writes the table.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

from mqncqr.io import write_json_atomic

SCHEDULES = {"constant": ("0", "0"), "whole": ("0", "12000"), "late": ("8000", "4000")}
SEEDS = (0, 1, 2, 3, 4)


def train(schedule: str, out: Path, seeds) -> None:
    start, steps = SCHEDULES[schedule]
    cmd = [sys.executable, "-m", "mqncqr", "train", "--seeds", *map(str, seeds),
           "--actor-lr-decay-start",
           start, "--actor-lr-decay-steps", steps, "--no-progress", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr}")


def read(schedule: str, root: Path) -> dict:
    seeds = {}
    for seed_dir in sorted(root.glob("seed*")):
        with open(seed_dir / "eval.csv", newline="") as f:
            evals = [(int(r["step"]), float(r["worst_0.1_return"])) for r in csv.DictReader(f)]
        summary = json.loads((seed_dir / "summary.json").read_text())
        seeds[seed_dir.name] = {"worst_0.1_by_step": evals, "final": summary["final"]}
    return {"schedule": schedule, "actor_lr_decay": SCHEDULES[schedule], "seeds": seeds}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--schedules", nargs="*", default=list(SCHEDULES), choices=SCHEDULES)
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS),
                        help="trained in one vmapped program per schedule")
    parser.add_argument("--out", default="docs/results/pointmass_actor_decay")
    parser.add_argument("--tabulate", nargs="*", metavar="SCHEDULE=DIR",
                        help="read these finished runs instead of training")
    args = parser.parse_args()
    out = Path(args.out)
    if args.tabulate:
        roots = dict(item.split("=", 1) for item in args.tabulate)
    else:
        roots = {s: out.parent / f"{out.name}_runs" / s for s in args.schedules}
        for schedule, root in roots.items():
            train(schedule, root, args.seeds)
    results = [read(schedule, Path(root)) for schedule, root in roots.items()]
    write_json_atomic(out.with_suffix(".json"), results)
    for result in results:
        print(result["schedule"])
        for seed, row in result["seeds"].items():
            final = row["final"]
            print(f"  {seed}: worst-0.1 by 1000 updates "
                  f"{' '.join(f'{v:.1f}' for _, v in row['worst_0.1_by_step'])}; final mean "
                  f"{final['mean_return']:.2f}, worst-0.1 {final['worst_0.1_return']:.2f}, "
                  f"violation {final['violation_ratio']:.3f}")


if __name__ == "__main__":
    main()
