"""How many threads XLA's CPU client starts, by CPU device count and PJRT_NPROC (Linux).

Each setting runs in a fresh process that compiles and runs one matmul, then counts its
threads by name (/proc/self/task/*/comm): `tf_XLAEigen` is the intra-op pool the devices'
ops share. The question behind it (docs/performance.md#what-the-threads-do): can a
program with N CPU devices be given fewer pool threads than N?

    python scripts/thread_pool_probe.py --json docs/results/thread_pool_probe.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from mqncqr import bench
from mqncqr.io import write_json_atomic

CHILD = """
import collections, json, os, sys
import jax
jax.config.update("jax_num_cpu_devices", int(sys.argv[1]))
import jax.numpy as jnp
x = jnp.ones((512, 512))
jax.jit(lambda a: a @ a)(x).block_until_ready()
tasks = os.listdir("/proc/self/task")
names = collections.Counter(open(f"/proc/self/task/{t}/comm").read().strip() for t in tasks)
print(json.dumps({"devices": len(jax.devices()), "threads": len(tasks),
                  "by_name": dict(names)}))
"""


def probe(devices: int, nproc: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PJRT_NPROC", "NPROC")}
    if nproc is not None:
        env["PJRT_NPROC"] = nproc
    done = subprocess.run([sys.executable, "-c", CHILD, str(devices)], env=env, check=True,
                          capture_output=True, text=True)
    row = json.loads(done.stdout.strip().splitlines()[-1])
    return {"cpu_devices": devices, "PJRT_NPROC": nproc,
            "eigen_pool_threads": row["by_name"].get("tf_XLAEigen", 0), **row}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--nproc", nargs="+", default=["unset", "1", "4", "16"],
                        help="PJRT_NPROC values ('unset': not in the environment)")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    rows = []
    for nproc in args.nproc:
        for devices in args.devices:
            row = probe(devices, None if nproc == "unset" else nproc)
            rows.append(row)
            print(f"PJRT_NPROC={nproc:>5}  devices={devices}  eigen pool "
                  f"{row['eigen_pool_threads']:>2} threads  (all threads {row['threads']})")
    if args.json:
        write_json_atomic(args.json, {"rows": rows, "usable_cores": len(os.sched_getaffinity(0)),
                                      "machine": bench.machine()})


if __name__ == "__main__":
    main()
