"""Where a CPU runs an update differently: how many CPU devices a minibatch is split across,
and XLA compile options, each where a measurement showed it pays
(docs/performance.md#the-default---batch-devices-auto, #compiler-options). The registry
(`algos.ALGORITHMS`) names them per algorithm; the trainer applies them on a CPU backend."""

from __future__ import annotations

from collections.abc import Callable

# MQN-CQR's blocked passes run per device when the batch is split, so splitting pays from
# these matmul GFLOP per update (`cost.update_matmul_flops`); the other algorithms' updates
# never gain (docs/performance.md#the-default---batch-devices-auto). `train.split_steps`
# caps the steps at 2 devices on a CPU with less than 2 MiB of L2 cache per core
SPLIT_MQN_CQR = ((1.0, 2), (1.0, 4), (20.0, 8))

# XLA's CPU backend hands dots and reductions (its default fusion types
# LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT and _REDUCE), with the elementwise ops around them, to
# YNNPACK. Dots alone (the program of XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=-reduce)
# are faster for small one-device updates, slower at hopper sizes, with the `cql` penalty's
# loop and on split batches (docs/performance.md#compiler-options); CQL with its penalty
# keeps XLA's defaults, unmeasured
YNN_DOTS_ONLY = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}
YNN_DOTS_ONLY_BELOW_GFLOP = 2.0


def _small_on_one_device(devices: int, gflop: Callable[[], float]) -> bool:
    return devices == 1 and gflop() < YNN_DOTS_ONLY_BELOW_GFLOP


def mqn_cqr_cpu_options(config, devices: int, gflop: Callable[[], float]) -> dict:
    small = config.penalty != "cql" and _small_on_one_device(devices, gflop)
    return YNN_DOTS_ONLY if small else {}


def sac_cpu_options(config, devices: int, gflop: Callable[[], float]) -> dict:
    small = not config.cql_penalty and _small_on_one_device(devices, gflop)
    return YNN_DOTS_ONLY if small else {}
