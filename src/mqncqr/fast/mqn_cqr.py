"""MQN-CQR's critic loss and actor risk under a fast :class:`ExecutionPlan`.

`algos/mqn_cqr.py` is the reference: the critic's quantiles read whole, the losses written
as the paper writes them. This module computes the same values and gradients
(tests/test_fast_equals_plain.py) with the reads of `fast.reads` and the block sums of
`fast.blocks`: the penalty read one fraction at a time, the `paper` penalty read in the
prediction's own pass, the prediction's loss and the actor's risk summed block by block with
their gradients (docs/performance.md#how-the-training-step-is-built).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mqncqr.data.dataset import Batch
from mqncqr.fast import ExecutionPlan
from mqncqr.fast.blocks import block_sum, merge_blocks, split_blocks
from mqncqr.fast.reads import (
    block_count,
    quantiles_and_read,
    quantiles_in_blocks,
    read_index,
    read_index_reduced,
    read_window,
    read_window_sizes,
    weighted_sum,
)
from mqncqr.fractions import Fractions
from mqncqr.losses import (
    conservative_term,
    cql_ood_logsumexp,
    location_gap,
    penalty_loss,
    quantile_huber_loss,
)
from mqncqr.networks import Critic
from mqncqr.risk import RiskMeasure


def _by_fraction_reading(config, plan: ExecutionPlan, critic: Critic, fractions: Fractions,
                         index, batch: int, m: int):
    """(fractions of a full sorted set, index into it, blocks of the batch) for reading the
    penalty one fraction at a time, or None when `penalty_by_fraction` does not apply."""
    if not (plan.penalty_by_fraction and config.critic == "mqn"):
        return None
    tau = fractions.tau
    if not fractions.full:  # `width`: tau_c through the grid between the anchor and it
        tau, index = critic.grid_union(tau)
        index = index[..., 0]
    return tau, index, block_count(batch, m, plan.penalty_batch_blocks)


def penalty_values(config, plan: ExecutionPlan, critic: Critic, params, obs, ood_action,
                   fractions: Fractions, index):
    """Z_k(s, a_m, tau_c) of every sampled action. obs [B, S], ood_action [B, M, A] -> [E, B, M].

    The penalty is where the update's activations are largest ([E, B, M, N, H] under
    `count`). An index of a full set is read one fraction at a time when
    `penalty_by_fraction` is on (:func:`fast.reads.read_index`).
    """
    batch, m = ood_action.shape[:2]
    if by_fraction := _by_fraction_reading(config, plan, critic, fractions, index, batch, m):
        tau, index, blocks = by_fraction
        shared = tau.shape[0] == 1  # one set for every state (tau_c's grid): embedded once
        blocked = split_blocks(blocks, (obs, ood_action) + (() if shared else (tau,)))
        values = jax.lax.map(lambda xs: read_index(
            critic, params, xs[0][:, None, :], xs[1], tau if shared else xs[2], index),
            blocked)  # [blocks, E, B/blocks, M]
        return merge_blocks(jnp.moveaxis(values, 0, 1), axis=1)  # [E, B, M]
    return critic.quantiles(params, obs[:, None, :], ood_action, fractions)[..., index]


def penalty_ood_terms(config, plan: ExecutionPlan, critic: Critic, params, obs, ood_action,
                      ood_logq, fractions: Fractions, index):
    """The sampled actions' term of each critic's gap (`penalty_gaps` without its data term).

    `cql`: E_s[logsumexp_m (Z_k(s, a_m, tau_c) - log q(a_m))]; `paper`: the mean of
    Z_k(s, a, tau_c). -> [E]. With `penalty_by_fraction` on an MQN it is read by
    :func:`fast.reads.read_index_reduced`, which computes its gradient with it, block by block
    (the same numbers as `penalty_values`, tests/test_fast_equals_plain.py).
    """
    batch, m = ood_action.shape[:2]
    if config.penalty == "cql":
        per_state = cql_ood_logsumexp  # (z [..., M], log q [..., M]) -> [...]
    else:
        per_state = lambda z, log_q: jnp.mean(z, axis=-1)  # noqa: E731
    if by_fraction := _by_fraction_reading(config, plan, critic, fractions, index, batch, m):
        tau, index, blocks = by_fraction
        total = read_index_reduced(
            critic, params, obs, ood_action, tau, index,
            lambda z, log_q: jnp.sum(per_state(z, log_q)), ood_logq, blocks)  # [E]
        return total / batch
    z_ood = penalty_values(config, plan, critic, params, obs, ood_action, fractions, index)
    return jnp.mean(per_state(z_ood, ood_logq), axis=1)  # [E, B, M] -> [E]


def penalty_in_prediction(config, plan: ExecutionPlan) -> bool:
    """Whether the `paper` penalty is read in the prediction's own pass (the field
    `penalty_in_prediction`): under `count` its fractions are the prediction's set, and it
    reads one action per state, so its rows cost no more than the dataset action's."""
    return (plan.penalty_in_prediction and config.penalty == "paper"
            and config.critic == "mqn" and config.gap_weight == "count")


def reads_penalty_window(config, plan: ExecutionPlan) -> bool:
    """Whether `prediction_terms` reads the penalty's actions through a window of the set
    (the field `penalty_window`, with `penalty_in_prediction`, on a set of at least 8)."""
    return penalty_in_prediction(config, plan) and plan.penalty_window and config.n_quantiles >= 8


def gap_weight_in_loss(config, log_alpha_prime):
    """d(critic loss) / d(gap_k) of the `cql` penalty, the same for every k: its conservative
    term is linear in the gaps (w alpha' with the Lagrange multiplier, w without it). Taken
    from `conservative_term` itself; 0 for the other penalties, whose gaps have no data term."""
    if config.penalty != "cql":
        return jnp.asarray(0.0)
    slope = jax.grad(lambda gaps: conservative_term(gaps, log_alpha_prime, config.min_z_weight,
                                                    config.lagrange_threshold))
    return jax.lax.stop_gradient(slope(jnp.zeros(1))[0])


def prediction_terms(config, plan: ExecutionPlan, critic: Critic, params, obs, act,
                     pred: Fractions, target, target_weights, data_weight, penalty=None):
    """The critic loss's terms that read Z at the dataset actions, and their gradient.

    Returns (sum_k qr_k - data_weight * sum_k data_k + w * sum_k ood_k, qr [E], data [E],
    ood [E]): qr_k the quantile Huber loss of critic k (eq. 18-20), data_k the mean of its
    Z(s, a, tau_i), the `cql` gap's second term. The first is the one to differentiate (the
    others are values only). obs [B, S], act [B, A], pred [B, N], target and target_weights
    [B, N'] (constants), data_weight: `gap_weight_in_loss` (0 unless `cql`).

    penalty: None (ood = 0), or (actions [B, M, A], index, w) of a penalty read at the
    prediction's own fractions (`penalty_in_prediction`): ood_k is the mean over states and
    actions of Z_k(s, a_m, tau_index), evaluated in the same pass as the dataset actions, the
    fraction features phi(tau_i) computed once for all 1 + M actions of a state; with
    `penalty_window`, the M actions only at the window of fractions the index needs
    (`fast.reads.quantiles_and_read`, one branch per window size).

    With `critic_batch_blocks` > 1, it is a sum over blocks of states computed with its
    gradient block by block (`fast.blocks.block_sum`), each block's activations back-propagated
    while in cache: the same numbers as the whole batch (tests/test_fast_equals_plain.py).
    """
    batch, n = obs.shape[0], pred.tau.shape[-1]
    ood_action, index, ood_weight = (None, 0, 0.0) if penalty is None else penalty
    m = 0 if ood_action is None else ood_action.shape[1]
    # 1 + M actions per state: (1 + M) times the blocks, so that each holds as many rows as
    # the prediction alone and stays in cache (docs/performance.md#windowed-reads);
    # 1 stays the whole batch
    most = plan.critic_batch_blocks * (1 + m) if plan.critic_batch_blocks > 1 else 1
    blocks = block_count(batch, n * (1 + m), most, width=config.hidden)

    # the penalty action through a window of the set (`penalty_window`): one branch per size
    window = penalty is not None and reads_penalty_window(config, plan)
    sizes = read_window_sizes(n)
    c = first = size_index = None
    if window:
        c = jax.lax.stop_gradient(critic.offset_weights(
            jnp.broadcast_to(pred.tau, (batch, n)), index))  # [B, N]
        first, size_index = read_window(c, sizes)

    def terms(params, _, data, shared, branch=None):  # b states -> their share of the sums
        o, a, tau, widths, y, y_weights, a_ood, c = data
        data_weight, index, ood_weight, first = shared
        if a_ood is None:
            z = critic.quantiles(params, o, a, Fractions(tau, widths, pred.full))  # [E, b, N]
            ood = jnp.zeros(z.shape[0])
        elif branch is not None:  # the dataset action's N rows and M x window the others'
            z, z_ood = quantiles_and_read(critic, params, o, a, a_ood, tau, c, first,
                                          sizes[branch])  # [E, b, N], [E, b, M]
            ood = jnp.sum(z_ood, axis=(1, 2)) / (batch * m)  # [E]
        else:  # all 1 + M actions of a state in one pass, sharing phi(tau_i)
            actions = jnp.concatenate([a[:, None, :], a_ood], axis=1)  # [b, 1 + M, A]
            z_all = critic.quantiles(params, o[:, None, :], actions, Fractions(
                tau[:, None, :], widths[:, None, :], pred.full))  # [E, b, 1 + M, N]
            z = z_all[:, :, 0]  # [E, b, N]
            ood = jnp.sum(jnp.take(z_all[:, :, 1:], index, axis=-1), axis=(1, 2)) / (
                batch * m)  # [E]
        share = o.shape[0] / batch
        qr = share * jax.vmap(lambda zk: quantile_huber_loss(
            zk, tau, y, y_weights, config.kappa))(z)  # [E]
        data_term = jnp.sum(z, axis=(1, 2)) / (batch * n)  # [E]
        value = jnp.sum(qr) - data_weight * jnp.sum(data_term) + ood_weight * jnp.sum(ood)
        return value, (qr, data_term, ood)

    data = (obs, act, jnp.broadcast_to(pred.tau, (batch, n)),
            jnp.broadcast_to(pred.widths, (batch, n)), target,
            jnp.broadcast_to(target_weights, target.shape), ood_action, c)
    shared = (data_weight, jnp.asarray(index), jnp.asarray(ood_weight), first)
    value, (qr, data_term, ood) = block_sum(terms, blocks, params, (), data, shared,
                                            (size_index, len(sizes)) if window else None)
    return value, qr, data_term, ood


def actor_risk_sum(config, plan: ExecutionPlan, critic: Critic, critic_params, obs, action,
                   fractions: Fractions, weights):
    """sum over states of min_k rho(Z_k(s, a)) (the actor's objective, eq. 21), differentiable
    in the actions. obs [B, S], action [B, A], fractions and weights [B, K] (`risk_fractions`).

    With `critic_batch_blocks` > 1 its gradient in the actions is computed with it, one block
    of states at a time (`fast.blocks.block_sum`); the same numbers as the whole batch. For a
    low-tail risk (`RiskMeasure.low_tail`) each block reads only the fractions its weights
    need (`fast.reads.weighted_sum`).
    """
    batch, k = obs.shape[0], fractions.tau.shape[-1]
    low_tail = RiskMeasure.parse(config.risk).low_tail

    def risk_sum(_, action, data, critic_params):  # b states -> their sum
        o, tau, widths, w = data
        values = weighted_sum(critic, critic_params, o, action,
                              Fractions(tau, widths, fractions.full), w,
                              window=low_tail and plan.actor_window)  # [E, b]
        return jnp.sum(jnp.min(values, axis=0)), ()

    data = (obs,) + tuple(jnp.broadcast_to(x, (batch, k))
                          for x in (fractions.tau, fractions.widths, weights))
    blocks = block_count(batch, k, plan.critic_batch_blocks, width=config.hidden)
    return block_sum(risk_sum, blocks, (), action, data, critic_params)[0]


def critic_loss(critic_params, config, plan: ExecutionPlan, batch: Batch, pred: Fractions,
                target, target_weights, ood: tuple, log_alpha_prime):
    """`algos.mqn_cqr.critic_loss` under `plan`: the same value and gradient, computed with
    the reads above. -> (loss, (mean qr, gaps [E])).

    The conservative term is linear in the gaps with the same weight on each
    (`gap_weight_in_loss`), so the `cql` gap's data term, whose Z values are the
    prediction's, is differentiated inside `prediction_terms` (block by block) and enters the
    gaps here as a value only; so does the whole `paper` gap when `penalty_in_prediction`
    reads it in the same pass.
    """
    critic = config.critic_net
    ood_action, ood_logq, ood_fractions, ood_index = ood
    data_weight = gap_weight_in_loss(config, log_alpha_prime)  # 0 unless `cql`
    fused = penalty_in_prediction(config, plan)
    with jax.named_scope("prediction"):
        prediction, qr, data_term, ood_term = prediction_terms(
            config, plan, critic, critic_params, batch.obs, batch.actions, pred, target,
            target_weights, data_weight,
            (ood_action, ood_index, config.min_z_weight) if fused else None)
    gaps = jnp.zeros(qr.shape[0])
    with jax.named_scope("penalty"):
        if fused:  # eq. 15, its value only: its gradient is in `prediction`
            gaps = jax.lax.stop_gradient(ood_term)
        elif config.penalty == "location":
            b_ood = critic.base_values(critic_params, batch.obs[:, None, :], ood_action)
            b_data = critic.base_values(critic_params, batch.obs, batch.actions)
            gaps = jax.vmap(location_gap, in_axes=(0, None, 0))(b_ood, ood_logq, b_data)
        elif config.penalty != "none":
            gaps = penalty_ood_terms(config, plan, critic, critic_params, batch.obs,
                                     ood_action, ood_logq, ood_fractions, ood_index)  # [E]
            if config.penalty == "cql":  # the data term's gradient: in `prediction`
                gaps = gaps - jax.lax.stop_gradient(data_term)
    penalty = penalty_loss(config.penalty, gaps, log_alpha_prime, config.min_z_weight,
                           config.lagrange_threshold)
    # the value sum_k qr_k + penalty, the gradient of `prediction` + penalty
    loss = jnp.sum(qr) + penalty + (prediction - jax.lax.stop_gradient(prediction))
    return loss, (jnp.mean(qr), gaps)


def target_quantiles(plan: ExecutionPlan, critic: Critic, params, obs, act, fractions):
    """The TD target's Z, read in blocks of the batch (`reads.quantiles_in_blocks`)."""
    return quantiles_in_blocks(critic, params, obs, act, fractions, plan.critic_batch_blocks)
