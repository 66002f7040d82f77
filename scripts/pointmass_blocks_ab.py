"""Do the critic's blocks of the batch pay on the quick start's PointMass sizes?

`mqncqr train` with no arguments trains MQN-CQR on the built-in PointMass (hidden 64,
batch 128, N = 16: `tasks.POINTMASS_CONFIG`). This compiles its block of K = 250 updates
with `critic_batch_blocks` 1 and 8 and times them in alternation (`bench.paired_ms`), on
random data of PointMass's shapes. `--whole-pass-rule off` patches `BLOCK_MIN_ELEMENTS` to
1, so the 8 requested blocks are cut as without that rule (4 blocks of 512 rows).

    python scripts/pointmass_blocks_ab.py --json docs/results/ab_critic_blocks_pointmass.json
"""

from __future__ import annotations

import argparse
import dataclasses

import jax

from mqncqr import bench, networks
from mqncqr.algos import get_algorithm
from mqncqr.io import write_json_atomic
from mqncqr.tasks import get_task
from mqncqr.train import make_train_chunk

OBS_DIM, ACT_DIM, SCAN_STEPS = 4, 2, 250


def run(calls: int, rule: bool) -> dict:
    if not rule:
        networks.BLOCK_MIN_ELEMENTS = 1
    algo = get_algorithm("mqn-cqr")
    base = get_task("pointmass").configure(algo.default_config())
    data = bench.random_data(20_000, OBS_DIM, ACT_DIM)
    programs, blocks = {}, {}
    for most in (1, 8):
        config = dataclasses.replace(base, critic_batch_blocks=most)
        blocks[str(most)] = networks.block_count(
            config.batch_size, config.n_quantiles, most,
            width=config.hidden if rule else None)
        state = algo.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
        args = (state, data, jax.random.PRNGKey(1))
        chunk = make_train_chunk(algo, config, SCAN_STEPS, None)
        programs[str(most)] = (chunk.lower(*args).compile(), args)
    timings = bench.paired_ms(programs, calls)
    for most, timing in timings.items():
        timing["updates_per_s"] = SCAN_STEPS / timing["median_ms"] * 1e3
        timing["blocks"] = blocks[most]
        print(f"critic_batch_blocks={most} ({blocks[most]} blocks): "
              f"{timing['updates_per_s']:.1f} updates/s (median of {calls} calls)", flush=True)
    return {"config": dataclasses.asdict(base), "scan_steps": SCAN_STEPS, "calls": calls,
            "whole_pass_rule": rule, "timings": timings, "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=6, help="timed calls per value")
    parser.add_argument("--whole-pass-rule", choices=("on", "off"), default="on")
    parser.add_argument("--json", help="write the timings here")
    args = parser.parse_args()
    result = run(args.calls, args.whole_pass_rule == "on")
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
