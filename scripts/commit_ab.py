"""A/B of the library's code: this working tree against a git revision, on a bench case.

The revision is checked out in a temporary git worktree; `scripts/bench_k_sweep.py` (this
tree's) then runs at one K in fresh processes whose `PYTHONPATH` puts one tree's `src` or
the other's first, in turn, `rounds` times each. Each process compiles its own program, so
this measures what a user of either version gets.

    python scripts/commit_ab.py --base HEAD --case mqn-cqr-cql-fast --rounds 3 \\
        --json docs/results/ab_commit_mqn_cqr_cql_fast.json
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile

from bench_k_sweep import alternate_processes  # scripts/ is on sys.path when run as a script

from mqncqr import bench
from mqncqr.io import write_json_atomic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", ROOT, *args], check=True, capture_output=True,
                          text=True).stdout.strip()


def run(base: str, case: str, k: int | None, calls: int, rounds: int) -> dict:
    k = k or bench.CASES[case].scan_steps
    commit = _git("rev-parse", base)
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no"))
    with tempfile.TemporaryDirectory() as folder:
        tree = os.path.join(folder, "base")
        _git("worktree", "add", "--detach", tree, commit)
        try:
            arms = {"working tree": {"env": {"PYTHONPATH": os.path.join(ROOT, "src")}},
                    f"base {commit[:7]}": {"env": {"PYTHONPATH": os.path.join(tree, "src")}}}
            result = alternate_processes(case, k, calls, rounds, arms)
        finally:
            _git("worktree", "remove", "--force", tree)
    return {"case": case, "k": k, "calls": calls, "rounds": rounds, "base": commit,
            "head": _git("rev-parse", "HEAD"), "working_tree_dirty": dirty, **result,
            "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="HEAD", help="git revision to compare against")
    parser.add_argument("--case", default="mqn-cqr-cql-fast", choices=list(bench.CASES))
    parser.add_argument("--k", type=int, help="updates per call (default: the case's)")
    parser.add_argument("--calls", type=int, default=4, help="timed calls per process")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", help="write the runs here")
    args = parser.parse_args()
    result = run(args.base, args.case, args.k, args.calls, args.rounds)
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
