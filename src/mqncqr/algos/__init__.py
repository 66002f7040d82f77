"""Algorithm registry: each algorithm is a config dataclass plus pure functions.

The trainer only sees an :class:`Algorithm`; adding one means adding a module with
`init`, `update`, `act` (and optionally `quantiles`) and one entry in `ALGORITHMS`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from mqncqr.algos import bc, common, cql, mqn_cqr, oraac


@dataclasses.dataclass(frozen=True)
class Algorithm:
    name: str
    config_cls: type
    init: Callable  # (config, obs_dim, act_dim, key) -> state
    update: Callable  # (config, state, batch, key) -> (state, metrics)
    act: Callable  # (config, state, obs) -> deterministic action in [-1, 1]
    quantiles: Callable | None = None  # (config, state, obs, act, fractions) -> [E, ..., N]
    defaults: tuple = ()  # field overrides of config_cls's defaults, as (name, value) pairs
    description: str = ""
    # `--batch-devices auto` on a CPU: (matmul GFLOP per update, CPU devices) steps,
    # ascending; each minibatch is split across the devices of the last step the update's
    # size reaches (none reached, or (): 1 device); measured by scripts/batch_devices_sweep.py
    split_batch: tuple = ()
    # on a CPU: (config, CPU devices per minibatch, () -> matmul GFLOP per update) -> XLA
    # compile options for its block of updates, where they were measured to pay (None:
    # XLA's defaults everywhere)
    cpu_compiler_options: Callable | None = None

    def default_config(self):
        return self.config_cls(**dict(self.defaults))


# MQN-CQR's blocked passes run per device when the batch is split. Measured on 2 cores
# (docs/results/batch_devices_sweep*.json, ab_batch_devices_*.json), 1 -> 2 CPU devices:
# +3% at 0.42 GFLOP per update (pointmass), +43% at 1.55 (two-paths), +20-49% at hopper
# sizes; 2 -> 4: -10% at 0.42, +22-38% from 1.55 on; 4 -> 8: -13% and -7% at 1.55 and 2.2,
# +4% at 6.6, +5-15% from 22.8 on. CQL -1% at 13.5, O-RAAC -3% at 4.6, SAC -25% and BC -34%
# on 2 devices: not split. The sizes are matmul GFLOP by `cost.update_matmul_flops` (90-99%
# of XLA's count on these updates). Those runs were on an Intel Xeon with 2 MiB of L2 per
# core; `train.split_steps` caps the steps at 2 devices on smaller L2s (session 20's EPYC)
SPLIT_MQN_CQR = ((1.0, 2), (1.0, 4), (20.0, 8))

# XLA's CPU backend hands dots and reductions, with the elementwise ops around them, to
# YNNPACK (its default fusion types: LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT and _REDUCE). Dots
# alone, without the reductions (the program of XLA_FLAGS=
# --xla_cpu_experimental_ynn_fusion_type=-reduce, same compiled text), measured in fresh
# processes (docs/results/ab_xla_no_ynn_reduce_*.json, ab_commit_ynn_dots_only_*.json):
# MQN-CQR on one device +16-20% on Risky PointMass (0.42 matmul GFLOP per update), +12% on
# two-paths (1.55); but at hopper sizes -23% with the `paper` penalty (22.8), -24% and -29%
# with the `cql` penalty's by-fraction loop, and -11% on 8 devices. SAC (the `cql` algorithm
# without its penalty, 0.58 GFLOP at hopper sizes) on a Zen 4: +7% and +9% over 3 rounds
# each (docs/results/ab_xla_no_ynn_reduce_sac_zen4*.json); CQL with its penalty was not
# measured. So: small one-device updates only, and neither `cql` penalty
YNN_DOTS_ONLY = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}
YNN_DOTS_ONLY_BELOW_GFLOP = 2.0


def _small_on_one_device(devices: int, gflop: Callable[[], float]) -> bool:
    return devices == 1 and gflop() < YNN_DOTS_ONLY_BELOW_GFLOP


def _mqn_cqr_cpu_options(config, devices: int, gflop: Callable[[], float]) -> dict:
    small = config.penalty != "cql" and _small_on_one_device(devices, gflop)
    return YNN_DOTS_ONLY if small else {}


def _sac_cpu_options(config, devices: int, gflop: Callable[[], float]) -> dict:
    small = not config.cql_penalty and _small_on_one_device(devices, gflop)
    return YNN_DOTS_ONLY if small else {}


ALGORITHMS = {
    "mqn-cqr": Algorithm(
        "mqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, description="monotonic quantile critic + conservative QR + risk actor",
        split_batch=SPLIT_MQN_CQR, cpu_compiler_options=_mqn_cqr_cpu_options,
    ),
    "iqn-cqr": Algorithm(
        "iqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, defaults=(("critic", "iqn"),),
        description="the same update with an ordinary IQN critic (CODAC; Fig. 7 ablation)",
        split_batch=SPLIT_MQN_CQR,
    ),
    "cql": Algorithm(
        "cql", cql.CQLConfig, cql.init, cql.update, common.deterministic_action,
        description="SAC with twin scalar Q networks and the CQL(H) penalty (risk-neutral)",
        cpu_compiler_options=_sac_cpu_options,
    ),
    "oraac": Algorithm(
        "oraac", oraac.ORAACConfig, oraac.init, oraac.update, oraac.act, oraac.quantiles,
        description="IQN critic, behaviour VAE and a perturbation actor maximising the risk",
    ),
    "bc": Algorithm(
        "bc", bc.BCConfig, bc.init, bc.update, common.deterministic_action,
        description="behaviour cloning of the tanh-Gaussian policy by maximum likelihood",
    ),
}
ALIASES = {"codac": "iqn-cqr", "mqncqr": "mqn-cqr"}


def get_algorithm(name: str) -> Algorithm:
    key = ALIASES.get(name.lower(), name.lower())
    if key not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[key]
