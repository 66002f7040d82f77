"""Probes of where the elementwise time goes on this CPU (docs/performance.md#block-sums).

Four measurements, each best of `rounds` timed calls after a warm-up (`bench.compiled_ms`):

* `layer-norm`: one LayerNorm and ReLU, forward and backward (parameter and input gradients),
  on the twin critics' [2, R, 256] for R = 256, 1024, 8192 rows: the cost per element in and
  out of cache;
* `cores`: that LayerNorm on [2, 1024, 256] next to a [2, 1024, 256] x [2, 256, 256] matmul.
  Run it twice, plainly and under `taskset -c 0`, to see which of the two uses both cores;
* `penalty`: `mqn-cqr-paper`'s penalty (the released MQN, one policy action per state) with
  its gradient, at index k = 0 / 15 / 31: the library's by-fraction loop (vmapped over the
  twin critics), the same loop for each critic separately (unrolled), and the whole set of
  32 fractions at once in 8 blocks of states (`blocks.block_sum`);
* `devices`: the by-fraction penalty (`paper` at k = 0 and 15, `cql` at k = 15) with the
  twin critics split over two host devices by `shard_map`, one critic each, against the
  vmap on one device (a fresh process with `--xla_force_host_platform_device_count=2`).

    python scripts/cache_and_cores_probe.py --json docs/results/cache_and_cores_probe.json
    taskset -c 0 python scripts/cache_and_cores_probe.py --only cores \\
        --json docs/results/cache_and_cores_probe_one_core.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mqncqr import bench
from mqncqr.algos import mqn_cqr
from mqncqr.blocks import block_sum
from mqncqr.fractions import Fractions, sample_fractions
from mqncqr.io import write_json_atomic

PARTS = ("layer-norm", "cores", "penalty", "devices")


def _layer_norm_vjp(rows: int):
    ln = nn.LayerNorm()
    x = jax.random.normal(jax.random.PRNGKey(0), (2, rows, 256))
    dy = jax.random.normal(jax.random.PRNGKey(1), x.shape)
    params = jax.vmap(lambda k: ln.init(k, x[0]))(jax.random.split(jax.random.PRNGKey(2), 2))

    def fwd_bwd(params, x):
        f = lambda p, x: jax.vmap(lambda p, x: nn.relu(ln.apply(p, x)))(p, x)  # noqa: E731
        return jax.vjp(f, params, x)[1](dy)

    return fwd_bwd, (params, x)


def layer_norm(rounds: int) -> dict:
    rows = {}
    for r in (256, 1024, 8192):
        fn, args = _layer_norm_vjp(r)
        ms = bench.compiled_ms(fn, args, rounds=rounds)
        rows[str(r)] = {"ms": ms, "ns_per_element": ms * 1e6 / (2 * r * 256)}
        print(f"layer norm + relu, forward and backward, [2, {r}, 256]: {ms:.3f} ms "
              f"({rows[str(r)]['ns_per_element']:.2f} ns per element)", flush=True)
    return rows


def cores(rounds: int) -> dict:
    fn, args = _layer_norm_vjp(1024)
    x = args[1]
    w = jax.random.normal(jax.random.PRNGKey(3), (2, 256, 256))
    result = {"layer_norm_ms": bench.compiled_ms(fn, args, rounds=rounds),
              "matmul_ms": bench.compiled_ms(
                  lambda w, x: jnp.einsum("erh,ehk->erk", x, w), (w, x), rounds=rounds),
              "cpus_allowed": len(os.sched_getaffinity(0))}
    print(f"on {result['cpus_allowed']} cpu(s): layer norm {result['layer_norm_ms']:.3f} ms, "
          f"matmul {result['matmul_ms']:.3f} ms", flush=True)
    return result


def _paper_penalty(penalty: str = "paper"):
    """The released MQN's penalty at hopper sizes: `paper` (one policy action per state) or
    `cql` (its 30 sampled actions per state)."""
    config = mqn_cqr.MQNCQRConfig(**bench.RELEASED_MQN, penalty=penalty)
    critic = config.critic_net
    params = critic.init(jax.random.PRNGKey(0), bench.HOPPER["obs_dim"], bench.HOPPER["act_dim"])
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    batch, m = config.batch_size, 1 if penalty == "paper" else 3 * config.num_penalty_actions
    obs = jax.random.normal(keys[0], (batch, bench.HOPPER["obs_dim"]))
    ood = jax.random.uniform(keys[1], (batch, m, bench.HOPPER["act_dim"]), minval=-1, maxval=1)
    pred = sample_fractions("iqn", keys[2], batch, config.n_quantiles)
    fractions, _ = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(5), pred, (batch, m))
    log_q = jax.random.normal(keys[3], (batch, m))
    return config, critic, params, obs, ood, log_q, fractions


def _gradient(terms):  # [E] -> a scalar with a different cotangent per critic
    return jax.grad(lambda p, k: jnp.sum(jnp.sin(terms(p, k)) * jnp.arange(1.0, 3.0)))


def penalty(rounds: int) -> dict:
    config, critic, params, obs, ood, log_q, fractions = _paper_penalty()

    def by_fraction(p, k):
        return mqn_cqr.penalty_ood_terms(config, critic, p, obs, ood, log_q, fractions, k)

    def unrolled(p, k):  # each critic's loop on its own
        return jnp.concatenate([by_fraction(jax.tree.map(lambda x, e=e: x[e:e + 1], p), k)
                                for e in range(2)])

    def whole_set(p, k):  # all 32 fractions at once, in blocks of states
        def one(p):
            def block(p, _, data, k):
                o, a, tau, widths = data
                z = critic.quantiles(jax.tree.map(lambda x: x[None], p), o[:, None, :], a,
                                     Fractions(tau, widths, True))[0]  # [b, 1, N]
                return jnp.sum(jnp.take(z, k, axis=-1)), ()
            bt = lambda x: jnp.broadcast_to(x, (obs.shape[0],) + x.shape[1:])  # noqa: E731
            data = (obs, ood, bt(fractions.tau), bt(fractions.widths))
            return block_sum(block, 8, p, (), data, k)[0] / obs.shape[0]
        return jax.vmap(one)(p)

    variants = {"by_fraction_vmapped": by_fraction, "by_fraction_unrolled": unrolled,
                "whole_set_in_8_blocks": whole_set}
    reference = None
    result = {}
    for name, terms in variants.items():
        grads = jax.jit(_gradient(terms))(params, jnp.asarray(15))
        flat = np.concatenate([np.ravel(g) for g in jax.tree.leaves(grads)])
        if reference is None:
            reference = flat
        assert np.allclose(flat, reference, rtol=1e-3, atol=1e-4), name  # same numbers
        result[name] = {}
        for k in (0, 15, 31):
            ms = bench.compiled_ms(_gradient(terms), (params, jnp.asarray(k)), rounds=rounds)
            result[name][str(k)] = ms
            print(f"paper penalty with its gradient, {name}, k = {k}: {ms:.1f} ms", flush=True)
    return result


def devices(rounds: int) -> dict:
    if len(jax.devices()) < 2:  # XLA reads the flag at start-up: a fresh process
        env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                                          + " --xla_force_host_platform_device_count=2"))
        out = subprocess.run([sys.executable, __file__, "--only", "devices", "--rounds",
                              str(rounds), "--stdout-json"], env=env, check=True,
                             capture_output=True, text=True).stdout
        result = json.loads(out.strip().splitlines()[-1])["devices"]
        for name, by_k in result.items():
            for k, ms in by_k.items():
                print(f"penalty with its gradient, {name}, k = {k}: {ms:.1f} ms")
        return result
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:2]), ("e",))
    spec = jax.sharding.PartitionSpec
    result = {}
    for penalty, indices in (("paper", (0, 15)), ("cql", (15,))):
        config, critic, params, obs, ood, log_q, fractions = _paper_penalty(penalty)

        def vmapped(p, k, config=config, critic=critic, obs=obs, ood=ood, log_q=log_q,
                    fractions=fractions):
            return mqn_cqr.penalty_ood_terms(config, critic, p, obs, ood, log_q, fractions, k)

        def sharded(p, k, vmapped=vmapped):
            return jax.shard_map(vmapped, mesh=mesh, in_specs=(spec("e"), spec()),
                                 out_specs=spec("e"), check_vma=False)(p, k)

        for name, fn in (("one_device_vmapped", vmapped), ("two_devices_sharded", sharded)):
            result[f"{penalty}_{name}"] = {
                str(k): bench.compiled_ms(_gradient(fn), (params, jnp.asarray(k)),
                                          rounds=rounds) for k in indices}
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS))
    parser.add_argument("--rounds", type=int, default=5, help="best of this many timings")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--stdout-json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    probes = {"layer-norm": layer_norm, "cores": cores, "penalty": penalty, "devices": devices}
    result = {name: probes[name](args.rounds) for name in args.only}
    result["machine"] = bench.machine()
    if args.stdout_json:
        print(json.dumps({name: result[name] for name in args.only}))
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
