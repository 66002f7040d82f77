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
    # size reaches (none reached, or (): 1 device); measured in
    # docs/results/batch_devices_sweep*.json
    split_batch: tuple = ()
    # on a CPU: (config, CPU devices per minibatch, () -> matmul GFLOP per update) -> XLA
    # compile options for its block of updates, where they were measured to pay (None:
    # XLA's defaults everywhere)
    cpu_compiler_options: Callable | None = None
    # config fields of older versions that changed only speed or memory: a saved config.json
    # that has them is read without them
    retired_fields: frozenset = frozenset()

    def default_config(self):
        return self.config_cls(**dict(self.defaults))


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
        retired_fields=mqn_cqr.RETIRED_FIELDS,
    ),
    "iqn-cqr": Algorithm(
        "iqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, defaults=(("critic", "iqn"),),
        description="the same update with an ordinary IQN critic (CODAC; Fig. 7 ablation)",
        split_batch=SPLIT_MQN_CQR, retired_fields=mqn_cqr.RETIRED_FIELDS,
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
