"""`mqncqr bench`: throughput of the training step after compilation (SPEC 7).

Each case runs `scan_steps` updates per compiled call on random hopper-sized data living on
the device, exactly as the trainer does; the figure is updates/s over `repeats` calls after
one warm-up call. GFLOP per update comes from XLA's cost analysis of the compiled call.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from mqncqr.algos import get_algorithm
from mqncqr.data.dataset import Batch
from mqncqr.train import make_train_chunk

HOPPER = dict(obs_dim=11, act_dim=3)
CASES = {
    # the released code's settings: hopper sizes, batch 256, N = N' = 32, hidden 256,
    # 30 penalty actions, twin critics, Lagrange on, released MQN (bottom, count, ReLU)
    "mqn-cqr-cql": dict(anchor="bottom", gap_weight="count", nonneg="relu", penalty="cql"),
    # the documented faster configuration (SPEC 7's mqn-cqr-cql-fast): the project's default
    # MQN (median, width, softplus), whose penalty reads its single tau_c through a small grid
    # of 8 cells instead of the full sorted set of 32 fractions
    "mqn-cqr-cql-fast": dict(penalty="cql"),
    "mqn-cqr-paper": dict(anchor="bottom", gap_weight="count", nonneg="relu", penalty="paper"),
    "mqn-cqr-paper-default": dict(penalty="paper"),
}


def matmul_ceiling(size: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of a large fp32 matmul on this machine (the roofline for dense work)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    start = time.perf_counter()
    for _ in range(repeats):
        out = f(a)
    out.block_until_ready()
    return 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9


def _compiled_flops(compiled) -> float | None:
    try:
        cost = compiled.cost_analysis()
        if isinstance(cost, list | tuple):
            cost = cost[0]
        return float(cost["flops"])
    except Exception:  # cost analysis is best effort across backends
        return None


def bench_case(name: str, overrides: dict, scan_steps: int = 10, repeats: int = 3,
               data_size: int = 100_000) -> dict:
    algo = get_algorithm("mqn-cqr")
    config = dataclasses.replace(algo.default_config(), **overrides)
    rng = np.random.default_rng(0)
    s, a = HOPPER["obs_dim"], HOPPER["act_dim"]
    data = jax.device_put(Batch(
        rng.normal(size=(data_size, s)).astype(np.float32),
        rng.uniform(-1, 1, (data_size, a)).astype(np.float32),
        rng.normal(size=data_size).astype(np.float32),
        rng.normal(size=(data_size, s)).astype(np.float32),
        (rng.random(data_size) < 0.01).astype(np.float32)))
    state = algo.init(config, s, a, jax.random.PRNGKey(0))
    chunk = make_train_chunk(algo, config, scan_steps)
    key = jax.random.PRNGKey(1)
    compiled = chunk.lower(state, data, key).compile()
    flops = _compiled_flops(compiled)
    state, metrics = chunk(state, data, key)  # warm-up
    jax.block_until_ready(metrics)
    start = time.perf_counter()
    for i in range(repeats):
        state, metrics = chunk(state, data, jax.random.fold_in(key, i))
    jax.block_until_ready(metrics)
    seconds = time.perf_counter() - start
    ups = scan_steps * repeats / seconds
    gflop = None if flops is None else flops / scan_steps / 1e9
    memory = compiled.memory_analysis()
    peak_mb = None
    if memory is not None:
        peak_mb = (memory.argument_size_in_bytes + memory.output_size_in_bytes
                   + memory.temp_size_in_bytes) / 2**20
    return {"name": name, "updates_per_s": ups, "gflop_per_update": gflop,
            "achieved_gflops": None if gflop is None else gflop * ups,
            "peak_memory_mb": peak_mb, "config": dataclasses.asdict(config),
            "scan_steps": scan_steps, "repeats": repeats}


def machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor(),
            "cpu_count": os.cpu_count(), "jax": jax.__version__,
            "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()]}
