"""Does evaluating the critic's prediction pass in blocks of the batch pay?

The by-fraction penalty is fast because it works on cache-sized blocks. This probe applies the
same idea to the critic's prediction pass alone (`mqn-cqr-paper` sizes: twin released MQN
critics, batch 256, N = 32, hidden 256): the batch is split into `blocks` blocks evaluated
one after the other by `lax.map`, optionally with `jax.checkpoint` so that the backward pass
recomputes each block instead of storing it, or by `blocks.block_sum`, which computes each
block's gradient with its value (what the update does). It times the
forward and the forward + backward (parameter gradients of an L1 stand-in for the quantile
loss), best of `rounds`.

    python scripts/critic_blocks_probe.py --json docs/results/critic_blocks_probe.json
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from mqncqr import bench
from mqncqr.blocks import block_sum
from mqncqr.fractions import Fractions, sample_fractions
from mqncqr.io import write_json_atomic
from mqncqr.networks import Critic


def probe(batch: int = 256, n: int = 32, rounds: int = 3) -> dict:
    critic = Critic(kind="mqn", **bench.RELEASED_MQN)
    s, a = bench.HOPPER["obs_dim"], bench.HOPPER["act_dim"]
    params = critic.init(jax.random.PRNGKey(0), s, a)
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    obs = jax.random.normal(keys[0], (batch, s))
    act = jax.random.uniform(keys[1], (batch, a), minval=-1, maxval=1)
    fractions = sample_fractions("iqn", keys[2], batch, n)
    target = jax.random.normal(keys[3], (batch, n))

    def one(p, xs):  # one block -> its share of the loss
        o, a, tau, t = xs
        z = critic.quantiles(p, o, a, Fractions(tau, jnp.ones_like(tau), True))
        return jnp.sum(jnp.abs(z - t[None]))

    def loss(blocks: int, remat: bool):
        block = jax.checkpoint(one) if remat else one

        def total(p, o, a):
            if blocks == 1:
                return one(p, (o, a, fractions.tau, target))
            split = lambda x: x.reshape((blocks, batch // blocks) + x.shape[1:])  # noqa: E731
            xs = (split(o), split(a), split(fractions.tau), split(target))
            return jnp.sum(jax.lax.map(lambda x: block(p, x), xs))

        return total

    def per_block_gradient(blocks: int):  # each block's gradient with its value (block_sum)
        def block(p, _, data, shared):
            return one(p, data), ()

        def total(p, o, a):
            return block_sum(block, blocks, p, (), (o, a, fractions.tau, target))[0]

        return total

    rows = []
    for blocks in (1, 2, 4, 8, 16, 32):
        for mode in ("stored", "recomputed", "gradient per block") if blocks > 1 else ("stored",):
            fn = (per_block_gradient(blocks) if mode == "gradient per block"
                  else loss(blocks, mode == "recomputed"))
            rows.append({"blocks": blocks, "recomputed": mode == "recomputed", "mode": mode,
                         "forward_ms": bench.compiled_ms(fn, (params, obs, act),
                                                         rounds=rounds),
                         "forward_backward_ms": bench.compiled_ms(
                             jax.grad(fn), (params, obs, act), rounds=rounds)})
            row = rows[-1]
            print(f"blocks {blocks:2d} {mode:18s}: forward {row['forward_ms']:6.1f}"
                  f" ms, forward + backward {row['forward_backward_ms']:6.1f} ms", flush=True)
    return {"batch": batch, "n_quantiles": n, "critic": "released MQN, twin, hidden 256",
            "rounds": rounds, "rows": rows, "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="best of this many timings")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()
    result = probe(rounds=args.rounds)
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
