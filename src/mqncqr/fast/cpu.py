"""Where a CPU runs an update differently: how many CPU devices a minibatch is split across,
and XLA compile options, each where a measurement showed it pays
(docs/performance.md#the-default---batch-devices-auto, #compiler-options). The registry
(`algos.ALGORITHMS`) names them per algorithm; the trainer applies them on a CPU backend."""

from __future__ import annotations

import glob
import os
from collections.abc import Callable

# MQN-CQR's blocked passes run per device when the batch is split, so splitting pays from
# these matmul GFLOP per update (`cost.update_matmul_flops`); the other algorithms' updates
# never gain (docs/performance.md#the-default---batch-devices-auto). `split_steps`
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


# The algorithms' 4- and 8-device steps pay where each core has a large L2 cache; with less
# than LARGE_L2_BYTES per core, 2 devices beat them, so such a CPU splits across at most
# SMALL_L2_MOST_DEVICES (docs/performance.md#the-default---batch-devices-auto)
LARGE_L2_BYTES = 2 * 2**20
SMALL_L2_MOST_DEVICES = 2


def _cache_size_bytes(text: str) -> int | None:
    """sysfs's cache size ('512K', '2048K', '2M') in bytes; None if unreadable."""
    text = text.strip().upper()
    scale = {"K": 2**10, "M": 2**20, "G": 2**30}.get(text[-1:], 1)
    digits = text[:-1] if text[-1:] in "KMG" else text
    return int(digits) * scale if digits.isdigit() else None


def l2_cache_bytes(cache_dir: str = "/sys/devices/system/cpu/cpu0/cache") -> int | None:
    """Bytes of the L2 cache of the first CPU (Linux sysfs); None where it is not known."""
    for index in sorted(glob.glob(os.path.join(cache_dir, "index*"))):
        try:
            with open(os.path.join(index, "level")) as f:
                level = f.read().strip()
            with open(os.path.join(index, "type")) as f:
                kind = f.read().strip()
            with open(os.path.join(index, "size")) as f:
                size = _cache_size_bytes(f.read())
        except OSError:
            continue
        if level == "2" and kind in ("Unified", "Data"):
            return size
    return None


def split_steps(algo) -> tuple:
    """The (GFLOP, devices) steps `--batch-devices auto` takes on this CPU: the algorithm's
    own, capped at SMALL_L2_MOST_DEVICES devices where the L2 cache per core is known to be
    smaller than LARGE_L2_BYTES (where those steps were measured)."""
    l2 = l2_cache_bytes()
    if l2 is None or l2 >= LARGE_L2_BYTES:
        return tuple(algo.split_batch)
    return tuple(step for step in algo.split_batch if step[1] <= SMALL_L2_MOST_DEVICES)
