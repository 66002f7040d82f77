"""Where the time of one MQN-CQR update goes: FLOP, bytes and measured time of each pass.

Each pass of the update (TD target, critic prediction with its backward, the conservative
penalty with its backward, the actor's risk estimate with its backward) is lowered and
compiled on its own with the hopper-sized shapes of a `mqncqr bench` case; FLOP and bytes
come from XLA's cost analysis of the lowered program, times from `repeats` calls after a
warm-up. The sum of the parts is compared with the whole fused update.

The by-fraction penalty (the default) is a loop whose length depends on the drawn index k,
so it is timed at three indices, next to the whole-set penalty it replaces. XLA counts a
loop body once: its GFLOP are those of the whole-set penalty plus the loop's difference at
that index (`cost.by_fraction_flops` with V = k + 1). The prediction and the actor's risk
are profiled on the whole batch at once, where XLA's count is the work done; the update
computes them block by block (`critic_batch_blocks`), which `scripts/trace_update.py`
measures in the update's own program.

    python scripts/profile_update.py --case mqn-cqr-cql --json docs/results/profile_mqn_cqr_cql.json
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from mqncqr import bench, cost
from mqncqr.algos import get_algorithm
from mqncqr.algos.common import cql_penalty_actions
from mqncqr.algos.mqn_cqr import penalty_fraction, penalty_gaps
from mqncqr.data.dataset import Batch
from mqncqr.fractions import sample_fractions
from mqncqr.io import write_json_atomic
from mqncqr.losses import quantile_huber_loss
from mqncqr.networks import TanhGaussianActor, tanh_gaussian_sample
from mqncqr.risk import RiskMeasure, estimate_risk

WHOLE_SET = "cql penalty incl. data term, whole set (forward + backward)"


def _measure(fn, args, repeats):
    jitted = jax.jit(fn)
    lowered = jitted.lower(*args)
    analysis = lowered.cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
    compiled = lowered.compile()
    jax.block_until_ready(compiled(*args))
    start = time.perf_counter()
    for _ in range(repeats):
        out = compiled(*args)
    jax.block_until_ready(out)
    seconds = (time.perf_counter() - start) / repeats
    memory = compiled.memory_analysis()
    temp = None if memory is None else memory.temp_size_in_bytes / 2**20
    return {"gflop": analysis.get("flops", 0) / 1e9,
            "gbytes": analysis.get("bytes accessed", 0) / 1e9,
            "seconds": seconds, "temp_mb": temp,
            "gflops_per_s": analysis.get("flops", 0) / 1e9 / seconds}


def profile(case_name: str, repeats: int) -> dict:
    case = bench.CASES[case_name]
    algo = get_algorithm(case.algo)
    config = dataclasses.replace(algo.default_config(), **dict(case.overrides))
    s, a, b = bench.HOPPER["obs_dim"], bench.HOPPER["act_dim"], config.batch_size
    rng = np.random.default_rng(0)
    batch = Batch(jnp.asarray(rng.normal(size=(b, s)), jnp.float32),
                  jnp.asarray(rng.uniform(-1, 1, (b, a)), jnp.float32),
                  jnp.asarray(rng.normal(size=b), jnp.float32),
                  jnp.asarray(rng.normal(size=(b, s)), jnp.float32), jnp.zeros(b))
    state = algo.init(config, s, a, jax.random.PRNGKey(0))
    critic, actor = config.critic_net, TanhGaussianActor(a, config.actor_hidden)
    key = jax.random.PRNGKey(1)
    pred = sample_fractions(config.fraction_scheme, key, b, config.n_quantiles)
    targ = sample_fractions(config.fraction_scheme, key, b, config.n_target_quantiles)

    def td_target(state, batch, key):
        action, _ = tanh_gaussian_sample(key, *actor.apply(state.actor_params, batch.next_obs))
        z = critic.quantiles(state.target_critic_params, batch.next_obs, action, targ)
        return batch.rewards[:, None] + 0.99 * jnp.min(z, axis=0)

    target = jax.jit(td_target)(state, batch, key)

    def prediction(params, batch):
        def loss(p):
            z = critic.quantiles(p, batch.obs, batch.actions, pred)
            return jnp.sum(jax.vmap(lambda zk: quantile_huber_loss(
                zk, pred.tau, target, targ.weights))(z))
        return jax.grad(loss)(params)

    ood, logq = cql_penalty_actions(key, actor, state.actor_params, batch.obs, batch.next_obs,
                                    config.num_penalty_actions)
    ood_fr, index = penalty_fraction(config, key, pred, ood.shape[:2])

    def penalty_pass(config, index):
        def penalty(params, batch):
            def loss(p):
                z = critic.quantiles(p, batch.obs, batch.actions, pred)
                return jnp.sum(penalty_gaps(config, critic, p, batch.obs, ood, logq, ood_fr,
                                            index, z))
            return jax.grad(loss)(params)
        return penalty

    risk = RiskMeasure.parse(config.risk)

    def actor_pass(actor_params, batch):
        def loss(p):
            action, logp = tanh_gaussian_sample(key, *actor.apply(p, batch.obs))
            value = estimate_risk(critic, state.critic_params, batch.obs, action, risk, key,
                                  config.n_risk_quantiles, config.fraction_scheme)
            return jnp.mean(0.2 * logp - jnp.min(value, axis=0))
        return jax.grad(loss)(actor_params)

    parts = {"td_target (forward)": (td_target, (state, batch, key)),
             "critic prediction (forward + backward)": (prediction, (state.critic_params,
                                                                     batch))}
    loop_at = {}  # part name -> fractions the by-fraction loop visits there
    if config.penalty == "cql":
        whole_set = dataclasses.replace(config, penalty_by_fraction=False)
        parts[WHOLE_SET] = (
            penalty_pass(whole_set, index), (state.critic_params, batch))
        if config.penalty_by_fraction and config.critic == "mqn":
            n = config.n_quantiles
            indices = (0, n // 2 - 1, n - 1) if config.gap_weight == "count" else (index,)
            for k in indices:
                name = f"cql penalty incl. data term, by fraction, k = {k}"
                parts[name] = (penalty_pass(config, k), (state.critic_params, batch))
                loop_at[name] = k + 1 if config.gap_weight == "count" else config.grid_size
    parts["actor risk (forward + backward)"] = (actor_pass, (state.actor_params, batch))
    results = {name: _measure(fn, args, repeats) for name, (fn, args) in parts.items()}
    for name, visited in loop_at.items():  # XLA counted the loop bodies once
        n_set = config.n_quantiles if config.gap_weight == "count" else config.grid_size
        column = cost.penalty_column_flops(config) / 1e9
        results[name]["gflop"] = results[WHOLE_SET]["gflop"] + column * 3 * (visited - n_set)
        results[name]["gflops_per_s"] = results[name]["gflop"] / results[name]["seconds"]
        results[name]["fractions_visited"] = visited
    whole = bench.bench_case(case_name, case, scan_steps=2, repeats=repeats)
    return {"case": case_name, "config": dataclasses.asdict(config), "parts": results,
            "whole_update": {"gflop": whole["gflop_per_update"],
                             "seconds": 1.0 / whole["updates_per_s"],
                             "peak_memory_mb": whole["peak_memory_mb"]},
            "ceiling_gflops": bench.matmul_ceiling(), "machine": bench.machine()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default="mqn-cqr-cql", choices=list(bench.CASES))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="write the profile here")
    args = parser.parse_args()
    result = profile(args.case, args.repeats)
    for name, part in result["parts"].items():
        print(f"{name:52s} {part['gflop']:8.1f} GFLOP {part['seconds']:7.3f} s "
              f"{part['gflops_per_s']:6.1f} GFLOP/s  temp {part['temp_mb'] or 0:7.0f} MB")
    whole = result["whole_update"]
    print(f"{'whole update (fused, in the scan)':52s} {whole['gflop']:8.1f} GFLOP "
          f"{whole['seconds']:7.3f} s   peak {whole['peak_memory_mb']:.0f} MB; ceiling "
          f"{result['ceiling_gflops']:.0f} GFLOP/s")
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
