"""What one fraction of the by-fraction penalty costs, against its matmuls alone.

One visited fraction of one batch block (`mqn-cqr-cql` sizes: 32 states x 30 actions, both
critics, hidden 256, its fraction features included) runs a forward in the loop, then a
recomputed forward and its backward in the backward loop. This times both and the third
layer's matmuls alone (forward, input gradient, weight gradient), so the share left to the
elementwise work is visible, and one [2, 7680, 256] x [256, 256] matmul (a whole batch's
fraction) in fp32 and in bf16 with fp32 accumulation (what `--matmul-dtype bfloat16` runs).

    python scripts/penalty_fraction_cost.py --json docs/results/penalty_fraction_cost.json
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from mqncqr import bench
from mqncqr.io import write_json_atomic
from mqncqr.networks import Critic


def _ms(fn, *args) -> float:
    return bench.compiled_ms(fn, args, repeats=50)


def measure(states: int = 32, actions: int = 30, hidden: int = 256) -> dict:
    critic = Critic(kind="mqn", hidden=hidden, **bench.RELEASED_MQN)
    module = critic.module
    params = critic.init(jax.random.PRNGKey(0), bench.HOPPER["obs_dim"], bench.HOPPER["act_dim"])
    psi = jax.random.uniform(jax.random.PRNGKey(1), (2, states, actions, hidden))  # [E, b, M, H]
    tau = jax.random.uniform(jax.random.PRNGKey(2), (2, states, 1))  # [E, b, 1]: tau_j
    cotangent = jnp.ones((states, actions))

    def fraction(p, s, t):  # one fraction's gap, its features included, as the loop has it
        return module.apply(p, s, t, method=lambda m, s, t: m.column(
            m.QuantileTrunk_0.mix_at(s, t)))  # [b, M]

    def backward(p, s, t):  # the backward loop's step: recomputed forward, then its VJP
        return jax.vmap(lambda p, s, t: jax.vjp(lambda p, s: fraction(p, s, t), p, s)[1](
            cotangent))(p, s, t)

    def matmuls(p, s, t):  # the third layer's forward, input gradient and weight gradient
        w = p["params"]["QuantileTrunk_0"]["Dense_2"]["kernel"]  # [E, H, H]
        x = s * t[..., None]
        y = jnp.einsum("ebmh,ehk->ebmk", x, w)
        return jnp.einsum("ebmk,ehk->ebmh", y, w), jnp.einsum("ebmh,ebmk->ehk", x, y)

    forward_ms = _ms(jax.vmap(fraction), params, psi, tau)
    backward_ms = _ms(backward, params, psi, tau)
    three_ms = _ms(matmuls, params, psi, tau)
    gemm_flop = 3 * 2 * 2 * states * actions * hidden**2
    x = jax.random.normal(jax.random.PRNGKey(3), (2, 7680, hidden))
    w = jax.random.normal(jax.random.PRNGKey(4), (2, hidden, hidden))
    one = lambda x, w: jnp.einsum("erh,ehk->erk", x, w,  # noqa: E731
                                  preferred_element_type=jnp.float32)
    fp32_ms = _ms(one, x, w)
    bf16_ms = _ms(one, x.astype(jnp.bfloat16), w.astype(jnp.bfloat16))
    big_flop = 2 * 2 * 7680 * hidden**2
    return {"rows_per_critic": states * actions, "hidden": hidden,
            "forward_ms": forward_ms, "recomputed_forward_and_backward_ms": backward_ms,
            "per_fraction_ms": forward_ms + backward_ms,
            "three_matmuls_ms": three_ms, "matmul_gflops": gemm_flop / three_ms / 1e6,
            "four_matmuls_ms": three_ms * 4 / 3,
            "elementwise_share": 1 - (three_ms * 4 / 3) / (forward_ms + backward_ms),
            "matmul_fp32_gflops": big_flop / fp32_ms / 1e6,
            "matmul_bf16_gflops": big_flop / bf16_ms / 1e6,
            "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the result here")
    args = parser.parse_args()
    result = measure()
    print(f"one fraction of one block ({result['rows_per_critic']} rows per critic): "
          f"forward {result['forward_ms']:.1f} ms + recomputed forward and backward "
          f"{result['recomputed_forward_and_backward_ms']:.1f} ms = "
          f"{result['per_fraction_ms']:.1f} ms; its 4 matmul passes alone "
          f"{result['four_matmuls_ms']:.1f} ms ({result['matmul_gflops']:.0f} GFLOP/s); "
          f"elementwise and the rest {result['elementwise_share']:.0%}")
    print(f"[2, 7680, 256] x [256, 256] matmul: fp32 {result['matmul_fp32_gflops']:.0f} "
          f"GFLOP/s, bf16 inputs with fp32 accumulation {result['matmul_bf16_gflops']:.0f}")
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
