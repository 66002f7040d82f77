"""When does splitting the minibatch across 2 CPU devices pay? Paired 1 against 2 devices
(`--batch-devices`) over updates of many sizes: every algorithm at hopper sizes, the built-in
tasks' own configurations, and the released MQN-CQR's `paper` update at smaller widths.

Each row gives XLA's GFLOP per update (`cost.expected_update_flops`) and the median call of
each device count, their calls alternated (`bench.paired_ms`), so that the rule
`train.auto_batch_devices` picks from can be read off one table. Results are written after
every row.

    python scripts/batch_devices_sweep.py --calls 6 --json docs/results/batch_devices_sweep.json
    python scripts/batch_devices_sweep.py --devices 2 4 --only ... --json ...
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

from mqncqr import bench, cost
from mqncqr.algos import get_algorithm
from mqncqr.io import write_json_atomic
from mqncqr.tasks import get_task
from mqncqr.train import batch_mesh, make_train_chunk, replicated, request_cpu_devices

SAC = (("cql_penalty", False), ("q_layers", 2))
PAPER = tuple(dict(bench.RELEASED_MQN, penalty="paper").items())
# (label, algorithm, built-in task whose configuration and sizes it takes or None for hopper
# sizes, config overrides)
ROWS = [
    ("bc hopper", "bc", None, ()),
    ("sac hopper", "cql", None, SAC),
    ("cql hopper", "cql", None, ()),
    ("oraac hopper", "oraac", None, ()),
    ("iqn-cqr hopper", "iqn-cqr", None, ()),
    ("mqn-cqr two-paths", "mqn-cqr", "two-paths", ()),
    ("mqn-cqr pointmass (the quick start)", "mqn-cqr", "pointmass", ()),
    ("mqn-cqr-paper hopper, hidden 64", "mqn-cqr", None, PAPER + (("hidden", 64),)),
    ("mqn-cqr-paper hopper, hidden 128", "mqn-cqr", None, PAPER + (("hidden", 128),)),
    ("mqn-cqr-paper hopper", "mqn-cqr", None, PAPER),
    ("mqn-cqr hopper (the defaults)", "mqn-cqr", None, ()),
]


def setup(algo_name: str, task_name: str | None, overrides: tuple):
    algo = get_algorithm(algo_name)
    config = algo.default_config()
    s, a = bench.HOPPER["obs_dim"], bench.HOPPER["act_dim"]
    if task_name is not None:
        task = get_task(task_name, None, None)
        config = task.configure(config)
        sample = task.make_dataset(64, 0)
        s, a = sample.obs_dim, sample.act_dim
    config = dataclasses.replace(config, **dict(overrides))
    state = algo.init(config, s, a, jax.random.PRNGKey(0))
    return algo, config, state, bench.random_data(100_000, s, a)


def measure(label, algo_name, task_name, overrides, calls: int, seconds_per_call: float,
            devices: tuple = (1, 2)):
    algo, config, state, data = setup(algo_name, task_name, overrides)
    head = jax.tree.map(lambda x: x[: config.batch_size], data)
    _, flops = cost.expected_update_flops(algo, config, state, head)
    # about `seconds_per_call` per call at 100 GFLOP/s, at least 4 updates and at most 200
    steps = int(min(200, max(4, round(seconds_per_call * 100e9 / (flops or 1e9)))))
    programs, key = {}, jax.random.PRNGKey(1)
    for count in devices:
        mesh = batch_mesh(count, config.batch_size)
        args = (*replicated((state, data), mesh), key)
        chunk = make_train_chunk(algo, config, steps, None, mesh)
        programs[str(count)] = (chunk.lower(*args).compile(), args)
    timings = bench.paired_ms(programs, calls)
    ups = {d: steps / t["median_ms"] * 1e3 for d, t in timings.items()}
    first = str(devices[0])
    row = {"label": label, "algo": algo.name, "task": task_name or "hopper sizes",
           "gflop_per_update": None if flops is None else flops / 1e9, "scan_steps": steps,
           "updates_per_s": ups, "gain_over": first,
           "gains": {d: u / ups[first] - 1 for d, u in ups.items()}, "timings": timings,
           "config": dataclasses.asdict(config)}
    if "1" in ups and "2" in ups:  # the first run's fields
        row.update(updates_per_s_1_device=ups["1"], updates_per_s_2_devices=ups["2"],
                   gain=ups["2"] / ups["1"] - 1)
    print(f"{label}: {row['gflop_per_update']:.3g} GFLOP per update, " + ", ".join(
        f"{d} devices {u:.4g} updates/s ({row['gains'][d]:+.0%})" for d, u in ups.items()),
        flush=True)
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=6, help="timed calls per device count")
    parser.add_argument("--seconds-per-call", type=float, default=1.5)
    parser.add_argument("--only", nargs="*", help="labels of the rows to run (default: all)")
    parser.add_argument("--devices", nargs="+", type=int, default=[1, 2],
                        help="device counts to compare, the first the reference")
    parser.add_argument("--json", help="write the rows here, after every row")
    args = parser.parse_args()
    request_cpu_devices(max(args.devices))  # before JAX's first computation
    result = {"calls": args.calls, "devices": args.devices, "machine": bench.machine(),
              "rows": []}
    for label, algo_name, task_name, overrides in ROWS:
        if args.only and label not in args.only:
            continue
        start = time.perf_counter()
        row = measure(label, algo_name, task_name, overrides, args.calls,
                      args.seconds_per_call, tuple(args.devices))
        row["wall_s"] = time.perf_counter() - start
        result["rows"].append(row)
        if args.json:
            write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
