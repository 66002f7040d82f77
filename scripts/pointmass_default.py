"""The front door, measured: `mqncqr train` (cvar:0.1) against `--risk neutral`, same data
and seed, each as a fresh process timed from start to exit.

    python scripts/pointmass_default.py --seeds 0 1 2 --out docs/results/pointmass_default

Writes OUT.json (every run's summary, wall time and command) and OUT.md (a table), and keeps
the run directories under OUT_runs/ (their trajectories.png is the picture of each policy).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path


def run(args: list[str], out: Path) -> dict:
    cmd = [sys.executable, "-m", "mqncqr", "train", *args, "--no-progress", "--out", str(out)]
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    summary = json.loads((out / "summary.json").read_text())
    return {"command": "mqncqr train " + " ".join(args), "wall_s": wall, "summary": summary}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", nargs="*", type=int, default=[0])
    parser.add_argument("--out", default="docs/results/pointmass_default")
    args = parser.parse_args()
    out = Path(args.out)
    runs_dir = out.parent / f"{out.name}_runs"
    rows = []
    for seed in args.seeds:
        for risk in ("cvar:0.1", "neutral"):
            flags = ([] if risk == "cvar:0.1" else ["--risk", "neutral"]) + (
                ["--seed", str(seed)] if seed else [])
            row = run(flags, runs_dir / f"{risk.replace(':', '')}-seed{seed}")
            row.update(seed=seed, risk=risk)
            rows.append(row)
            final = row["summary"]["final"]
            print(f"seed {seed} {risk:9s} mean {final['mean_return']:7.2f} worst-0.1 "
                  f"{final['worst_0.1_return']:7.2f} violation {final['violation_ratio']:.3f} "
                  f"wall {row['wall_s']:.0f} s", flush=True)
    record = {"machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
              "runs": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    lines = ["| seed | risk | mean return | worst-0.1 | violation ratio | wall time (s) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        f = r["summary"]["final"]
        lines.append(f"| {r['seed']} | {r['risk']} | {f['mean_return']:.2f} | "
                     f"{f['worst_0.1_return']:.2f} | {f['violation_ratio']:.3f} | "
                     f"{r['wall_s']:.0f} |")
    wins = sum(
        a["summary"]["final"]["worst_0.1_return"] > b["summary"]["final"]["worst_0.1_return"]
        for a, b in zip(rows[::2], rows[1::2], strict=True))
    lines += ["", f"cvar:0.1 beats neutral on worst-0.1 in {wins} of {len(rows) // 2} seeds.",
              "", f"Produced by `python scripts/pointmass_default.py --seeds "
              f"{' '.join(map(str, args.seeds))} --out {args.out}`."]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
