"""Two-paths probes behind the task's defaults: penalty, read resolution, multi-step.

Each case trains MQN-CQR with the Two-paths task defaults plus the listed overrides and
reports the learned quantiles at the start state against the closed form, CVaR_0.1 read at
several resolutions, the policy's action and its evaluation. Results are rewritten after
every case (atomically), so a partial run leaves something.

    python scripts/two_paths_probe.py [--seed 0] [--out docs/results/two_paths_probe]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mqncqr.algos import get_algorithm
from mqncqr.envs.two_paths import true_cvar, true_quantile
from mqncqr.fractions import fixed_fractions
from mqncqr.io import write_bytes_atomic, write_json_atomic
from mqncqr.risk import RiskMeasure, estimate_risk
from mqncqr.tasks import get_task
from mqncqr.train import RunArgs, train

CASES = [
    # name, dataset, risk, config overrides, steps
    ("default-neutral", "two-paths", "neutral", {}, 3000),
    ("default-cvar", "two-paths", "cvar:0.1", {}, 3000),
    ("cql-w1-cvar", "two-paths", "cvar:0.1", {"penalty": "cql"}, 3000),
    ("risk-K16-neutral", "two-paths", "neutral", {"n_risk_quantiles": 16}, 3000),
    ("two-paths-3-cvar", "two-paths-3", "cvar:0.1", {}, 4000),
]


def cvar_reads(config, state, obs, act) -> dict:
    """CVaR_0.1 of the first critic read through grids of several sizes and a dense set."""
    reads = {}
    for grid in (4, 8, 32, 128):
        critic = dataclasses.replace(config.critic_net, grid_size=grid)
        value = estimate_risk(critic, state.critic_params, obs, act, RiskMeasure("cvar", 0.1),
                              jax.random.PRNGKey(0), config.n_risk_quantiles)
        reads[f"grid{grid}"] = float(np.mean(value[0]))
    dense = fixed_fractions(obs.shape[0], 2000)
    z = config.critic_net.quantiles(state.critic_params, obs, act, dense)[0]
    reads["dense2000"] = float(np.mean(jnp.where(dense.tau < 0.1, z, 0).sum(-1) / 200))
    return reads


def run_case(name, dataset, risk, overrides, steps, seed) -> dict:
    algo, task = get_algorithm("mqn-cqr"), get_task(dataset)
    config = dataclasses.replace(task.configure(algo.default_config()), risk=risk, **overrides)
    run = RunArgs(**dict(task.run_overrides, dataset=dataset, steps=steps, seed=seed,
                         progress=False, eval_every=0))
    out = Path(tempfile.mkdtemp()) / "run"
    state, summary = train(algo, config, run, task.make_dataset(10_000, 0), task, out)
    length = 0 if dataset == "two-paths" else int(dataset.rsplit("-", 1)[1])
    obs = jnp.tile(jnp.asarray([[1.0, 0.0, 0.0, 0.0]]), (64, 1))
    fixed = fixed_fractions(64, 32)
    row = {"case": name, "dataset": dataset, "risk": risk, "overrides": overrides,
           "steps": steps, "seed": seed, "train_time_s": summary["train_time_s"],
           "action": float(algo.act(config, state, obs[:1])[0, 0]), "final": summary["final"]}
    progress = np.genfromtxt(out / "progress.csv", delimiter=",", names=True)
    row["z_low_first_last"] = [float(progress["z_low"][0]), float(progress["z_low"][-1])]
    for path, action in ((2, 0.5), (1, -0.5)):
        act = jnp.full((64, 1), action)
        z = np.asarray(algo.quantiles(config, state, obs, act, fixed))[:, 0]  # [2, 32]
        truth = true_quantile(path, np.asarray(fixed.tau[0]), config.gamma, length)
        neutral = {}
        for k in (16, 32, 256):
            value = estimate_risk(config.critic_net, state.critic_params, obs, act,
                                  RiskMeasure("neutral"), jax.random.PRNGKey(1), k)
            neutral[f"K{k}"] = float(np.mean(np.min(value, axis=0)))
        row[f"path{path}"] = {
            "mae": np.abs(z - truth[None]).mean(axis=1).tolist(),
            "true_cvar": true_cvar(path, 0.1, config.gamma, length),
            "cvar_reads": cvar_reads(config, state, obs, act),
            "true_mean": float(truth.mean()), "neutral_value": neutral,
        }
    return row


def render(rows, command) -> str:
    lines = [f"# Two-paths probes\n\nCommand: `{command}`\n",
             "Task defaults of `mqncqr.tasks` (hidden 64, N = N' = K = 32, batch 256, "
             "no penalty) plus each case's overrides; dataset seed 0, 10,000 transitions. "
             "Risky path read at a = +0.5, safe at a = -0.5; MAE over 32 fixed fractions "
             "for both critics; CVaR_0.1 of critic 0 read through grids of 4-128 cells and "
             "a dense set of 2000 fixed fractions; neutral value = min over critics with K "
             "fractions.\n",
             "| case | overrides | action | eval mean / worst-0.1 | Z_low first -> last | "
             "MAE risky | CVaR risky (true) grid8 / grid128 / dense | neutral risky K16 / "
             "K32 / K256 (true) | neutral safe K32 | train s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p2, p1 = r["path2"], r["path1"]
        c = p2["cvar_reads"]
        n2 = p2["neutral_value"]
        lines.append(
            f"| {r['case']} | {r['overrides'] or '-'} | {r['action']:+.2f} | "
            f"{r['final']['mean_return']:.2f} / {r['final']['worst_0.1_return']:.2f} | "
            f"{r['z_low_first_last'][0]:.1f} -> {r['z_low_first_last'][1]:.1f} | "
            f"{max(p2['mae']):.2f} | {c['grid8']:.1f} / {c['grid128']:.1f} / "
            f"{c['dense2000']:.1f} ({p2['true_cvar']:.1f}) | {n2['K16']:.2f} / {n2['K32']:.2f}"
            f" / {n2['K256']:.2f} ({p2['true_mean']:.2f}) | "
            f"{p1['neutral_value']['K32']:.2f} | {r['train_time_s']:.0f} |")
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cases", nargs="*", default=[c[0] for c in CASES])
    parser.add_argument("--out", default="docs/results/two_paths_probe")
    args = parser.parse_args()
    command = "python scripts/two_paths_probe.py" + (f" --seed {args.seed}" if args.seed else "")
    rows = []
    start = time.time()
    for name, dataset, risk, overrides, steps in CASES:
        if name not in args.cases:
            continue
        rows.append(run_case(name, dataset, risk, overrides, steps, args.seed))
        print(render(rows[-1:], command).splitlines()[-1], flush=True)
        write_json_atomic(args.out + ".json", {"command": command, "rows": rows,
                                               "elapsed_s": time.time() - start})
        write_bytes_atomic(args.out + ".md", render(rows, command).encode())


if __name__ == "__main__":
    main()
