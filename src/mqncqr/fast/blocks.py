"""A loss that is a sum over states, computed with its gradient one block of states at a time.

Autodiff of a whole-batch pass keeps every activation of the batch for the backward pass;
on a CPU those are tens of MB, past the cache, and the backward pass reads them back from
memory. When the loss is a sum over states (a quantile loss, an actor's risk), each block's
value and gradient can be computed together while its activations are in cache, and only
the summed gradient is kept. :func:`block_sum` does that under a custom VJP: its backward
pass scales the stored gradient by the incoming cotangent. (The penalty's gap does the same
inside its by-fraction loop: `fast.reads.read_index_reduced`.)
"""

from __future__ import annotations

import contextlib
import contextvars
import functools

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec

# the mesh a minibatch is split across while the training step is traced (`batch_split`)
_BATCH_MESH = contextvars.ContextVar("mqncqr_batch_mesh", default=None)

@contextlib.contextmanager
def batch_split(mesh):
    """While tracing inside it, the blocked passes (:func:`block_sum`, the by-fraction
    penalty's `fast.reads.read_index_reduced`) run on each device's share of a batch
    split across `mesh`'s "batch" axis (None: one device), through :func:`per_device`, with
    one sum across devices at the end: left to XLA's partitioner, their scans would sum the
    gradients across devices at every block, and each such sum makes the faster device
    wait."""
    token = _BATCH_MESH.set(mesh)
    try:
        yield
    finally:
        _BATCH_MESH.reset(token)


def per_device(local, replicated, batched, blocks: int):
    """local(replicated, batched) -> (summed, stacked), on each device's rows of `batched`
    (leading batch axis) under :func:`batch_split`: `summed` is then summed across the
    devices, `stacked` is put back in the batch's order. Without a mesh, or when the batch
    does not split into devices x blocks evenly, it is local on the whole batch."""
    mesh = _BATCH_MESH.get()
    if mesh is None:
        return local(replicated, batched)
    rows = jax.tree.leaves(batched)[0].shape[0]
    if rows % (mesh.devices.size * blocks):
        return local(replicated, batched)

    def on_device(replicated, batched):
        summed, stacked = local(replicated, batched)
        return jax.lax.psum(summed, "batch"), stacked

    return jax.shard_map(on_device, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec("batch")),
                         out_specs=(PartitionSpec(), PartitionSpec("batch")),
                         check_vma=False)(replicated, batched)


def split_blocks(blocks: int, tree):
    """Leading batch axis [B, ...] -> [blocks, B / blocks, ...], leaf by leaf.

    Block j holds states j, j + blocks, j + 2 blocks, ...: strided, so that a batch split
    into contiguous parts across devices (`RunArgs.batch_devices`) splits
    every block the same way, and each device scans over its own share of every block.
    """
    return jax.tree.map(lambda x: jnp.swapaxes(
        x.reshape((x.shape[0] // blocks, blocks) + x.shape[1:]), 0, 1), tree)


def merge_blocks(tree, axis: int = 0):
    """The inverse of :func:`split_blocks` on axes (axis, axis + 1): [..., blocks, b, ...] ->
    [..., blocks * b, ...] in the batch's order, leaf by leaf."""
    def merge(x):
        x = jnp.swapaxes(x, axis, axis + 1)  # [..., b, blocks, ...]
        return x.reshape(x.shape[:axis] + (-1,) + x.shape[axis + 2:])
    return jax.tree.map(merge, tree)


def _sum_blocks(tree):
    return jax.tree.map(lambda x: jnp.sum(x, axis=0), tree)


def block_sum(fn, blocks: int, params, inputs, data, shared=(), branch=None):
    """sum over blocks of fn(params, inputs_b, data_b, shared) = (value, aux), and its gradient.

    fn(params, inputs of b states, data of those states, shared) -> (a scalar value that adds
    up over states, aux: a pytree of arrays that add up over states too, for logs). `inputs`
    and `data` are pytrees of arrays with a leading batch axis B (divisible by `blocks`);
    `shared` holds arrays every block reads whole. Only `params` and `inputs` are
    differentiated: `data`, `shared` and aux carry no gradient, whatever they hold. fn must
    not close over traced arrays (pass them in `shared`). Returns (value, aux), the same
    numbers as one call of fn on the whole batch when fn is a sum over its states
    (tests/test_blocks.py).

    With `blocks` > 1 and under reverse-mode differentiation (grad, vjp; not jvp), the value's
    gradient is computed with it, block after block (a `lax.scan`): parameter gradients are
    summed, input gradients are stacked back to [B, ...]. With 1 block it is fn itself.

    branch: None, or (index, count): fn takes a static keyword `branch` in range(count) (a
    choice of static shapes, such as a window's size), and every block runs branch `index`
    (an int32 scalar). With blocks, each block's value and gradient are computed together
    inside one `lax.switch`, the switch outside the differentiation: differentiating through
    a switch would keep every branch's residuals, zeros where a branch is not taken. The
    index should not be batched under a vmap (over seeds), where a switch on a batched index
    runs every branch (`fast.reads.read_window` gives the lanes' union).
    """
    data, shared = jax.lax.stop_gradient((data, shared))
    fns = ((fn,) if branch is None else
           tuple(functools.partial(fn, branch=i) for i in range(branch[1])))
    index = jnp.asarray(0 if branch is None else branch[0], jnp.int32)
    if blocks == 1:
        value, aux = _switch(fns, index, params, inputs, data, shared)
        return value, jax.lax.stop_gradient(aux)
    return _block_sum(fns, blocks, params, inputs, data, (shared, index))


def _switch(fns, index, *args):
    """fns[index](*args): the one function itself, or a `lax.switch` over several."""
    return fns[0](*args) if len(fns) == 1 else jax.lax.switch(index, fns, *args)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _block_sum(fns, blocks, params, inputs, data, shared):
    def local(replicated, batched):
        params, (shared, index) = replicated
        value, aux = jax.lax.map(lambda xs: _switch(fns, index, params, xs[0], xs[1], shared),
                                 split_blocks(blocks, batched))
        return (jnp.sum(value), _sum_blocks(aux)), ()

    (value, aux), _ = per_device(local, (params, shared), (inputs, data), blocks)
    return value, jax.lax.stop_gradient(aux)


def _block_sum_fwd(fns, blocks, params, inputs, data, shared):
    value_and_grads = tuple(jax.value_and_grad(fn, argnums=(0, 1), has_aux=True) for fn in fns)

    def local(replicated, batched):
        params, (shared, index) = replicated

        def block(carry, xs):
            value, aux, d_params = carry
            (v, a), (g_params, g_inputs) = _switch(value_and_grads, index, params, xs[0],
                                                   xs[1], shared)
            carry = (value + v, jax.tree.map(jnp.add, aux, a),
                     jax.tree.map(jnp.add, d_params, g_params))
            return carry, g_inputs

        xs = split_blocks(blocks, batched)
        first = jax.tree.map(lambda x: x[0], xs)
        value_aux = jax.eval_shape(lambda p, x: fns[0](p, x[0], x[1], shared), params, first)
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), value_aux) + (
            jax.tree.map(jnp.zeros_like, params),)
        summed, d_inputs = jax.lax.scan(block, zeros, xs)
        return summed, merge_blocks(d_inputs)

    (value, aux, d_params), d_inputs = per_device(local, (params, shared), (inputs, data),
                                                  blocks)
    return (value, jax.lax.stop_gradient(aux)), (d_params, d_inputs)


def _block_sum_bwd(fns, blocks, grads, cotangents):
    del fns, blocks
    d_value = cotangents[0]  # aux carries no gradient
    d_params, d_inputs = jax.tree.map(lambda g: g * d_value, grads)
    return d_params, d_inputs, None, None


_block_sum.defvjp(_block_sum_fwd, _block_sum_bwd)
