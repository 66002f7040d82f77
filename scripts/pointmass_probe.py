"""Probe MQN-CQR on Risky PointMass: cvar:0.1 vs neutral on the same data and seed.

For each variant (a JSON dict of config/run overrides) and each risk it trains with the
trainer used by `mqncqr train`, then measures on 100 evaluation episodes (the final eval)
and compares the critic's reading at the start state with a Monte Carlo estimate of the
learned policy's discounted return (mean and CVaR_0.1, from 2000 rollouts).
Appends one JSON line per run to --out.

    python scripts/pointmass_probe.py --out docs/results/pointmass_probe.jsonl \
        --variant '{"name": "default"}' --variant '{"name": "w5", "min_z_weight": 5}'
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from mqncqr.algos import get_algorithm
from mqncqr.evaluate import worst_fraction_mean
from mqncqr.fractions import fixed_fractions
from mqncqr.risk import RiskMeasure, full_set_weights
from mqncqr.tasks import get_task
from mqncqr.train import RunArgs, train


def discounted_rollouts(env, policy, episodes, seed, max_steps, gamma):
    rng = np.random.default_rng(seed)
    obs = env.reset(episodes, rng)
    start = obs.copy()
    alive = np.ones(episodes, bool)
    ret, disc, risky = np.zeros(episodes), np.ones(episodes), np.zeros(episodes)
    undiscounted = np.zeros(episodes)
    for _ in range(max_steps):
        obs, reward, done, info = env.step(policy(obs))
        ret += np.where(alive, disc * reward, 0.0)
        undiscounted += np.where(alive, reward, 0.0)
        risky += np.where(alive, info["risky"], 0)
        disc *= gamma
        alive &= ~done
        if not alive.any():
            break
    return start, ret, undiscounted, risky


def probe(variant: dict, risk: str, seed: int, steps: int | None, keep: str | None = None) -> dict:
    variant = dict(variant)
    name = variant.pop("name", "variant")
    task = get_task("pointmass")
    algo = get_algorithm(variant.pop("algo", "mqn-cqr"))
    run_fields = {f.name for f in dataclasses.fields(RunArgs)}
    run_kw = {k: variant.pop(k) for k in list(variant) if k in run_fields}
    config = dataclasses.replace(task.configure(algo.default_config()), risk=risk, **variant)
    run = RunArgs(**{**dict(task.run_overrides), "dataset": "pointmass", "seed": seed,
                     "progress": False, **({"steps": steps} if steps else {}), **run_kw})
    dataset = task.make_dataset(run.dataset_size or task.default_size, run.dataset_seed)
    with tempfile.TemporaryDirectory() as tmp:
        out = f"{keep}/{name}-{risk.replace(':', '')}-seed{seed}" if keep else f"{tmp}/run"
        start = time.perf_counter()
        state, summary = train(algo, config, run, dataset, task, out)
        wall = time.perf_counter() - start
        evals = [dict(r) for r in _read_csv(f"{out}/eval.csv")]
        progress = _read_csv(f"{out}/progress.csv")
    policy_fn = jax.jit(lambda obs: algo.act(config, state, obs))
    policy = lambda obs: np.asarray(policy_fn(jnp.asarray(obs, jnp.float32)))  # noqa: E731
    env = task.make_env()
    s0, disc, undisc, risky = discounted_rollouts(env, policy, 2000, 123, task.max_steps,
                                                  config.gamma)
    # critic at the rollouts' start states and the policy's first action, 32 fixed fractions
    obs0 = jnp.asarray(s0[:256], jnp.float32)
    fr = fixed_fractions(obs0.shape[0], 32)
    z = algo.quantiles(config, state, obs0, policy_fn(obs0), fr)  # [E, B, 32]
    z = np.asarray(jnp.min(z, axis=0))
    cvar_w = np.asarray(full_set_weights(RiskMeasure.parse("cvar:0.1"), fr, False))
    # the decision at the disk's edge: straight in, or down / left round it
    edge = jnp.asarray([[0.8, 0.8, 0.1, 0.1]] * 3, jnp.float32)
    moves = jnp.asarray([[-1.0, -1.0], [0.0, -1.0], [-1.0, 0.0]], jnp.float32)
    fr3 = fixed_fractions(3, 32)
    z_edge = np.asarray(jnp.min(algo.quantiles(config, state, edge, moves, fr3), axis=0))
    cvar3 = np.asarray(full_set_weights(RiskMeasure.parse("cvar:0.1"), fr3, False))
    edge_reading = {name: {"mean": float(z_edge[i].mean()),
                           "cvar0.1": float((z_edge[i] * cvar3[i]).sum())}
                    for i, name in enumerate(("straight", "down", "left"))}
    edge_reading["policy_action"] = np.asarray(policy_fn(edge[:1]))[0].tolist()
    final = summary["final"]
    return {
        "name": name, "risk": risk, "seed": seed, "steps": run.steps, "wall_s": wall,
        "updates_per_s": summary["updates_per_s"], "overrides": variant, "run": run_kw,
        "final": {k: final[k] for k in ("mean_return", "worst_0.1_return", "violation_ratio")},
        "evals": [{k: float(e[k]) for k in ("step", "mean_return", "worst_0.1_return")}
                  for e in evals],
        "mc": {"mean": float(disc.mean()), "cvar0.1": worst_fraction_mean(disc, 0.1),
               "undiscounted_mean": float(undisc.mean()),
               "undiscounted_worst0.1": worst_fraction_mean(undisc, 0.1),
               "risky_steps": float(risky.mean())},
        "critic": {"mean": float(z.mean()), "cvar0.1": float((z * cvar_w).sum(-1).mean())},
        "edge": edge_reading,
        "last_progress": {k: float(v) for k, v in progress[-1].items() if v != ""},
    }


def _read_csv(path):
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", required=True)
    parser.add_argument("--variant", action="append", default=[])
    parser.add_argument("--risks", nargs="*", default=["cvar:0.1", "neutral"])
    parser.add_argument("--seeds", nargs="*", type=int, default=[0])
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--keep", default=None, help="keep the run directories under here")
    args = parser.parse_args()
    for text in args.variant or ['{"name": "default"}']:
        for seed in args.seeds:
            for risk in args.risks:
                row = probe(json.loads(text), risk, seed, args.steps, args.keep)
                print(json.dumps(row), flush=True)
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
