"""blocks.block_sum: a sum over states computed block by block with its gradient, against
direct autodiff of the whole batch and NumPy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.blocks import block_sum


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
    """A vmap over parameter sets (the seeds of a vmapped run) gives each lane's own result."""
    params, x, d, scale = _problem(5, 12)
    params = jax.tree.map(lambda p: jnp.asarray(np.stack([p, p + 0.5])), params)
    grad = jax.grad(lambda p: block_sum(_per_state, 3, p, x, d, scale)[0] ** 2)
    lanes = jax.jit(jax.vmap(grad))(params)
    for lane in range(2):
        alone = jax.jit(grad)(jax.tree.map(lambda p, lane=lane: p[lane], params))
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(lanes), strict=True):
            np.testing.assert_allclose(b[lane], a, rtol=1e-5, atol=1e-6)
