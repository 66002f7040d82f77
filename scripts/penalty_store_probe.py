"""Would keeping the penalty loop's matmul outputs of the whole batch for its backward pass pay?

The by-fraction penalty (`networks.weighted_column_sum`) recomputes each visited fraction's
forward in its backward loop: 4 matmul passes per fraction instead of 3. This probe writes a
variant that stores each fraction's third-layer output y_j = (psi * phi_j) W in a buffer in
the forward loop and, in the backward loop, back-propagates the column from the stored y_j
(the forward matmul is then dead code), and times both on the penalty of `mqn-cqr-cql`
(released MQN, 32 states x 30 actions per block, twin critics, hidden 256): one block alone,
and a whole batch of 256 states in 8 blocks read by `lax.map` as the update reads it. Value
and gradients of a logsumexp stand-in for the CQL penalty are checked equal first; the two
programs' calls are alternated and each one's median is reported.

    python scripts/penalty_store_probe.py --json docs/results/penalty_store_probe.json
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import jax
import jax.numpy as jnp

from mqncqr import bench
from mqncqr.io import write_json_atomic
from mqncqr.networks import Critic, _column_range, weighted_column_sum


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def stored_column_sum(mix, column, params, psi, tau, weights):
    """weighted_column_sum with the matmul outputs kept: column(params, mix(params, psi, tau_j))."""
    return _stored_forward(mix, column, params, psi, tau, weights)[0]


def _stored_forward(mix, column, params, psi, tau, weights):
    first, last = _column_range(weights)
    shape = jnp.broadcast_shapes(psi.shape[:-1], weights.shape[:-1])
    outputs = jnp.zeros((tau.shape[-1],) + shape + psi.shape[-1:], psi.dtype)  # [N, ..., H]

    def body(state):
        j, total, outputs = state
        y = jnp.broadcast_to(mix(params, psi, jnp.take(tau, j, axis=-1)), shape + psi.shape[-1:])
        outputs = jax.lax.dynamic_update_index_in_dim(outputs, y, j, 0)
        return j + 1, total + jnp.take(weights, j, axis=-1) * column(params, y), outputs

    _, total, outputs = jax.lax.while_loop(lambda s: s[0] <= last, body,
                                           (first, jnp.zeros(shape, psi.dtype), outputs))
    return total, (params, psi, tau, weights, outputs)


def _stored_backward(mix, column, residuals, cotangent):
    params, psi, tau, weights, outputs = residuals
    first, last = _column_range(weights)

    def body(state):
        j, d_params, d_psi = state
        w_j, tau_j = jnp.take(weights, j, axis=-1), jnp.take(tau, j, axis=-1)
        y = jax.lax.dynamic_index_in_dim(outputs, j, 0, keepdims=False)
        g_column, g_y = jax.vjp(column, params, y)[1](w_j * cotangent)
        g_mix, g_psi = jax.vjp(lambda p, s: mix(p, s, tau_j), params, psi)[1](g_y)
        return (j + 1, jax.tree.map(lambda a, b, c: a + b + c, d_params, g_column, g_mix),
                d_psi + g_psi)

    zeros = jax.tree.map(jnp.zeros_like, params)
    _, d_params, d_psi = jax.lax.while_loop(lambda s: s[0] <= last, body,
                                            (first, zeros, jnp.zeros_like(psi)))
    return d_params, d_psi, jnp.zeros_like(tau), jnp.zeros_like(weights)


stored_column_sum.defvjp(lambda *a: _stored_forward(*a), _stored_backward)


def penalty_loss(critic: Critic, stored: bool, blocks: int):
    """A logsumexp over the actions of Z_index, as the CQL penalty reads it, by fraction."""
    module = critic.module
    trunk = lambda m: m.QuantileTrunk_0  # noqa: E731

    def read(params, obs, act, tau, index):  # obs [b, 1, S], act [b, M, A] -> [E, b, M]
        lead = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
        obs = jnp.broadcast_to(obs, lead + obs.shape[-1:])
        act = jnp.broadcast_to(act, lead + act.shape[-1:])
        weights = jax.lax.stop_gradient(critic.offset_weights(tau, index))

        def one(p):
            psi = module.apply(p, obs, act, method=lambda m, o, a:
                               trunk(m).state_action_features(o, a))
            if stored:
                mix = lambda p, s, t: module.apply(  # noqa: E731
                    p, s, t, method=lambda m, s, t: trunk(m).mix_at(s, t))
                column = lambda p, y: module.apply(p, y, method=lambda m, y: m.column(y))  # noqa: E731
                total = stored_column_sum(mix, column, p, psi, tau, weights)
            else:
                total = weighted_column_sum(
                    lambda p, s, t: module.apply(p, s, t, method=lambda m, s, t: m.column(
                        trunk(m).mix_at(s, t))), p, psi, tau, weights)
            return total + module.apply(p, obs, act, method="base")[..., 0]

        return jax.vmap(one)(params)

    def loss(params, obs, act, tau, index):
        split = lambda x: x.reshape((blocks, x.shape[0] // blocks) + x.shape[1:])  # noqa: E731
        v = jax.lax.map(lambda xs: read(params, xs[0][:, None, :], xs[1], xs[2], index),
                        (split(obs), split(act), split(tau)))  # [blocks, E, b, M]
        return jnp.sum(jax.nn.logsumexp(v, -1)) - jnp.sum(v[..., 0])

    return loss


def measure(index: int, states: int, blocks: int, calls: int, actions: int = 30,
            n: int = 32) -> dict:
    critic = Critic(kind="mqn", hidden=256, **bench.RELEASED_MQN)
    s, a = bench.HOPPER["obs_dim"], bench.HOPPER["act_dim"]
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    params = critic.init(keys[0], s, a)
    obs = jax.random.normal(keys[1], (states, s))
    act = jax.random.uniform(keys[2], (states, actions, a), minval=-1, maxval=1)
    tau = jnp.sort(jax.random.uniform(keys[3], (states, 1, n)), -1)
    args = (params, obs, act, tau, jnp.asarray(index))
    programs = {name: jax.jit(jax.value_and_grad(penalty_loss(critic, name == "stored", blocks)))
                .lower(*args).compile() for name in ("recomputed", "stored")}
    outs = {name: jax.block_until_ready(f(*args)) for name, f in programs.items()}
    grads = [jax.tree.leaves(outs[name][1]) for name in programs]
    rel_diff = max(float(jnp.max(jnp.abs(x - y)) / (jnp.max(jnp.abs(x)) + 1e-12))
                   for x, y in zip(*grads, strict=True))
    ms = {name: [] for name in programs}
    for _ in range(calls):
        for name, f in programs.items():
            start = time.perf_counter()
            jax.block_until_ready(f(*args))
            ms[name].append((time.perf_counter() - start) * 1e3)
    median = {name: statistics.median(v) for name, v in ms.items()}
    return {"index": index, "states": states, "blocks": blocks, "fractions_visited": index + 1,
            "value_diff": float(abs(outs["recomputed"][0] - outs["stored"][0])),
            "grad_max_rel_diff": rel_diff, "calls_ms": ms, "median_ms": median,
            "stored_gain": median["recomputed"] / median["stored"] - 1}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=8)
    parser.add_argument("--json", help="write the result here")
    args = parser.parse_args()
    rows = [measure(k, 32, 1, args.calls) for k in (0, 15, 31)]
    rows.append(measure(15, 256, 8, args.calls))
    for r in rows:
        print(f"{r['states']} states in {r['blocks']} block(s), {r['fractions_visited']} "
              f"fractions: recomputed {r['median_ms']['recomputed']:.0f} ms, stored "
              f"{r['median_ms']['stored']:.0f} ms ({r['stored_gain']:+.0%}); gradients "
              f"differ by {r['grad_max_rel_diff']:.1e}")
    if args.json:
        write_json_atomic(args.json, {"rows": rows, "calls": args.calls,
                                      "machine": bench.machine()})


if __name__ == "__main__":
    main()
