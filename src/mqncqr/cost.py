"""FLOP of one training update, from XLA's cost analysis (for `mqncqr bench` and for the
choice of `--batch-devices auto`)."""

from __future__ import annotations

import dataclasses

import jax

from mqncqr.algos.mqn_cqr import penalty_in_prediction


def update_cost(algo, config, state, batch, key) -> dict | None:
    """XLA's cost analysis of one update, lowered but not optimised ("flops", "bytes
    accessed": every op's inputs and outputs, before fusion); None where the backend gives
    none. `state` and `batch` may be arrays or `jax.ShapeDtypeStruct`s."""
    try:
        lowered = jax.jit(lambda s, b, k: algo.update(config, s, b, k)).lower(state, batch, key)
        cost = lowered.cost_analysis()
        if isinstance(cost, list | tuple):
            cost = cost[0]
        return {"flops": float(cost["flops"]),
                "bytes accessed": float(cost.get("bytes accessed", 0.0))}
    except Exception:  # cost analysis is best effort across backends
        return None


def update_flops(algo, config, state, batch, key) -> float | None:
    """FLOP of one update from XLA's cost analysis of the lowered (unoptimised) program."""
    cost = update_cost(algo, config, state, batch, key)
    return None if cost is None else cost["flops"]


def penalty_column_flops(config) -> float:
    """FLOP of one fraction's third-layer matmul over the penalty's actions, both critics."""
    actions = 3 * config.num_penalty_actions if config.penalty == "cql" else 1
    return 2 * 2 * config.batch_size * actions * config.hidden**2


def by_fraction_flops(config) -> float | None:
    """Expected FLOP the by-fraction penalty runs minus those of the full-set program it
    replaces. The loop visits V of the set's N fractions and runs 3 third-layer matmul
    passes on each (forward, two backward: `Critic.read_index_reduced` keeps the forward's
    outputs) where the full set runs 3 on all N; the rest of the penalty is the same. 0 when
    the loop is not used, None when V is not known in closed form (the median anchor under
    `count`)."""
    if (not getattr(config, "penalty_by_fraction", False) or config.critic != "mqn"
            or config.penalty == "none" or penalty_in_prediction(config)):
        return 0.0
    column = penalty_column_flops(config)
    if config.gap_weight == "width":  # tau_c and its grid: all G cells are needed
        n_set = visited = config.grid_size
    elif config.anchor == "bottom":  # index k uniform on 0..N-1 needs k + 1 fractions
        n_set, visited = config.n_quantiles, (config.n_quantiles + 1) / 2
    else:
        return None
    return column * 3 * (visited - n_set)


def expected_update_flops(algo, config, state, batch) -> tuple[float | None, float | None]:
    """(FLOP of the full-set program, FLOP one update runs on average) of one unvmapped
    `state` and minibatch; None where the cost analysis or the loop's trip count is unknown.

    A lax.map / scan / while body is counted once by the cost analysis, so chunked and
    by-fraction penalties are counted on the equivalent full-set program (the chunks'
    recomputation is not counted; the by-fraction loop's difference is added); so are the
    critic's blocks of the batch, counted as the whole batch at once: the same work, since
    each block's gradient is computed with its value, nothing recomputed."""
    flops_config = config
    if hasattr(config, "penalty_by_fraction"):
        flops_config = dataclasses.replace(config, penalty_chunks=1, penalty_by_fraction=False,
                                           critic_batch_blocks=1)
    full_set = update_flops(algo, flops_config, state, batch, jax.random.PRNGKey(0))
    loop = by_fraction_flops(config)
    return full_set, None if full_set is None or loop is None else full_set + loop
