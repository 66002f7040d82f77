"""Whether this working tree's update is the very program of a git revision's, per bench case.

A refactor that keeps the computation should lower each `mqncqr bench` case's update to the
same StableHLO text: then it runs at the same speed by construction, which no timing on a
shared machine can show as well (scripts/commit_ab.py times the two). The revision is checked
out in a temporary git worktree; each tree lowers each case's update (at the case's sizes) in
a fresh process whose `PYTHONPATH` puts its `src` first, and the texts are compared.

    python scripts/commit_programs.py --base 8ced74c --cases mqn-cqr-cql mqn-cqr-cql-fast \\
        mqn-cqr-paper sac --json docs/results/programs_execution_seam.json
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

from mqncqr import bench
from mqncqr.io import write_json_atomic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# lowers one case's update (`bench.setup`: the bench's own config, state and data) and prints
# the sha256 of its text and the text's length
LOWER = """
import hashlib, sys, jax
from mqncqr import bench
case = bench.CASES[sys.argv[1]]
algo, config, state, data = bench.setup(case, data_size=1024)
if case.seeds > 1:
    state = jax.tree.map(lambda x: x[0], state)  # one seed's update
batch = jax.tree.map(lambda x: x[:config.batch_size], data)
update = jax.jit(lambda s, b, k: algo.update(config, s, b, k))
text = update.lower(state, batch, jax.random.PRNGKey(1)).as_text()
print(hashlib.sha256(text.encode()).hexdigest(), len(text))
"""


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", ROOT, *args], check=True, capture_output=True,
                          text=True).stdout.strip()


def lowered(src: str, case: str) -> dict:
    env = dict(os.environ, PYTHONPATH=src, JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", LOWER, case], env=env, capture_output=True,
                          text=True, check=False)
    if done.returncode:
        return {"error": done.stderr.strip().splitlines()[-1]}
    digest, length = done.stdout.split()[-2:]
    return {"sha256": digest, "chars": int(length)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="HEAD", help="git revision to compare against")
    parser.add_argument("--cases", nargs="+", default=list(bench.HEADLINE_CASES),
                        choices=list(bench.CASES))
    parser.add_argument("--json", help="write the comparison here")
    args = parser.parse_args()
    commit = _git("rev-parse", args.base)
    rows = {}
    with tempfile.TemporaryDirectory() as folder:
        tree = os.path.join(folder, "base")
        _git("worktree", "add", "--detach", tree, commit)
        try:
            for case in args.cases:
                ours = lowered(os.path.join(ROOT, "src"), case)
                theirs = lowered(os.path.join(tree, "src"), case)
                rows[case] = {"working tree": ours, f"base {commit[:7]}": theirs,
                              "identical": "sha256" in ours and ours == theirs}
                print(f"{case}: {'identical' if rows[case]['identical'] else 'DIFFERENT'}",
                      flush=True)
        finally:
            _git("worktree", "remove", "--force", tree)
    result = {"base": commit, "head": _git("rev-parse", "HEAD"),
              "working_tree_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
              "cases": rows, "machine": bench.machine()}
    if args.json:
        write_json_atomic(args.json, result)
    return 0 if all(row["identical"] for row in rows.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
