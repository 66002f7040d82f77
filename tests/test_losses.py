"""Quantile Huber loss (eq. 18-20) and conservative penalties (eq. 15, CQL(H)) against NumPy
loops."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.losses import (
    conservative_term,
    cql_gap,
    huber,
    lagrange_alpha,
    lagrange_loss,
    quantile_huber_loss,
    quantile_huber_per_row,
)

SEEDS = st.integers(0, 2**31 - 1)
KAPPAS = st.sampled_from([0.3, 1.0, 2.5])
B, N, NT, M = 3, 4, 5, 6


def _huber_ref(d, kappa):
    return 0.5 * d * d if abs(d) <= kappa else kappa * (abs(d) - 0.5 * kappa)


def _qr_reference(z, tau, y, w, kappa):
    """Eq. 18-20 with loops: mean over b and i of sum_j w_j |tau_i - 1{d<0}| L(d) / kappa."""
    total = 0.0
    for b in range(z.shape[0]):
        for i in range(z.shape[1]):
            for j in range(y.shape[1]):
                d = y[b, j] - z[b, i]  # delta_ij = y_j - Z_i
                total += w[b, j] * abs(tau[b, i] - (1.0 if d < 0 else 0.0)) * _huber_ref(
                    d, kappa) / kappa
    return total / (z.shape[0] * z.shape[1])


def _qr_inputs(seed, spread):
    rng = np.random.default_rng(seed)
    z = (spread * rng.standard_normal((B, N))).astype(np.float32)
    tau = np.sort(rng.uniform(size=(B, N)), -1).astype(np.float32)
    y = (spread * rng.standard_normal((B, NT))).astype(np.float32)
    w = rng.uniform(0.1, 1.0, (B, NT))
    w = (w / w.sum(-1, keepdims=True)).astype(np.float32)
    return z, tau, y, w


@settings(max_examples=30, deadline=None)
@given(seed=SEEDS, kappa=KAPPAS, spread=st.sampled_from([0.1, 1.0, 5.0]))
def test_quantile_huber_loss_matches_double_loop(seed, kappa, spread):
    z, tau, y, w = _qr_inputs(seed, spread)
    got = float(quantile_huber_loss(z, tau, y, w, kappa))
    ref = _qr_reference(z.astype(np.float64), tau, y.astype(np.float64), w, kappa)
    assert got == pytest.approx(ref, rel=1e-4, abs=1e-6)


@settings(max_examples=20, deadline=None)
@given(seed=SEEDS, kappa=KAPPAS)
def test_quantile_huber_per_row_is_each_rows_loss(seed, kappa):
    """Row b's loss is the double loop on that row alone; their mean is the batch loss."""
    z, tau, y, w = _qr_inputs(seed, 2.0)
    rows = np.asarray(quantile_huber_per_row(z, tau, y, w, kappa))
    for b in range(B):
        ref = _qr_reference(z[b:b + 1].astype(np.float64), tau[b:b + 1],
                            y[b:b + 1].astype(np.float64), w[b:b + 1], kappa)
        assert rows[b] == pytest.approx(ref, rel=1e-4, abs=1e-6)
    assert float(np.mean(rows)) == pytest.approx(float(quantile_huber_loss(z, tau, y, w, kappa)),
                                                 rel=1e-6)


def test_indicator_convention():
    """One prediction above the target (delta < 0) weighs 1 - tau; below it weighs tau."""
    tau = np.array([[0.2]], np.float32)
    w = np.ones((1, 1), np.float32)
    below = float(quantile_huber_loss(np.array([[0.0]]), tau, np.array([[3.0]]), w, 1.0))
    above = float(quantile_huber_loss(np.array([[3.0]]), tau, np.array([[0.0]]), w, 1.0))
    assert below == pytest.approx(0.2 * (3.0 - 0.5))  # delta = +3: |0.2 - 0| * L(3)
    assert above == pytest.approx(0.8 * (3.0 - 0.5))  # delta = -3: |0.2 - 1| * L(-3)


@settings(max_examples=25, deadline=None)
@given(seed=SEEDS, kappa=KAPPAS)
def test_gradients_flow_into_the_prediction_only(seed, kappa):
    z, tau, y, w = _qr_inputs(seed, 2.0)
    grad_z, grad_y = jax.grad(quantile_huber_loss, argnums=(0, 2))(z, tau, y, w, kappa)
    np.testing.assert_array_equal(np.asarray(grad_y), 0.0)  # the target is a constant
    # d/dZ_i of the loss, from the closed form of the Huber derivative
    d = y[:, None, :].astype(np.float64) - z[:, :, None]
    dhuber = np.clip(d, -kappa, kappa)
    weight = np.abs(tau[:, :, None] - (d < 0)) * w[:, None, :]
    ref = -np.sum(weight * dhuber / kappa, -1) / (B * N)
    np.testing.assert_allclose(np.asarray(grad_z), ref, rtol=1e-4, atol=1e-6)


def test_huber():
    d = np.linspace(-4, 4, 81)
    for kappa in (0.5, 1.0, 3.0):
        ref = [_huber_ref(x, kappa) for x in d]
        np.testing.assert_allclose(np.asarray(huber(jnp.asarray(d), kappa)), ref, rtol=1e-5,
                                   atol=1e-6)


# ---------------------------------------------------------------------------------------------
# CQL(H) gap
# ---------------------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(seed=SEEDS, scale=st.sampled_from([0.1, 1.0, 30.0]))
def test_cql_gap_matches_numpy(seed, scale):
    rng = np.random.default_rng(seed)
    z_ood = (scale * rng.standard_normal((B, M))).astype(np.float32)
    log_q = rng.uniform(-3, 1, (B, M)).astype(np.float32)
    z_data = (scale * rng.standard_normal((B, N))).astype(np.float32)
    x = z_ood.astype(np.float64) - log_q
    top = x.max(-1, keepdims=True)
    lse = (top + np.log(np.exp(x - top).sum(-1, keepdims=True)))[:, 0]
    ref = lse.mean() - z_data.astype(np.float64).mean()
    got = float(cql_gap(z_ood, log_q, z_data))
    assert got == pytest.approx(ref, rel=1e-5, abs=1e-4 * scale)
    # gradients: softmax over the sampled actions, -1/(B N) on the data, none into log q
    g_ood, g_q, g_data = jax.grad(cql_gap, argnums=(0, 1, 2))(z_ood, log_q, z_data)
    soft = np.exp(x - lse[:, None]) / B
    np.testing.assert_allclose(np.asarray(g_ood), soft, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(g_q), 0.0)
    np.testing.assert_allclose(np.asarray(g_data), -1.0 / (B * N), rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# Lagrange multiplier and the conservative term
# ---------------------------------------------------------------------------------------------


def test_lagrange_alpha_clip():
    np.testing.assert_allclose(float(lagrange_alpha(jnp.asarray(0.0))), 1.0)
    np.testing.assert_allclose(float(lagrange_alpha(jnp.asarray(np.log(3.0)))), 3.0, rtol=1e-6)
    assert float(lagrange_alpha(jnp.asarray(50.0))) == pytest.approx(1e6)


@pytest.mark.parametrize("weight,threshold", [(10.0, 10.0), (1.0, 5.0)])
@pytest.mark.parametrize("direction", [+1, -1])
def test_adam_on_lagrange_loss_moves_alpha_prime_with_the_excess(weight, threshold, direction):
    """alpha' grows while w * gap > threshold and shrinks while it is below."""
    gaps = jnp.asarray([threshold / weight + direction * 0.7,
                        threshold / weight + direction * 0.3])
    tx = optax.adam(3e-2)
    log_ap = jnp.asarray(0.0)
    opt = tx.init(log_ap)
    history = [float(lagrange_alpha(log_ap))]
    grad_fn = jax.jit(jax.grad(lagrange_loss), static_argnums=(2, 3))
    for _ in range(20):
        g = grad_fn(log_ap, gaps, weight, threshold)
        update, opt = tx.update(g, opt)
        log_ap = optax.apply_updates(log_ap, update)
        history.append(float(lagrange_alpha(log_ap)))
    steps = np.diff(history)
    assert np.all(direction * steps > 0), history
    # the gradient is -alpha' * mean(w * gap - threshold) (closed form)
    excess = np.mean(weight * np.asarray(gaps) - threshold)
    assert float(grad_fn(log_ap, gaps, weight, threshold)) == pytest.approx(
        -history[-1] * excess, rel=1e-5)


def test_lagrange_loss_has_no_gradient_into_the_gaps():
    gaps = jnp.asarray([2.0, -1.0])
    g = jax.grad(lagrange_loss, argnums=1)(jnp.asarray(0.4), gaps, 10.0, 5.0)
    np.testing.assert_array_equal(np.asarray(g), 0.0)


@settings(max_examples=25, deadline=None)
@given(seed=SEEDS, weight=st.sampled_from([0.1, 1.0, 10.0]),
       threshold=st.sampled_from([-1.0, 0.0, 2.0, 10.0]), log_ap=st.floats(-3.0, 3.0))
def test_conservative_term(seed, weight, threshold, log_ap):
    gaps = np.random.default_rng(seed).normal(0, 5, 2).astype(np.float32)
    log_ap = jnp.asarray(log_ap, jnp.float32)
    value, (g_gaps, g_log_ap) = jax.value_and_grad(conservative_term, argnums=(0, 1))(
        jnp.asarray(gaps), log_ap, weight, threshold)
    if threshold <= 0:  # no Lagrange: w * sum(gaps)
        assert float(value) == pytest.approx(weight * gaps.astype(np.float64).sum(), rel=1e-5,
                                             abs=1e-4)
        np.testing.assert_allclose(np.asarray(g_gaps), weight, rtol=1e-6)
    else:  # alpha' (w gap_k - thr) summed, alpha' held constant
        alpha_prime = float(np.exp(float(log_ap)))
        ref = alpha_prime * np.sum(weight * gaps.astype(np.float64) - threshold)
        assert float(value) == pytest.approx(ref, rel=1e-5, abs=1e-4)
        np.testing.assert_allclose(np.asarray(g_gaps), alpha_prime * weight, rtol=1e-5)
    assert float(g_log_ap) == 0.0


@settings(max_examples=20, deadline=None)
@given(seed=SEEDS, weight=st.sampled_from([1.0, 10.0]), threshold=st.sampled_from([2.0, 10.0]),
       log_ap=st.floats(-2.0, 2.0))
def test_lagrange_gradient_from_the_gap_value_equals_backprop_through_the_critic(
        seed, weight, threshold, log_ap):
    """The released code differentiates -alpha' (w gap(theta) - thr) with the critic in the
    graph; the alpha' gradient only needs the gap's value (docs/algorithm.md#the-lagrange-rule,
    issue 6)."""
    rng = np.random.default_rng(seed)
    theta = jnp.asarray(rng.normal(size=(2, 5)), jnp.float32)  # stand-in critic parameters
    x = jnp.asarray(rng.normal(size=(5, 7)), jnp.float32)

    def gaps_of(t):  # any differentiable function of the critic: two "gaps"
        return jnp.sum(jnp.tanh(t @ x), axis=-1)  # [2]

    def released(log_alpha_prime, t):
        alpha_prime = lagrange_alpha(log_alpha_prime)
        return -alpha_prime * jnp.mean(weight * gaps_of(t) - threshold)

    log_ap = jnp.asarray(log_ap, jnp.float32)
    full = jax.grad(released)(log_ap, theta)
    ours = jax.grad(lagrange_loss)(log_ap, gaps_of(theta), weight, threshold)
    assert float(ours) == pytest.approx(float(full), rel=1e-5, abs=1e-6)
