"""FLOP of one training update: XLA's cost analysis of the lowered update (`mqncqr bench`),
and the matmuls of its jaxpr traced on shapes alone, which leaves JAX's backend unstarted
(the choice of `--batch-devices auto`, made before JAX's CPU devices are created)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from mqncqr.algos.mqn_cqr import penalty_fraction
from mqncqr.data.dataset import Batch
from mqncqr.fast import CPU, PLANS, ExecutionPlan
from mqncqr.fast import reads as fast_reads
from mqncqr.fast.mqn_cqr import penalty_in_prediction, reads_penalty_window
from mqncqr.fractions import sample_fractions
from mqncqr.risk import RiskMeasure, risk_fractions


def plan_of(config) -> ExecutionPlan | None:
    """The execution plan of a config as a CPU runs it (`auto` is `cpu` there; read without
    starting JAX's backend), None for an algorithm without one."""
    if not hasattr(config, "execution"):
        return None
    return CPU if config.execution == "auto" else PLANS[config.execution]


def full_set_update(algo, config):
    """(state, batch, key) -> one update, as the equivalent program without loops or blocks
    over the batch, which a cost count sees whole (a loop body is counted once by XLA, a
    while loop's trip count by nobody)."""
    plan = plan_of(config)
    if plan is None:
        return lambda s, b, k: algo.update(config, s, b, k)
    whole = dataclasses.replace(plan, penalty_by_fraction=False, critic_batch_blocks=1)
    return lambda s, b, k: algo.update(config, s, b, k, plan=whole)


def update_flops(algo, config, state, batch, key) -> float | None:
    """FLOP of one update from XLA's cost analysis of the lowered (unoptimised) program."""
    try:
        lowered = jax.jit(full_set_update(algo, config)).lower(state, batch, key)
        cost = lowered.cost_analysis()
        if isinstance(cost, list | tuple):
            cost = cost[0]
        return float(cost["flops"])
    except Exception:  # cost analysis is best effort across backends
        return None


def penalty_column_flops(config) -> float:
    """FLOP of one fraction's third-layer matmul over the penalty's actions, both critics."""
    actions = 3 * config.num_penalty_actions if config.penalty == "cql" else 1
    return 2 * 2 * config.batch_size * actions * config.hidden**2


def by_fraction_flops(config, plan: ExecutionPlan | None = None) -> float | None:
    """Expected FLOP the by-fraction penalty runs minus those of the full-set program it
    replaces. The loop visits V of the set's N fractions and runs 3 third-layer matmul
    passes on each (forward, two backward: `fast_reads.read_index_reduced` keeps the forward's
    outputs) where the full set runs 3 on all N; the rest of the penalty is the same. 0 when
    the loop is not used, None when V is not known in closed form (the median anchor under
    `count`)."""
    plan = plan_of(config) if plan is None else plan
    if (plan is None or not plan.penalty_by_fraction or config.critic != "mqn"
            or config.penalty in ("none", "location") or penalty_in_prediction(config, plan)):
        return 0.0
    column = penalty_column_flops(config)
    if config.gap_weight == "width":  # tau_c and its grid: all G cells are needed
        n_set = visited = config.grid_size
    elif config.anchor == "bottom":  # index k uniform on 0..N-1 needs k + 1 fractions
        n_set, visited = config.n_quantiles, (config.n_quantiles + 1) / 2
    else:
        return None
    return column * 3 * (visited - n_set)


def window_flops(config, batch_devices: int = 1, draws: int = 512,
                 plan: ExecutionPlan | None = None) -> float:
    """Expected FLOP the actor's low-tail window skips (<= 0; `fast_reads.weighted_sum`,
    which XLA's cost analysis counts at its largest branch, the whole set). Each block of
    states reads the smallest window that holds its weighted columns, so the window's mean
    size is estimated from `draws` blocks of fractions drawn as the update draws them (the
    same functions), the blocks as `mqn_cqr.actor_risk_sum` and `fast.blocks.per_device` make
    them. Per skipped fraction: both critics' third-layer matmul and its input gradient and
    the fraction embedding's layer on every state (the actor's pass differentiates the
    actions only)."""

    risk = RiskMeasure.parse(getattr(config, "risk", "neutral"))
    plan = plan_of(config) if plan is None else plan
    if not (plan is not None and plan.actor_window and risk.low_tail):
        return 0.0
    critic, batch, k = config.critic_net, config.batch_size, config.n_risk_quantiles
    blocks = fast_reads.block_count(batch, k, plan.critic_batch_blocks, width=config.hidden)
    split = batch_devices if batch % (batch_devices * blocks) == 0 else 1
    group = batch // (blocks * split)
    fractions, weights = risk_fractions(critic, risk, jax.random.PRNGKey(0), draws * group, k,
                                        config.fraction_scheme, config.released_cvar_clip)
    if not fast_reads.reads_window(fractions, risk.low_tail):
        return 0.0
    c = critic.column_weights(fractions.tau, weights).reshape(draws, group, k)
    first, last = jax.vmap(fast_reads._column_range)(c)  # [draws] each
    sizes = fast_reads.window_sizes(k)
    mean_size = float(jnp.mean(jnp.asarray(sizes)[fast_reads.window_branch(sizes, first, last)]))
    ensemble, h = 2, config.hidden
    per_fraction = 2.0 * ensemble * batch * (2 * h * h + config.embed_dim * h)
    return per_fraction * (mean_size - k)


def penalty_window_flops(config, draws: int = 256, plan: ExecutionPlan | None = None
                         ) -> float:
    """Expected FLOP the `paper` penalty's window skips (<= 0; `penalty_window`: a switch over
    window sizes, which XLA's cost analysis counts at its largest branch, the whole set).
    The window's mean size is estimated from `draws` updates' fractions and indices, drawn
    as the update draws them (the same functions); each skipped fraction is charged
    `penalty_window_fraction_flops` (phi(tau) is computed for the whole set either way)."""
    plan = plan_of(config) if plan is None else plan
    if not (plan is not None and reads_penalty_window(config, plan)):
        return 0.0
    critic, batch, n = config.critic_net, config.batch_size, config.n_quantiles
    sizes = fast_reads.read_window_sizes(n)

    def size(key):  # one update's window
        pred = sample_fractions(config.fraction_scheme, key, batch, n)
        _, index = penalty_fraction(config, jax.random.fold_in(key, 1), pred, (batch, 1))
        c = critic.offset_weights(jnp.broadcast_to(pred.tau, (batch, n)), index)
        return jnp.asarray(sizes)[fast_reads.read_window(c, sizes)[1]]

    # lax.map, not vmap: under a vmap the window would be the union of the draws'
    mean_size = float(jnp.mean(jax.jit(lambda keys: jax.lax.map(size, keys))(
        jax.random.split(jax.random.PRNGKey(0), draws))))
    return penalty_window_fraction_flops(config) * (mean_size - n)


def penalty_window_fraction_flops(config) -> float:
    """FLOP of one fraction of the `paper` penalty's window: the third-layer matmul over the
    penalty's actions, both critics, its input and weight gradients, and the H -> 1 output
    layer's three."""
    return 3 * penalty_column_flops(config) * (1 + 1 / config.hidden)


def expected_update_flops(algo, config, state, batch, batch_devices: int = 1
                          ) -> tuple[float | None, float | None]:
    """(FLOP of the full-set program, FLOP one update runs on average) of one unvmapped
    `state` and minibatch; None where the cost analysis or the loop's trip count is unknown.

    A lax.map / scan / while body is counted once by the cost analysis, so chunked and
    by-fraction penalties are counted on the equivalent full-set program (the chunks'
    recomputation is not counted; the by-fraction loop's difference is added); so are the
    critic's blocks of the batch, counted as the whole batch at once: the same work, since
    each block's gradient is computed with its value, nothing recomputed. The actor's
    low-tail window and the `paper` penalty's are counted at their expected sizes
    (`window_flops`, `penalty_window_flops`)."""
    full_set = update_flops(algo, config, state, batch, jax.random.PRNGKey(0))
    loop = by_fraction_flops(config)
    if full_set is None or loop is None:
        return full_set, None
    return full_set, (full_set + loop + window_flops(config, batch_devices)
                      + penalty_window_flops(config))


def matmul_flops(jaxpr) -> float:
    """FLOP of the matmuls (`dot_general`, 2 per multiply-add) of a jaxpr: a scan's body
    counted once per iteration, a while loop's once, a cond at its largest branch."""
    total = 0.0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            (contract, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * math.prod(
                lhs[d] for d in contract)
        inner = [matmul_flops(sub) for sub in _sub_jaxprs(eqn.params)]
        if eqn.primitive.name == "cond":
            total += max(inner, default=0.0)
        else:
            total += sum(inner) * (eqn.params["length"] if eqn.primitive.name == "scan" else 1)
    return total


def _sub_jaxprs(params: dict):
    for value in params.values():
        for item in value if isinstance(value, tuple | list) else (value,):
            if hasattr(item, "eqns"):  # a Jaxpr
                yield item
            elif hasattr(item, "jaxpr") and hasattr(item.jaxpr, "eqns"):  # a ClosedJaxpr
                yield item.jaxpr


def update_matmul_flops(algo, config, obs_dim: int, act_dim: int) -> float:
    """Matmul FLOP one update runs on average, from its jaxpr traced on shapes alone, so
    without starting JAX's backend: the CLI chooses the number of CPU devices by it, which
    must be set before. The by-fraction penalty is counted as in `expected_update_flops`
    (its full-set program plus the loop's expected difference; the median anchor, whose
    trip count has no closed form, as the full set); the actor's low-tail window is counted
    at the whole set, as when the device rule's steps were measured."""
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    state = jax.eval_shape(lambda k: algo.init(config, obs_dim, act_dim, k), key)
    b = config.batch_size
    batch = Batch(*(jax.ShapeDtypeStruct(shape, jnp.float32) for shape in (
        (b, obs_dim), (b, act_dim), (b,), (b, obs_dim), (b,))))
    jaxpr = jax.make_jaxpr(full_set_update(algo, config))(state, batch, key)
    return matmul_flops(jaxpr.jaxpr) + (by_fraction_flops(config) or 0.0)
