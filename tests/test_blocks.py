"""blocks.block_sum: a sum over states computed block by block with its gradient, against
direct autodiff of the whole batch and NumPy."""

from __future__ import annotations

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.fast.blocks import (
    block_sum,
    merge_blocks,
    split_blocks,
)


@settings(max_examples=20, deadline=None)
@given(per_block=st.integers(1, 6), blocks=st.integers(1, 6), axis=st.integers(0, 2))
def test_blocks_are_strided_and_merge_back_in_order(per_block, blocks, axis):
    """Block j holds states j, j + blocks, ... (NumPy slicing), and merge_blocks restores the
    batch's order, with the blocks axis at any position."""
    batch = per_block * blocks
    x = np.arange(batch * 3, dtype=np.float32).reshape(batch, 3)
    split = np.asarray(split_blocks(blocks, jnp.asarray(x)))  # [blocks, per_block, 3]
    assert split.shape == (blocks, per_block, 3)
    for j in range(blocks):
        np.testing.assert_array_equal(split[j], x[j::blocks])
    lead = np.zeros((2,) * axis)  # axes in front of the blocks axis
    moved = np.broadcast_to(split, lead.shape + split.shape)  # [2]*axis + [blocks, b, 3]
    merged = np.asarray(merge_blocks(jnp.asarray(moved), axis=axis))
    np.testing.assert_array_equal(merged, np.broadcast_to(x, lead.shape + x.shape))


def _per_state(params, x, data, scale):
    """sum over states of (tanh(x W) - d)^2 * scale, and the column sums of tanh(x W)."""
    y = jnp.tanh(x @ params["w"] + params["b"])  # [b, K]
    return scale * jnp.sum((y - data) ** 2), {"y_sum": jnp.sum(y, axis=0)}


def _problem(seed, batch):
    rng = np.random.default_rng(seed)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return {"w": f32(3, 4), "b": f32(4)}, f32(batch, 3), f32(batch, 4), 0.7


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), per_block=st.integers(1, 5), blocks=st.integers(1, 6))
def test_block_sum_equals_the_whole_batch_with_its_gradients(seed, per_block, blocks):
    """Value, aux, and the gradients of a nonlinear outer function (so the cotangent is not 1)
    in the parameters (summed) and the per-state inputs (stacked) equal the whole batch's."""
    params, x, d, scale = _problem(seed, per_block * blocks)

    def outer(fn):
        def f(params, x):
            value, aux = fn(params, x)
            return jnp.sin(0.1 * value) + 0.0 * jnp.sum(aux["y_sum"]), (value, aux)
        return jax.value_and_grad(f, argnums=(0, 1), has_aux=True)

    whole = outer(lambda p, x: _per_state(p, x, d, scale))
    blocked = outer(lambda p, x: block_sum(_per_state, blocks, p, x, d, scale))
    (_, (v_ref, aux_ref)), g_ref = jax.jit(whole)(params, x)
    (_, (v, aux)), g = jax.jit(blocked)(params, x)
    # the value itself, in NumPy
    y = np.tanh(x @ params["w"] + params["b"])
    np.testing.assert_allclose(v, scale * np.sum((y - d) ** 2), rtol=1e-5)
    np.testing.assert_allclose(aux["y_sum"], y.sum(axis=0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(v, v_ref, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g), strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
    # d/dx of a sum over states: each state's own row, 2 scale (y - d) (1 - y^2) W^T
    dx = (0.2 * scale * np.cos(0.1 * v_ref)) * ((y - d) * (1 - y**2)) @ params["w"].T
    np.testing.assert_allclose(g[1], dx, rtol=1e-4, atol=1e-5)


def test_block_sum_under_a_vmap_equals_each_lane_alone():
    """A vmap over parameter sets, inputs and data (the seeds of a vmapped run) gives each
    lane's own value and gradients."""
    lanes = [_problem(seed, 12) for seed in (5, 6)]
    params, x, d = (jax.tree.map(lambda *leaves: jnp.stack(leaves), *[lane[i] for lane in lanes])
                    for i in range(3))
    grad = jax.value_and_grad(
        lambda p, x, d: block_sum(_per_state, 3, p, x, d, 0.7)[0] ** 2, argnums=(0, 1))
    batched = jax.jit(jax.vmap(grad))(params, x, d)
    for lane in range(2):
        alone = jax.jit(grad)(*lanes[lane][:3])
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(b[lane], a, rtol=1e-5, atol=1e-5)


def _per_state_branch(params, x, data, scale, branch):
    """_per_state with a static branch: the first branch + 1 of the K outputs."""
    y = jnp.tanh(x @ params["w"][:, :branch + 1] + params["b"][:branch + 1])  # [b, branch + 1]
    return scale * jnp.sum((y - data[:, :branch + 1]) ** 2), {"y_sum": jnp.sum(y)}


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), blocks=st.sampled_from([1, 3]))
def test_block_sum_with_branches_equals_the_chosen_branch_alone(seed, blocks):
    """With `branch` = (index, 4), the value, aux and gradients are those of the static
    branch `index` alone, for every index (one compiled program), and under a vmap over
    lanes that share the index, each lane's own; the blocked form runs the branches as one
    `cond` inside its scan."""
    params, x, d, scale = _problem(seed, 12)

    def grad_of(fn):
        return jax.value_and_grad(lambda p, x: jnp.sin(0.1 * fn(p, x)[0]), argnums=(0, 1))

    chosen = jax.jit(lambda p, x, i: grad_of(lambda p, x: block_sum(
        _per_state_branch, blocks, p, x, d, scale, (i, 4)))(p, x))
    for index in range(4):
        alone = jax.jit(grad_of(lambda p, x, i=index: _per_state_branch(p, x, d, scale, i)))(
            params, x)
        for a, b in zip(jax.tree.leaves(alone),
                        jax.tree.leaves(chosen(params, x, jnp.asarray(index))), strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
    lanes = jax.tree.map(lambda a: jnp.stack([a, 2 * a]), (params, x))
    together = jax.jit(jax.vmap(chosen, in_axes=(0, 0, None)))(*lanes, jnp.asarray(2))
    for lane in range(2):
        alone = chosen(*jax.tree.map(lambda a, lane=lane: a[lane], lanes), jnp.asarray(2))
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(together), strict=True):
            np.testing.assert_allclose(b[lane], a, rtol=1e-5, atol=1e-5)
    jaxpr = str(jax.make_jaxpr(chosen)(params, x, jnp.asarray(0)))
    assert "cond[" in jaxpr and ("scan[" in jaxpr) == (blocks > 1)


def test_data_shared_and_aux_carry_no_gradient_with_or_without_blocks():
    """Only params and inputs are differentiated, in one block as in several."""
    params, x, d, _ = _problem(7, 6)

    def through(blocks):
        def f(d, scale):
            value, aux = block_sum(_per_state, blocks, params, x, d, scale)
            return value + jnp.sum(aux["y_sum"])
        return jax.grad(f, argnums=(0, 1))(d, jnp.asarray(0.7))

    for blocks in (1, 3):
        g_data, g_scale = through(blocks)
        assert not np.any(np.asarray(g_data)) and float(g_scale) == 0.0, blocks
