"""How many updates `mqncqr ope` needs to carry a tail back through time (docs/ope.md).

On two-paths-L the path is chosen at the first step and its outcome paid L steps later, so
the start state's return distribution is known in closed form (`two_paths.true_cvar`) and
reaches the start only through L + 1 backups. For each (L, updates, seed): one fit on the
task's dataset (6,000 episodes, the dataset's seed = the fit's), then the estimated mean and
CVaRs of both paths' first actions against the truth. Writes OUT after every fit with the
settings and the commit (a rerun skips the fits OUT already has).

    python scripts/ope_two_paths.py --lengths 0 1 2 --steps 2000 4000 --seeds 0 1 \\
        --out docs/results/ope/two_paths.json
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from mqncqr import ope
from mqncqr.envs import two_paths
from mqncqr.io import read_json, write_json_atomic
from mqncqr.provenance import this_source
from mqncqr.tasks import get_task

# the closed-form tests' fit (tests/test_ope.py), updates aside
FIT = ope.OPEConfig(steps=2000, ensemble=2, hidden=32, embed_dim=16, lr=1e-3, batch_size=128,
                    target_update_rate=0.05, gamma=0.99)
RISKS = (("neutral", 1.0), ("cvar:0.25", 0.25), ("cvar:0.1", 0.1))
PATHS = ((1, -0.5), (2, 0.5))  # the first action of each path; later actions do nothing


def fit_once(length: int, steps: int, seed: int) -> dict:
    name = "two-paths" if length == 0 else f"two-paths-{length}"
    dataset = get_task(name).make_dataset(6000 * (length + 1), seed)
    config = dataclasses.replace(FIT, steps=steps)
    start_time = time.perf_counter()
    data = ope.evaluation_data(dataset, lambda obs: np.full((len(obs), 1), -0.5, np.float32))
    states, _ = ope.fit(config, data, seed=seed, progress=False)
    start = dataset.observations[ope.start_rows(dataset)][:1]
    paths = {}
    for path, action in PATHS:
        got = ope.estimate(config, states, start, np.full((1, 1), action, np.float32))
        paths[str(path)] = {risk: {"estimate": got[risk]["estimate"], "low": got[risk]["low"],
                                   "high": got[risk]["high"],
                                   "truth": two_paths.true_cvar(path, eta, config.gamma,
                                                                length)}
                            for risk, eta in RISKS}
    return {"length": length, "steps": steps, "seed": seed, "paths": paths,
            "seconds": round(time.perf_counter() - start_time, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, nargs="+", default=[2000, 4000])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    settings = dataclasses.asdict(FIT) | {"steps": None, "episodes": 6000}
    record = read_json(args.out) if args.out.is_file() else {"settings": settings, "fits": []}
    if record["settings"] != settings:
        raise SystemExit(f"{args.out} was made with other settings; use another --out")
    done = {(f["length"], f["steps"], f["seed"]) for f in record["fits"]}
    for length in args.lengths:
        for steps in args.steps:
            for seed in args.seeds:
                if (length, steps, seed) in done:
                    continue
                row = fit_once(length, steps, seed) | {"source": this_source()}
                record["fits"].append(row)
                write_json_atomic(args.out, record)
                risky = row["paths"]["2"]
                print(f"L={length} updates={steps} seed={seed}: risky mean "
                      f"{risky['neutral']['estimate']:.2f} ({risky['neutral']['truth']:.2f}), "
                      f"CVaR_0.25 {risky['cvar:0.25']['estimate']:.2f} "
                      f"({risky['cvar:0.25']['truth']:.2f}), CVaR_0.1 "
                      f"{risky['cvar:0.1']['estimate']:.2f} ({risky['cvar:0.1']['truth']:.2f})"
                      f" in {row['seconds']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
