"""Make the stochastic-MuJoCo study's datasets (docs/stochastic_mujoco.md), reproducibly.

For each (env, level) of the study, in order: `mqncqr collect` with a fixed seed (one SAC run
per env, shared by its levels and resumed if interrupted), then `mqncqr relabel --variant
official` with a fixed seed. Files go to the project's data folder outside the repository
(`$MQNCQR_DATA_DIR`, default `~/.mqncqr/datasets`, where `mqncqr datasets` lists them); they
are never committed. After each
file the manifest (`--manifest`, committed) gains its size, sha256, how long it took, and the
behaviour policy's return on the plain and the risky task, read from the file's own complete
episodes (the data's stochastic actions, as D4RL's behaviour returns are).

Rerun the same command to resume: finished files are checked against the manifest's sha256
and skipped, an interrupted SAC run continues exactly where its last checkpoint left it.

    python scripts/make_datasets.py                      # every level, in the study's order
    python scripts/make_datasets.py --only hopper-medium # one
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

from mqncqr.collect.pipeline import collect
from mqncqr.collect.sac import SACConfig
from mqncqr.data.formats import (
    check_arrays,
    episode_returns,
    project_root,
    read_hdf5_arrays,
    save_hdf5,
)
from mqncqr.data.relabel import relabel
from mqncqr.envs.stochastic import ENV_IDS
from mqncqr.evaluate import normalize, worst_fraction_mean
from mqncqr.io import write_json_atomic
from mqncqr.provenance import commit as source_commit
from mqncqr.tasks import D4RL_REFERENCE

# (task, level) in the study's order: the three medium files first, then hopper's others.
LEVELS = (("hopper", "medium"), ("halfcheetah", "medium"), ("walker2d", "medium"),
          ("hopper", "medium-replay"), ("hopper", "expert"))
SEED = 0  # SAC's networks, episodes and minibatches
RELABEL_SEED = 0  # the penalty draws
SIZE = 1_000_000  # transitions per level, as D4RL's
SAC_STEPS = 300_000  # environment steps of SAC per env (docs/stochastic_mujoco.md, "Data")


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def behaviour(path: Path, env_id: str) -> dict:
    """Return statistics of the file's complete episodes (normalized with D4RL's references)."""
    arrays, _ = read_hdf5_arrays(path)
    returns = episode_returns(arrays)
    reference = D4RL_REFERENCE.get(env_id)
    mean, worst = float(returns.mean()), worst_fraction_mean(returns, 0.1)
    return {"episodes": int(len(returns)), "mean_return": mean, "worst_0.1_return": worst,
            "normalized_mean": normalize(mean, reference),
            "normalized_worst_0.1": normalize(worst, reference)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default=str(project_root()))
    parser.add_argument("--manifest", default=str(
        Path(__file__).parents[1] / "docs" / "results" / "stochastic_mujoco" / "datasets.json"))
    parser.add_argument("--only", nargs="*", help="TASK-LEVEL names, e.g. hopper-medium")
    parser.add_argument("--sac-steps", type=int, default=SAC_STEPS)
    parser.add_argument("--size", type=int, default=SIZE)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    data, manifest_path = Path(args.data), Path(args.manifest)
    data.mkdir(parents=True, exist_ok=True)
    manifest_path.parent.mkdir(parents=True, exist_ok=True)
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest.setdefault("files", {})
    wanted = [(t, lv) for t, lv in LEVELS if not args.only or f"{t}-{lv}" in args.only]
    if args.only and len(wanted) != len(args.only):
        known = ", ".join(f"{t}-{lv}" for t, lv in LEVELS)
        print(f"--only: unknown name among {args.only}; choose from {known}", file=sys.stderr)
        return 2
    for task, level in wanted:
        env_id = ENV_IDS[task]
        config = SACConfig(env_id=env_id, seed=SEED, train_steps=args.sac_steps,
                           start_steps=min(SACConfig.start_steps, args.sac_steps // 2))
        plain = data / f"{task}_{level}-v5.hdf5"
        risky = data / f"{task}_{level}-v5-official.hdf5"
        for path, make in ((plain, "collect"), (risky, "relabel")):
            record = manifest["files"].get(path.name)
            if path.exists() and record and record["sha256"] == sha256(path):
                print(f"{path}: done ({record['sha256'][:12]})")
                continue
            if path.exists():
                print(f"{path} exists but is not in the manifest (or differs from it); move it "
                      "away to remake it", file=sys.stderr)
                return 2
            start = time.perf_counter()
            if make == "collect":
                meta = collect(env_id, level, args.size, path, config,
                               work=data / f".sac-{env_id}-seed{SEED}-steps{args.sac_steps}",
                               progress=not args.no_progress)
                how = {"command": f"mqncqr collect --env {env_id} --level {level} --size "
                                  f"{args.size} --seed {SEED} --sac-steps {args.sac_steps}",
                       "sac": dataclasses.asdict(config),
                       **{k: meta.get(k) for k in ("expert_step", "expert_eval_return",
                                                   "medium_step", "medium_eval_return",
                                                   "sac_evals")}}
            else:
                arrays, metadata = read_hdf5_arrays(plain)
                check_arrays(arrays, str(plain))
                result = relabel(arrays, task, "official", RELABEL_SEED, source=str(plain),
                                 metadata=metadata)
                save_hdf5(path, result.data, dict(metadata, env_id=env_id,
                                                  stochastic=result.metadata,
                                                  relabelled_from=plain.name))
                how = {"command": f"mqncqr relabel {plain.name} --task {task} --variant "
                                  f"official --seed {RELABEL_SEED}",
                       "risky_rows": result.metadata["risky_rows"],
                       "penalized_rows": result.metadata["penalized_rows"]}
            manifest["files"][path.name] = {
                "task": task, "level": level, "env_id": env_id,
                "stochastic": "official" if make == "relabel" else "none",
                "bytes": path.stat().st_size, "sha256": sha256(path),
                "seconds": round(time.perf_counter() - start, 1), "commit": source_commit(),
                "behaviour": behaviour(path, env_id), **how}
            write_json_atomic(manifest_path, manifest)
            print(f"{path}: {json.dumps(manifest['files'][path.name]['behaviour'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
