"""Speed of `mqncqr collect` on this machine: environment steps/s (random phase, training
phase, rollouts), SAC updates/s, and the projected wall time of 1M-transition datasets.

    python scripts/sac_speed.py --env Hopper-v5 --json docs/results/sac_speed_hopper.json
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import jax

from mqncqr import bench
from mqncqr.algos import cql
from mqncqr.collect.pipeline import rollouts
from mqncqr.collect.sac import SACConfig, _update_block, make_env, policy_functions, train_sac
from mqncqr.io import write_json_atomic


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--start-steps", type=int, default=5000)
    parser.add_argument("--train-steps", type=int, default=15000)
    parser.add_argument("--rollout-steps", type=int, default=5000)
    parser.add_argument("--json")
    args = parser.parse_args()
    config = SACConfig(env_id=args.env, train_steps=args.train_steps,
                       start_steps=args.start_steps, eval_every=10**9, checkpoint_every=10**9,
                       eval_episodes=1)
    env = make_env(args.env)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    # updates alone: one compiled block of 50 updates on a full buffer
    update_config = config.update_config
    state = cql.init(update_config, obs_dim, act_dim, jax.random.PRNGKey(0))
    data = bench.random_data(100_000, obs_dim, act_dim)
    block = _update_block(update_config, config.update_block)
    state, m = block(state, data, 100_000, jax.random.PRNGKey(1))
    jax.block_until_ready(m)
    start = time.perf_counter()
    for i in range(20):
        state, m = block(state, data, 100_000, jax.random.PRNGKey(2 + i))
    jax.block_until_ready(m)
    updates_per_s = 20 * config.update_block / (time.perf_counter() - start)
    # the whole loop: random phase (no updates), then 1 update per env step
    with tempfile.TemporaryDirectory() as work:
        random_only = dataclasses.replace(config, train_steps=args.start_steps + 1)
        t0 = time.perf_counter()
        train_sac(random_only, f"{work}/a", progress=False)
        random_phase = args.start_steps / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        record = train_sac(config, f"{work}/b", progress=False)
        total = time.perf_counter() - t0
    # training-phase rate: total time minus the random phase at its measured rate
    train_phase = (args.train_steps - args.start_steps) / max(
        total - args.start_steps / random_phase, 1e-9)
    _, sample, _ = policy_functions(act_dim, config.hidden)
    params = state.actor_params
    t0 = time.perf_counter()
    rollouts(args.env, sample, params, args.rollout_steps, 0, progress=False)
    rollout_rate = args.rollout_steps / (time.perf_counter() - t0)
    million = 1_000_000
    sac_hours = (config.start_steps / random_phase + (million - config.start_steps)
                 / train_phase) / 3600
    result = {
        "env": args.env, "machine": bench.machine(), "config": dataclasses.asdict(config),
        "sac_updates_per_s_alone": updates_per_s,
        "env_steps_per_s_random_phase": random_phase,
        "env_steps_per_s_training_phase": train_phase,
        "rollout_env_steps_per_s": rollout_rate,
        "updates_done": record["updates"],
        "projection_hours": {
            "sac_1M_steps (needed by medium, medium-replay, expert)": sac_hours,
            "rollouts_1M": million / rollout_rate / 3600,
            "medium_1M": sac_hours + million / rollout_rate / 3600,
            "expert_1M_after_medium": million / rollout_rate / 3600,
        },
    }
    for key, value in result.items():
        if key not in ("machine", "config"):
            print(f"{key}: {value}")
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
