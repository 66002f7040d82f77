"""Algorithm registry: each algorithm is a config dataclass plus pure functions.

The trainer only sees an :class:`Algorithm`; adding one means adding a module with
`init`, `update`, `act` (and optionally `quantiles`) and one entry in `ALGORITHMS`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from mqncqr.algos import bc, common, cql, mqn_cqr, oraac
from mqncqr.fast.cpu import SPLIT_MQN_CQR, mqn_cqr_cpu_options, sac_cpu_options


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
    # compile options for its chunk of updates, where they were measured to pay (None:
    # XLA's defaults everywhere)
    cpu_compiler_options: Callable | None = None
    # a saved config.json's fields -> those this version reads (fields of older versions
    # that changed only speed or memory dropped); the identity for most
    upgrade_config: Callable[[dict], dict] = dict

    def default_config(self):
        return self.config_cls(**dict(self.defaults))


ALGORITHMS = {
    "mqn-cqr": Algorithm(
        "mqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, description="monotonic quantile critic + conservative QR + risk actor",
        split_batch=SPLIT_MQN_CQR, cpu_compiler_options=mqn_cqr_cpu_options,
        upgrade_config=mqn_cqr.upgrade_saved_config,
    ),
    "iqn-cqr": Algorithm(
        "iqn-cqr", mqn_cqr.MQNCQRConfig, mqn_cqr.init, mqn_cqr.update, mqn_cqr.act,
        mqn_cqr.quantiles, defaults=(("critic", "iqn"),),
        description="the same update with an ordinary IQN critic (CODAC; Fig. 7 ablation)",
        split_batch=SPLIT_MQN_CQR, upgrade_config=mqn_cqr.upgrade_saved_config,
    ),
    "cql": Algorithm(
        "cql", cql.CQLConfig, cql.init, cql.update, common.deterministic_action,
        description="SAC with twin scalar Q networks and the CQL(H) penalty (risk-neutral)",
        cpu_compiler_options=sac_cpu_options,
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
