"""Copy a study's small outputs into the repository (checkpoints and TensorBoard logs stay).

From OUT (a `mqncqr compare` folder): results.json, results.md, study.json, the figures, and
for each run its config.json, summary.json, progress.csv and eval.csv, into DEST/cells/...,
so that a finished cell is committed at once and a fresh machine loses nothing.

    python scripts/export_study.py runs/stochastic_mujoco docs/results/stochastic_mujoco
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

RUN_FILES = ("config.json", "summary.json", "progress.csv", "eval.csv", "diverged.json")
STUDY_FILES = ("results.json", "results.md", "study.json")


def export(out: Path, dest: Path) -> list[Path]:
    written = []
    dest.mkdir(parents=True, exist_ok=True)
    for name in STUDY_FILES:
        if (out / name).is_file():
            shutil.copy2(out / name, dest / name)
            written.append(dest / name)
    for png in out.rglob("*.png"):
        if "runs" in png.relative_to(out).parts:
            continue  # a run's own plots: `mqncqr plot` makes them again
        target = dest / png.relative_to(out)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(png, target)
        written.append(target)
    for config in (out / "runs").rglob("config.json"):
        run = config.parent
        target = dest / "cells" / run.relative_to(out / "runs")
        target.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            if (run / name).is_file():
                shutil.copy2(run / name, target / name)
                written.append(target / name)
    return written


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path, help="the mqncqr compare --out folder")
    parser.add_argument("dest", type=Path, help="where in the repository")
    args = parser.parse_args()
    if not (args.out / "runs").is_dir():
        parser.error(f"{args.out} has no runs/ folder: not a `mqncqr compare --out` folder")
    print(f"{len(export(args.out, args.dest))} files copied to {args.dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
