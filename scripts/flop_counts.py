"""The two FLOP counts of one update for every row of `scripts/batch_devices_sweep.py`: XLA's
cost analysis of the lowered update (`cost.expected_update_flops`, as in `mqncqr bench`) and
the matmuls of its jaxpr traced on shapes alone (`cost.update_matmul_flops`, which
`--batch-devices auto` goes by because it leaves JAX's backend unstarted), with the time the
second takes.

    python scripts/flop_counts.py --json docs/results/flop_counts.json
"""

from __future__ import annotations

import argparse
import time

import jax
from batch_devices_sweep import ROWS, setup  # scripts/ is on sys.path when run as a script

from mqncqr import bench, cost
from mqncqr.io import write_json_atomic


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    rows = []
    for label, algo_name, task_name, overrides in ROWS:
        algo, config, state, data = setup(algo_name, task_name, overrides)
        size = config.batch_size
        head = jax.tree.map(lambda x: x[:size], data)  # noqa: B023 (used at once)
        start = time.perf_counter()
        matmuls = cost.update_matmul_flops(algo, config, data.obs.shape[1],
                                           data.actions.shape[1])
        seconds = time.perf_counter() - start
        xla = cost.expected_update_flops(algo, config, state, head)[1]
        rows.append({"label": label, "xla_gflop": xla / 1e9, "matmul_gflop": matmuls / 1e9,
                     "ratio": matmuls / xla, "matmul_count_s": seconds})
        print(f"{label}: XLA {xla / 1e9:.3f} GFLOP, matmuls {matmuls / 1e9:.3f} "
              f"({matmuls / xla:.2f}), counted in {seconds:.2f} s", flush=True)
    if args.json:
        write_json_atomic(args.json, {"rows": rows, "machine": bench.machine()})


if __name__ == "__main__":
    main()
