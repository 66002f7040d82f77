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
    # `--batch-devices auto` splits each minibatch across 2 CPU devices where one update costs
    # at least this many GFLOP (None: never); measured by scripts/batch_devices_sweep.py
    split_batch_from_gflop: float | None = None

    def default_config(self):
        return self.config_cls(**dict(self.defaults))


# MQN-CQR's blocked passes run per device when the batch is split: measured (1 -> 2 CPU
# devices on 2 cores, docs/results/batch_devices_sweep.json) +3% at 0.42 GFLOP per update
# (pointmass), +43% at 1.55 (two-paths), +20-33% at hopper sizes; CQL -1% at 13.5, O-RAAC -3%
# at 4.6, SAC -25% and BC -34%: not split
SPLIT_MQN_CQR_FROM_GFLOP = 1.0

ALGORITHMS = {
    "mqn-cqr": Algorithm(
        "mqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, description="monotonic quantile critic + conservative QR + risk actor",
        split_batch_from_gflop=SPLIT_MQN_CQR_FROM_GFLOP,
    ),
    "iqn-cqr": Algorithm(
        "iqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, defaults=(("critic", "iqn"),),
        description="the same update with an ordinary IQN critic (CODAC; Fig. 7 ablation)",
        split_batch_from_gflop=SPLIT_MQN_CQR_FROM_GFLOP,
    ),
    "cql": Algorithm(
        "cql", cql.CQLConfig, cql.init, cql.update, common.deterministic_action,
        description="SAC with twin scalar Q networks and the CQL(H) penalty (risk-neutral)",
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
