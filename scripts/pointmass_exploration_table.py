"""Summarise pointmass_probe.py JSON lines into one markdown table.

    python scripts/pointmass_exploration_table.py docs/results/pointmass_exploration/*.jsonl
"""

import json
import sys
from pathlib import Path


def main():
    print("| file | variant | overrides | risk | seed | steps | mean | worst-0.1 | violation |"
          " critic CVaR0.1 at start | MC CVaR0.1 (discounted) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in sys.argv[1:]:
        for line in Path(name).read_text().splitlines():
            r = json.loads(line)
            f = r["final"]
            over = ", ".join(f"{k}={v}" for k, v in r["overrides"].items())
            print(f"| {Path(name).stem} | {r['name']} | {over} | {r['risk']} | {r['seed']} | "
                  f"{r['steps']} | {f['mean_return']:.2f} | {f['worst_0.1_return']:.2f} | "
                  f"{f['violation_ratio']:.2f} | {r['critic']['cvar0.1']:.2f} | "
                  f"{r['mc']['cvar0.1']:.2f} |")


if __name__ == "__main__":
    main()
