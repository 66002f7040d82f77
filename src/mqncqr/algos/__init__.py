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

    def default_config(self):
        return self.config_cls(**dict(self.defaults))


ALGORITHMS = {
    "mqn-cqr": Algorithm(
        "mqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, description="monotonic quantile critic + conservative QR + risk actor",
    ),
    "iqn-cqr": Algorithm(
        "iqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, defaults=(("critic", "iqn"),),
        description="the same update with an ordinary IQN critic (CODAC; Fig. 7 ablation)",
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
