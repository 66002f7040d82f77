"""Reads of a critic that give :meth:`networks.Critic.quantiles`' numbers faster on a CPU.

Each computes what a plain expression of the critic's quantiles computes, and is tested
against it (tests/test_networks.py, tests/test_fast_equals_plain.py):

* :func:`quantiles_in_blocks` -- ``critic.quantiles`` over blocks of the batch, one after
  the other, so that each block's activations stay in cache;
* :func:`weighted_sum` -- ``sum(quantiles * weights, -1)`` through the smallest window of
  fractions whose column weights are non-zero (a low-tail risk needs the first few);
* :func:`read_index` and :func:`read_index_reduced` -- ``quantiles[..., index]`` of a full
  set, one fraction at a time, visiting only the fractions the index depends on; the reduced
  form computes a penalty's gradient with its value, block of states after block;
* :func:`quantiles_and_read` -- one action's quantiles and M others' read at one index, in
  one pass sharing the fraction features.

Why each pays, and the A/B behind it: docs/performance.md#how-the-training-step-is-built.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

from mqncqr.fast.blocks import merge_blocks, per_device, split_blocks
from mqncqr.fractions import Fractions
from mqncqr.networks import Critic, mqn_offsets

BLOCK_MIN_ROWS = 512  # rows per critic below which a block of the batch is not split further
# activations (rows x hidden width) per critic below which a critic's pass over the batch is
# not split (`width` of block_count): it fits in cache whole, and blocks only add overhead
# (docs/performance.md#block-sums)
BLOCK_MIN_ELEMENTS = 512 * 256


def block_count(batch: int, rows_per_item: int, most: int, min_rows: int | None = None,
                width: int | None = None) -> int:
    """Blocks of a batch evaluated one after the other: the largest divisor of `batch` not
    above `most` that leaves at least `min_rows` rows per block (smaller matmuls lose more to
    overhead than they gain in cache), and, given the layers' `width`, at least
    BLOCK_MIN_ELEMENTS activations per block; at least one block."""
    min_rows = BLOCK_MIN_ROWS if min_rows is None else min_rows
    if width is not None:
        min_rows = max(min_rows, -(-BLOCK_MIN_ELEMENTS // width))
    for blocks in range(min(most, batch), 0, -1):
        if batch % blocks == 0 and (batch // blocks) * rows_per_item >= min_rows:
            return blocks
    return 1



def quantiles_in_blocks(critic: Critic, params, obs, act, fractions: Fractions, most: int):
    """``critic.quantiles`` with the leading batch axis evaluated in up to `most` blocks
    (:func:`block_count`), one after the other: each block's activations stay in cache,
    and under differentiation its forward is recomputed in the backward pass instead of
    stored (`jax.checkpoint`). The same numbers (docs/performance.md#block-sums)."""
    tau = fractions.tau
    lead = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
    blocks = 1
    if most > 1 and lead:
        blocks = block_count(lead[0], math.prod(lead[1:]) * tau.shape[-1], most,
                             width=critic.hidden)
    if blocks == 1:
        return critic.quantiles(params, obs, act, fractions)
    critic.check_readable(fractions)
    obs = jnp.broadcast_to(obs, lead + obs.shape[-1:])
    act = jnp.broadcast_to(act, lead + act.shape[-1:])
    per_item = tau.ndim - 1 == len(lead) and tau.shape[0] == lead[0]
    block = jax.checkpoint(lambda xs: critic._quantiles(
        params, xs[0], xs[1], xs[2] if per_item else tau, fractions.full))
    z = jax.lax.map(block, split_blocks(blocks, (obs, act) + ((tau,) if per_item else ())))
    z = jnp.moveaxis(z, 0, 1)  # [E, blocks, B / blocks, ..., K]
    return merge_blocks(z, axis=1)  # [E, B, ..., K]


def reads_window(fractions: Fractions, window: bool) -> bool:
    """Whether :func:`weighted_sum` with `window` reads these fractions through a window
    (a full set of at least 8) rather than whole."""
    return window and fractions.full and fractions.tau.shape[-1] >= 8


def weighted_sum(critic: Critic, params, obs, act, fractions: Fractions, weights,
                 window: bool = False):
    """sum_k weights_k Z(s, a, tau_k) for every ensemble member (a risk value). obs
    [..., S], act [..., A], fractions and weights [..., K] -> [E, ...].

    The same number as ``sum(quantiles(...) * weights, -1)``. On a full set (`count`), it
    is linear in the columns (the gaps): base * sum_k weights_k + sum_j c_j column_j
    (:meth:`Critic.column_weights`), and a column depends on its own tau_j only. So only the
    columns with c_j != 0 are needed: a CVaR_0.1 weights the cells below 0.1, which
    under the bottom anchor need the first few of 32 columns. It evaluates the smallest
    window of N/8, N/4, N/2 or N consecutive fractions that holds them all (a
    `lax.switch` over the four static sizes; under a vmap over seeds, the window of
    every lane's columns, `_loop_range`), instead of all N, when `window` is set: for
    weights that need few columns (`risk.RiskMeasure.low_tail`). Dense weights would pay
    for the switch and gain nothing (its differentiation keeps every branch's residuals,
    zero where a branch is not taken, docs/performance.md#windowed-reads).
    Differentiable in the parameters and the inputs; through the window, the fractions
    and weights carry no gradient (a risk's are drawn for the update, not learned).
    """
    tau = fractions.tau
    n = tau.shape[-1]
    if not reads_window(fractions, window):
        return jnp.sum(critic.quantiles(params, obs, act, fractions) * weights, axis=-1)
    lead = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
    obs = jnp.broadcast_to(obs, lead + obs.shape[-1:])
    act = jnp.broadcast_to(act, lead + act.shape[-1:])
    c = jax.lax.stop_gradient(critic.column_weights(tau, weights))  # [..., N]
    sizes = window_sizes(n)
    first, branch = read_window(c, sizes)
    module = critic.module

    def columns(m, obs, act, tau):  # -> [..., K]: an MQN's gaps, an IQN's quantiles
        trunk = m.QuantileTrunk_0
        psi = trunk.state_action_features(obs, act)  # [..., H]
        return m.column(trunk.mix(psi[..., None, :], trunk.fraction_features(tau)))

    def window(size):
        def read(params, obs, act, tau, c, first):
            start = jnp.clip(first, 0, n - size)
            tau_w = jax.lax.dynamic_slice_in_dim(tau, start, size, axis=-1)  # [..., size]
            c_w = jax.lax.dynamic_slice_in_dim(c, start, size, axis=-1)
            gaps = jax.vmap(lambda p: module.apply(p, obs, act, tau_w, method=columns))(
                params)  # [E, ..., size]
            return jnp.sum(gaps * c_w, axis=-1)  # [E, ...]
        return read

    total = jax.lax.switch(branch, [window(size) for size in sizes], params, obs, act, tau,
                           c, first)
    if critic.kind == "mqn":
        base = jax.vmap(lambda p: module.apply(p, obs, act, method="base")[..., 0])(params)
        total = total + base * jax.lax.stop_gradient(jnp.sum(weights, axis=-1))
    return total


def read_index(critic: Critic, params, obs, act, tau, index):
    """Z at position `index` of the sorted set tau, for every ensemble member. -> [E, ...].

    The same number as ``quantiles(...)[..., index]`` on a full set, evaluated one fraction
    at a time (:func:`weighted_column_sum`): only the fractions between the first and the
    last with a non-zero weight are visited (under the bottom anchor, j <= index), and the
    largest live activations are one fraction's [..., H] instead of the set's [..., N, H].
    Each visited fraction's features phi(tau_j) are computed inside the loop, so the
    skipped ones are never embedded either.
    """
    inputs = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
    obs = jnp.broadcast_to(obs, inputs + obs.shape[-1:])
    act = jnp.broadcast_to(act, inputs + act.shape[-1:])
    weights = jax.lax.stop_gradient(critic.offset_weights(tau, index))  # [..., N]
    parts = column_parts(critic, )

    def one(p):  # one ensemble member -> [...]
        psi = parts.features(p, obs, act)  # [..., H]
        total = weighted_column_sum(parts.column_at, p, psi, tau, weights)
        if parts.base is not None:
            total = total + parts.base(p, obs, act)
        return total

    return jax.vmap(one)(params)

def quantiles_and_read(critic: Critic, params, obs, act, others, tau, c, first, size: int):
    """Z at a full sorted set for one action, and beside it Z at one position of the same
    set for M other actions, read through a window of `size` fractions, in one pass.

    obs [..., S], act [..., A], others [..., M, A], tau [..., N] sorted, c [..., N]
    (`column_weights` of the position: under the bottom anchor non-zero at j <= index),
    first: an int scalar at or below the first non-zero c of every input. Returns
    (quantiles [E, ..., N], reads [E, ..., M]): the same numbers as ``quantiles`` of the
    1 + M actions at tau, the others' read at the position, when every non-zero c lies in
    the window start..start + size - 1, start = min(first, N - size). The other
    actions' rows are evaluated at the window's fractions only, beside the N rows of
    `act` in one [..., N + M size, H] pass, the fraction features phi(tau) computed once
    for all 1 + M actions (the `paper` penalty's policy action in the prediction's pass:
    its index needs 1 to N of the N fractions, docs/performance.md#windowed-reads).
    """
    n = tau.shape[-1]
    m = others.shape[-2]
    start = jnp.clip(first, 0, n - size)
    c_w = jax.lax.stop_gradient(jax.lax.dynamic_slice_in_dim(c, start, size, axis=-1))
    gap_args = (critic.anchor, critic.gap_weight, critic.gap_scale)

    def evaluate(mod, obs, act, others, tau):
        trunk = mod.QuantileTrunk_0
        actions = jnp.concatenate([act[..., None, :], others], axis=-2)  # [..., 1 + M, A]
        obs = jnp.broadcast_to(obs[..., None, :], actions.shape[:-1] + obs.shape[-1:])
        psi = trunk.state_action_features(obs, actions)  # [..., 1 + M, H]
        phi = trunk.fraction_features(tau)  # [..., N, H]
        phi_w = jax.lax.dynamic_slice_in_dim(phi, start, size, axis=-2)  # [..., size, H]
        rows = psi[..., 1:, None, :] * phi_w[..., None, :, :]  # [..., M, size, H]
        rows = jnp.concatenate([psi[..., 0, None, :] * phi,
                                rows.reshape(rows.shape[:-3] + (m * size, -1))],
                               axis=-2)  # [..., N + M size, H]
        columns = mod.column(trunk.Dense_2(rows))  # [..., N + M size]
        read = columns[..., n:].reshape(columns.shape[:-1] + (m, size))  # [..., M, size]
        if critic.kind == "iqn":
            return columns[..., :n], jnp.sum(read * c_w[..., None, :], axis=-1)
        base = mod.base(obs, actions)[..., 0]  # [..., 1 + M]
        quantiles = base[..., :1] + mqn_offsets(columns[..., :n], tau, *gap_args)
        return quantiles, base[..., 1:] + jnp.sum(read * c_w[..., None, :], axis=-1)

    module = critic.module
    return jax.vmap(lambda p: module.apply(p, obs, act, others, tau, method=evaluate))(
        params)

def read_index_reduced(critic: Critic, params, obs, act, tau, index, reduce, data, blocks: int):
    """sum over the batch of reduce(Z[..., index] of each state's M actions), per member.

    obs [B, S], act [B, M, A], tau [B or 1, 1, N] sorted (1: shared by every state, as
    tau_c's grid), data: arrays [B, ...] that `reduce` reads (never differentiated);
    reduce(z [b, M], data of those b states) -> a scalar that adds up over states (a CQL
    logsumexp, a plain sum). Returns [E]: the same number as summing `reduce` over
    ``read_index(...)`` (tests/test_networks.py), and the same parameter gradient.

    It is computed for a penalty's gradient: the value is a scalar per member, so its
    gradient is computed with it, block of states after block (`blocks` of B / blocks
    states), and the backward pass only scales it by the incoming cotangent. Each block
    stores its visited fractions' third-layer outputs in a buffer that every block reuses,
    and back-propagates them while they are still in cache: 3 matmul passes per visited
    fraction instead of the 4 of :func:`weighted_column_sum`, and none of the blocks'
    residuals are kept for a later backward pass
    (docs/performance.md#the-penalty-read-one-fraction-at-a-time).
    """
    weights = jax.lax.stop_gradient(critic.offset_weights(tau, index))  # [B|1, 1, N]
    parts = column_parts(critic, reduce, blocks)
    return jax.vmap(lambda p: _reduced_read(parts, p, obs, act, tau, weights, data))(params)

def column_parts(critic: Critic, reduce=None, blocks: int = 1) -> _ColumnParts:
    """The stages of one member's read by fraction (for `read_index` and its reduced
    form)."""
    module = critic.module
    return _ColumnParts(
        features=lambda p, o, a: module.apply(
            p, o, a, method=lambda m, o, a: m.QuantileTrunk_0.state_action_features(o, a)),
        base=(lambda p, o, a: module.apply(p, o, a, method="base")[..., 0])
        if critic.kind == "mqn" else None,
        mix=lambda p, s, t: module.apply(
            p, s, t, method=lambda m, s, t: m.QuantileTrunk_0.mix_at(s, t)),
        column=lambda p, y: module.apply(p, y, method=lambda m, y: m.column(y)),
        reduce=reduce, blocks=blocks, hidden=critic.hidden)


def window_sizes(n: int) -> list[int]:
    """The static window sizes of `fast.reads.weighted_sum` on a set of n: N/8, N/4, N/2, N."""
    return sorted({-(-n // parts) for parts in (8, 4, 2, 1)})


def read_window_sizes(n: int) -> list[int]:
    """The static window sizes of `fast.reads.quantiles_and_read` on a set of n: multiples of
    N/8 (a read at index k of the bottom anchor's set needs k + 1 fractions: 18 of 32 on
    average for a uniform index, against 21.5 with `window_sizes`)."""
    step = -(-n // 8)
    return sorted({min(n, step * i) for i in range(1, 9)})


def read_window(c, sizes):
    """(first fraction, index into `sizes` of the smallest window) that holds every non-zero
    column weight of c [..., N], over all inputs; under a vmap (over seeds), of every lane
    (unbatched, so that a `lax.switch` on it stays one branch). Both windows use it:
    `fast.reads.weighted_sum`'s and `fast.reads.quantiles_and_read`'s."""
    first, last = _loop_range(c)
    return first, window_branch(sizes, first, last)


def window_branch(sizes, first, last):
    """Index of the smallest of `sizes` that holds fractions first..last (the smallest when
    none is used: last = first - 1); first and last may be arrays of the same shape."""
    needed = jnp.asarray(last - first + 1)[..., None]  # sizes below it counted: no scan
    return jnp.minimum(jnp.sum(jnp.asarray(sizes) < needed, axis=-1), len(sizes) - 1)


def _column_range(weights):
    """First and last fraction (last axis) with a non-zero weight for any input."""
    used = jnp.any(weights != 0, axis=tuple(range(weights.ndim - 1)))  # [N]
    n = used.shape[0]
    first = jnp.argmax(used)
    last = n - 1 - jnp.argmax(used[::-1])
    return first, jnp.where(jnp.any(used), last, first - 1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def weighted_column_sum(column, params, psi, tau, weights):
    """sum_j weights_j * column(params, psi, tau_j) over the fractions j that carry weight.

    psi [..., H], tau [..., N] and weights [..., N] (neither differentiated) -> [...].
    A `while_loop` visits only the used range of j, so skipped fractions cost nothing, not
    even their fraction features. The backward pass recomputes each visited fraction's
    forward: one more forward pass (4 column matmul passes per fraction instead of 3), but
    every tensor stays the size of one fraction and nothing of size N is carried. (Keeping
    the outputs until a later backward pass never paid, docs/results/penalty_store_probe.json;
    a penalty's gap keeps them for one block at a time instead: `fast.reads.read_index_reduced`.)
    """
    return _column_sum_forward(column, params, psi, tau, weights)


def _column_sum_forward(column, params, psi, tau, weights):
    first, last = _column_range(weights)
    shape = jnp.broadcast_shapes(psi.shape[:-1], weights.shape[:-1])

    def body(state):
        j, total = state
        value = column(params, psi, jnp.take(tau, j, axis=-1))  # [...]
        return j + 1, total + jnp.take(weights, j, axis=-1) * value

    _, total = jax.lax.while_loop(lambda state: state[0] <= last, body,
                                  (first, jnp.zeros(shape, psi.dtype)))
    return total


def _column_sum_fwd(column, params, psi, tau, weights):
    return _column_sum_forward(column, params, psi, tau, weights), (params, psi, tau, weights)


def _column_sum_bwd(column, residuals, cotangent):
    params, psi, tau, weights = residuals
    first, last = _column_range(weights)

    def body(state):
        j, d_params, d_psi = state
        w_j = jnp.take(weights, j, axis=-1)
        tau_j = jnp.take(tau, j, axis=-1)
        _, vjp = jax.vjp(lambda p, s: w_j * column(p, s, tau_j), params, psi)
        g_params, g_psi = vjp(cotangent)
        return j + 1, jax.tree.map(jnp.add, d_params, g_params), d_psi + g_psi

    zeros = lambda tree: jax.tree.map(jnp.zeros_like, tree)  # noqa: E731
    _, d_params, d_psi = jax.lax.while_loop(
        lambda state: state[0] <= last, body, (first, zeros(params), jnp.zeros_like(psi)))
    return d_params, d_psi, jnp.zeros_like(tau), jnp.zeros_like(weights)


weighted_column_sum.defvjp(_column_sum_fwd, _column_sum_bwd)


@dataclasses.dataclass(frozen=True)
class _ColumnParts:
    """The stages of one critic's penalty read (static arguments of `_reduced_read`)."""

    features: object  # (params, obs [b, M, S], act [b, M, A]) -> psi [b, M, H]
    base: object  # (params, obs, act) -> [b, M], or None (IQN)
    mix: object  # (params, psi, tau_j) -> third-layer output y [b, M, H]
    column: object  # (params, y) -> the fraction's column [b, M]
    reduce: object  # (z [b, M], data) -> scalar, or None (`read_index`)
    blocks: int
    hidden: int

    def column_at(self, params, psi, tau_j):  # mix and column: one fraction's column [b, M]
        return self.column(params, self.mix(params, psi, tau_j))


@jax.custom_batching.custom_vmap
def _loop_range(weights):
    """`_column_range` of the weights; under a `vmap` (over seeds), the union of every
    lane's range, unbatched. Fractions outside a lane's own range carry zero weight there and
    add exact zeros to its value and gradient, and an unbatched loop condition spares the
    select that JAX puts on every carried value of a batched one, the kept outputs
    included."""
    return _column_range(weights)


@_loop_range.def_vmap
def _loop_range_vmap(axis_size, in_batched, weights):
    del axis_size
    if not in_batched[0]:
        return _column_range(weights), (False, False)
    first, last = jax.vmap(_column_range)(weights)  # [lanes]
    return (jnp.min(first), jnp.max(last)), (False, False)


def _state_blocks(parts: _ColumnParts, obs, act, tau, weights, data):
    """(the blocks of states to scan over, block -> (obs [b, M, S], act, data, tau, weights))."""
    shared = tau.shape[0] == 1  # one set for every state: embedded once, never split
    xs = split_blocks(parts.blocks, (obs, act, data) + (() if shared else (tau, weights)))

    def unpack(xs):
        o, a, d = xs[:3]
        t, w = (tau, weights) if shared else xs[3:]
        return jnp.broadcast_to(o[:, None, :], a.shape[:2] + o.shape[-1:]), a, d, t, w

    return xs, unpack


def _reduced_read_value(parts: _ColumnParts, params, obs, act, tau, weights, data):
    """The sum of reduce over the blocks, without its gradient (not differentiated)."""
    xs, unpack = _state_blocks(parts, obs, act, tau, weights, data)

    def block(xs):
        o, a, d, t, w = unpack(xs)
        z = _column_sum_forward(parts.column_at, params, parts.features(params, o, a), t, w)
        return parts.reduce(z if parts.base is None else z + parts.base(params, o, a), d)

    return jnp.sum(jax.lax.map(block, xs))


def _reduced_read_with_gradient(parts: _ColumnParts, params, obs, act, tau, weights, data):
    """(sum of reduce over the blocks, its gradient in params), one block after another."""
    b, m = obs.shape[0] // parts.blocks, act.shape[1]
    xs, unpack = _state_blocks(parts, obs, act, tau, weights, data)
    first, last = _loop_range(weights)
    zeros = jax.tree.map(jnp.zeros_like, params)

    def block(carry, xs):
        outputs, grads, total = carry
        o, a, d, t, w = unpack(xs)  # [b, M, S], [b, M, A], ...
        psi, psi_vjp = jax.vjp(lambda p: parts.features(p, o, a), params)  # [b, M, H]

        def forward(state):  # one visited fraction: keep its third-layer output
            j, z, outputs = state
            y = jnp.broadcast_to(parts.mix(params, psi, jnp.take(t, j, axis=-1)), psi.shape)
            outputs = jax.lax.dynamic_update_index_in_dim(outputs, y, j, 0)
            return j + 1, z + jnp.take(w, j, axis=-1) * parts.column(params, y), outputs

        _, z, outputs = jax.lax.while_loop(
            lambda state: state[0] <= last, forward,
            (first, jnp.zeros((b, m), psi.dtype), outputs))
        g_base = zeros
        if parts.base is not None:
            base, base_vjp = jax.vjp(lambda p: parts.base(p, o, a), params)  # [b, M]
            z = z + base
        value, reduce_vjp = jax.vjp(lambda z: parts.reduce(z, d), z)
        (dz,) = reduce_vjp(jnp.ones_like(value))  # [b, M]
        if parts.base is not None:
            (g_base,) = base_vjp(dz)

        def backward(state):  # from the kept output: no forward matmul again
            j, g, g_psi = state
            w_j, t_j = jnp.take(w, j, axis=-1), jnp.take(t, j, axis=-1)
            y = jax.lax.dynamic_index_in_dim(outputs, j, 0, keepdims=False)
            g_column, g_y = jax.vjp(parts.column, params, y)[1](w_j * dz)
            g_mix, g_s = jax.vjp(lambda p, s: parts.mix(p, s, t_j), params, psi)[1](g_y)
            return j + 1, jax.tree.map(lambda *x: x[0] + x[1] + x[2], g, g_column, g_mix), \
                g_psi + g_s

        _, g, g_psi = jax.lax.while_loop(lambda state: state[0] <= last, backward,
                                         (first, zeros, jnp.zeros_like(psi)))
        (g_features,) = psi_vjp(g_psi)
        grads = jax.tree.map(lambda *x: x[0] + x[1] + x[2] + x[3], grads, g, g_base, g_features)
        return (outputs, grads, total + value), None

    outputs = jnp.zeros((tau.shape[-1], b, m, parts.hidden), obs.dtype)  # [N, b, M, H]
    (_, grads, total), _ = jax.lax.scan(block, (outputs, zeros, jnp.zeros((), obs.dtype)), xs)
    return total, grads


def _reduced_read_per_device(read, parts, params, obs, act, tau, weights, data):
    """`read` on each device's states when the batch is split across devices
    (`fast.blocks.per_device`): its outputs are sums over states."""
    shared = tau.shape[0] == 1  # one set for every state: every device reads it whole

    def local(replicated, batched):
        params, *fractions = replicated
        obs, act, data, *per_state = batched
        tau, weights = fractions if shared else per_state
        return read(parts, params, obs, act, tau, weights, data), ()

    fractions = (tau, weights)
    summed, _ = per_device(local, (params, *(fractions if shared else ())),
                           (obs, act, data, *(() if shared else fractions)), parts.blocks)
    return summed


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _reduced_read(parts, params, obs, act, tau, weights, data):
    return _reduced_read_per_device(_reduced_read_value, parts, params, obs, act, tau, weights,
                                    data)


def _reduced_read_fwd(parts, params, obs, act, tau, weights, data):
    return _reduced_read_per_device(_reduced_read_with_gradient, parts, params, obs, act, tau,
                                    weights, data)


def _reduced_read_bwd(parts, grads, cotangent):
    return (jax.tree.map(lambda g: g * cotangent, grads),) + (None,) * 5


_reduced_read.defvjp(_reduced_read_fwd, _reduced_read_bwd)
