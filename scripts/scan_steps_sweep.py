"""Updates/s of the fused training chunk against K, the updates per compiled call.

The trainer calls one compiled `lax.scan` of K updates, then returns to the host to log. A
small K pays the call and transfer overhead often; a large K logs rarely and makes
evaluation and checkpoint boundaries coarse. Measured here on real task configurations:

    python scripts/scan_steps_sweep.py --json docs/results/scan_steps_sweep.json
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

from mqncqr import bench
from mqncqr.algos import get_algorithm
from mqncqr.io import write_json_atomic
from mqncqr.tasks import get_task
from mqncqr.train import make_train_chunk

SETUPS = {  # name: (algo, task or None for hopper-sized random data, config overrides)
    "pointmass-default": ("mqn-cqr", "pointmass", {"risk": "cvar:0.1"}),
    "pointmass-cql": ("cql", "pointmass", {}),
    "hopper-sac": ("cql", None, {"cql_penalty": False}),
}


def measure(setup: str, k: int, updates: int) -> float:
    name, task_name, overrides = SETUPS[setup]
    algo = get_algorithm(name)
    if task_name is None:
        config = dataclasses.replace(algo.default_config(), **overrides)
        data = bench.random_data(100_000)
        obs_dim, act_dim = bench.HOPPER["obs_dim"], bench.HOPPER["act_dim"]
    else:
        task = get_task(task_name)
        config = dataclasses.replace(task.configure(algo.default_config()), **overrides)
        dataset = task.make_dataset(task.default_size, 0)
        data = jax.device_put(dataset.as_batch())
        obs_dim, act_dim = dataset.obs_dim, dataset.act_dim
    state = algo.init(config, obs_dim, act_dim, jax.random.PRNGKey(0))
    chunk = make_train_chunk(algo, config, k)
    state, metrics = chunk(state, data, jax.random.PRNGKey(1))  # compile + warm-up
    jax.block_until_ready(metrics)
    calls = max(1, updates // k)
    start = time.perf_counter()
    for i in range(calls):
        state, metrics = chunk(state, data, jax.random.PRNGKey(2 + i))
        metrics = {key: float(v) for key, v in jax.device_get(metrics).items()}  # as the loop
    return calls * k / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    parser.add_argument("--ks", nargs="+", type=int, default=[1, 10, 50, 250, 1000])
    parser.add_argument("--updates", type=int, default=2000, help="timed updates per point")
    parser.add_argument("--json", help="write the results here (after every point)")
    args = parser.parse_args()
    rows = []
    for setup in args.setups:
        for k in args.ks:
            ups = measure(setup, k, args.updates)
            rows.append({"setup": setup, "k": k, "updates_per_s": ups})
            print(f"{setup:20s} K={k:5d} {ups:9.1f} updates/s", flush=True)
            if args.json:
                write_json_atomic(args.json, {"machine": bench.machine(), "rows": rows,
                                              "timed_updates": args.updates})


if __name__ == "__main__":
    main()
