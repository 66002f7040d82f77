"""The critic's CVaR_0.1 at start states against a Monte Carlo CVaR_0.1 of the same policy.

For each run directory (a distributional critic: mqn-cqr, iqn-cqr, oraac): roll out the last
policy (deterministic) for `--episodes` episodes on the run's evaluation env, record each
start state s0 and the discounted return (the run's gamma) from it, and read the critic at
(s0, pi(s0)) with the risk estimate the actor uses (`risk.estimate_risk`, the minimum over
the twin critics, 256 fractions for the CVaR). Written to `--json` (one record per run, with
the commit); a reading far below the Monte Carlo value is a pessimistic tail, far above an
optimistic one.

    python scripts/critic_vs_monte_carlo.py RUN_DIR ... --json docs/results/....json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mqncqr.evaluate import worst_fraction_mean
from mqncqr.io import read_json, write_json_atomic
from mqncqr.provenance import commit as source_commit
from mqncqr.risk import RiskMeasure, estimate_risk
from mqncqr.tasks import get_task
from mqncqr.train import load_run


def discounted_rollouts(env, policy, episodes: int, seed: int, gamma: float, max_steps: int):
    """(start states [n, S], discounted returns [n]) of `episodes` lockstep episodes."""
    obs = env.reset(episodes, np.random.default_rng(seed))
    start = np.array(obs, np.float32)
    alive, returns, discount = np.ones(episodes, bool), np.zeros(episodes), 1.0
    for _ in range(max_steps):
        obs, reward, done, _ = env.step(policy(obs))
        returns += np.where(alive, discount * np.asarray(reward, np.float64), 0.0)
        discount *= gamma
        alive &= ~np.asarray(done, bool)
        if not alive.any():
            break
    return start, returns


def probe(run_dir: Path, episodes: int, eta: float, seed: int) -> dict:
    algo, config, run, state, loop = load_run(run_dir, "last")
    if algo.quantiles is None:
        raise ValueError(f"{run_dir}: {algo.name} has no distributional critic")
    recorded = read_json(run_dir / "config.json")["dataset"]
    task = get_task(run.dataset, run.env, run.stochastic, recorded)
    act = jax.jit(lambda obs: algo.act(config, state, obs))
    policy = lambda obs: np.asarray(act(jnp.asarray(obs, jnp.float32)))  # noqa: E731
    start, returns = discounted_rollouts(task.make_env(), policy, episodes, seed, config.gamma,
                                         task.max_steps)
    obs = jnp.asarray(start)
    action = act(obs)
    critic = config.critic_net
    params = state.critic_params
    key = jax.random.PRNGKey(seed)
    reading = {}
    for name, risk in (("cvar", RiskMeasure.parse(f"cvar:{eta}")),
                       ("mean", RiskMeasure.parse("neutral"))):
        values = estimate_risk(critic, params, obs, action, risk, key, 256,
                               getattr(config, "fraction_scheme", "iqn"))  # [E, n]
        reading[name] = float(jnp.mean(jnp.min(values, axis=0)))
    return {"run": str(run_dir), "algo": algo.name, "step": loop["step"], "seed": run.seed,
            "penalty": getattr(config, "penalty", None), "critic": getattr(config, "critic", None),
            "episodes": episodes, "gamma": config.gamma, "eta": eta,
            "critic_cvar": reading["cvar"], "monte_carlo_cvar": worst_fraction_mean(returns, eta),
            "critic_mean": reading["mean"], "monte_carlo_mean": float(returns.mean())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--eta", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    commit = source_commit()
    records = []
    for run_dir in args.runs:
        try:
            record = probe(run_dir, args.episodes, args.eta, args.seed)
        except ValueError as err:
            print(f"skipped: {err}", file=sys.stderr)
            continue
        records.append(record)
        print(f"{run_dir}: critic CVaR_{args.eta} {record['critic_cvar']:.1f} vs Monte Carlo "
              f"{record['monte_carlo_cvar']:.1f}; mean {record['critic_mean']:.1f} vs "
              f"{record['monte_carlo_mean']:.1f}", flush=True)
        if args.json:
            write_json_atomic(args.json, {"commit": commit, "episodes": args.episodes,
                                          "eta": args.eta, "seed": args.seed, "runs": records})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
