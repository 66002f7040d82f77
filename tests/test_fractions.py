"""Fraction schemes (docs/algorithm.md#quantile-fractions) against NumPy references built from
the same uniform draws."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.fractions import (
    Fractions,
    fixed_fractions,
    iqn_fractions,
    sample_fractions,
    scale_fractions,
    uniform_fractions,
)

SETTINGS = settings(max_examples=30, deadline=None)
SEEDS = st.integers(0, 2**31 - 1)


def _key(seed):
    return jax.random.key(seed, impl="unsafe_rbg")  # cheap to compile; any key will do
SHAPES = st.sampled_from([(1, 1), (3, 8), (2, 32)])  # few shapes: each one compiles


def _iqn_reference(u):
    """The `iqn` scheme written with loops: w = (u+0.1)/sum, tau = cumsum(w), midpoints."""
    u = np.asarray(u, np.float64)
    batch, n = u.shape
    widths = np.zeros_like(u)
    tau_hat = np.zeros_like(u)
    for b in range(batch):
        total = sum(u[b, j] + 0.1 for j in range(n))
        edges = [0.0]
        for i in range(n):
            widths[b, i] = (u[b, i] + 0.1) / total
            edges.append(edges[-1] + widths[b, i])
        for i in range(n):
            # tau_hat_0 = tau_0 / 2, tau_hat_i = (tau_i + tau_{i-1}) / 2
            tau_hat[b, i] = edges[1] / 2 if i == 0 else (edges[i + 1] + edges[i]) / 2
    return tau_hat, widths


@SETTINGS
@given(seed=SEEDS, shape=SHAPES)
def test_iqn_fractions_match_reference(seed, shape):
    batch, n = shape
    key = _key(seed)
    fr = iqn_fractions(key, batch, n)
    u = jax.random.uniform(key, (batch, n))  # the same draws the scheme makes
    tau_ref, w_ref = _iqn_reference(u)
    tau, widths = np.asarray(fr.tau), np.asarray(fr.widths)
    assert tau.shape == widths.shape == (batch, n)
    np.testing.assert_allclose(tau, tau_ref, atol=2e-6)
    np.testing.assert_allclose(widths, w_ref, atol=2e-6)
    assert fr.full
    # sorted, inside (0, 1), widths sum to one, and each tau is the midpoint of its cell
    assert np.all(np.diff(tau, axis=-1) > 0)
    assert np.all((tau > 0) & (tau < 1))
    np.testing.assert_allclose(widths.sum(-1), 1.0, atol=1e-5)
    left = np.cumsum(widths, -1) - widths
    np.testing.assert_allclose(tau, left + widths / 2, atol=2e-6)
    # the widths are bounded below by the +0.1 smoothing: w_i >= 0.1 / (1.1 n)
    assert np.all(widths >= 0.1 / (1.1 * n) - 1e-7)


@SETTINGS
@given(seed=SEEDS, shape=SHAPES)
def test_uniform_fractions_match_reference(seed, shape):
    batch, n = shape
    key = _key(seed)
    fr = uniform_fractions(key, batch, n)
    u = np.asarray(jax.random.uniform(key, (batch, n), minval=1e-6, maxval=1.0 - 1e-6),
                   np.float64)
    tau, widths = np.asarray(fr.tau), np.asarray(fr.widths)
    for b in range(batch):
        ref = sorted(u[b])
        # cell edges: 0, midpoints between neighbours, 1
        edges = [0.0] + [(ref[i] + ref[i + 1]) / 2 for i in range(n - 1)] + [1.0]
        for i in range(n):
            assert tau[b, i] == pytest.approx(ref[i], abs=1e-6)
            assert widths[b, i] == pytest.approx(edges[i + 1] - edges[i], abs=2e-6)
            assert edges[i] - 1e-6 <= tau[b, i] <= edges[i + 1] + 1e-6
    assert np.all(np.diff(tau, axis=-1) >= 0)
    assert np.all((tau > 0) & (tau < 1))
    np.testing.assert_allclose(widths.sum(-1), 1.0, atol=1e-5)
    assert fr.full


@pytest.mark.parametrize("n", [1, 4, 32, 100])
def test_fixed_fractions(n):
    fr = fixed_fractions(3, n)
    expected = np.array([(i + 0.5) / n for i in range(n)])
    for b in range(3):
        np.testing.assert_allclose(np.asarray(fr.tau[b]), expected, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(fr.widths[b]), np.full(n, 1.0 / n), rtol=1e-6)
    # each fixed fraction is the midpoint of its cell of width 1/N
    left = np.cumsum(np.asarray(fr.widths), -1) - np.asarray(fr.widths)
    np.testing.assert_allclose(np.asarray(fr.tau), left + 0.5 / n, atol=1e-6)
    assert fr.full


@pytest.mark.parametrize("scheme", ["iqn", "uniform", "fixed"])
def test_sample_fractions_dispatch(scheme):
    key = _key(7)
    direct = {"iqn": lambda: iqn_fractions(key, 2, 6),
              "uniform": lambda: uniform_fractions(key, 2, 6),
              "fixed": lambda: fixed_fractions(2, 6)}[scheme]()
    got = sample_fractions(scheme, key, 2, 6)
    np.testing.assert_array_equal(np.asarray(got.tau), np.asarray(direct.tau))
    np.testing.assert_array_equal(np.asarray(got.widths), np.asarray(direct.widths))


def test_sample_fractions_unknown_scheme():
    with pytest.raises(ValueError):
        sample_fractions("nope", _key(0), 2, 4)


@SETTINGS
@given(seed=SEEDS, eta=st.floats(0.01, 1.0))
def test_scale_fractions(seed, eta):
    fr = iqn_fractions(_key(seed), 2, 8)
    scaled = scale_fractions(fr, eta)
    np.testing.assert_allclose(np.asarray(scaled.tau), np.asarray(fr.tau) * eta, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(scaled.widths).sum(-1), eta, rtol=1e-5)
    assert np.all(np.asarray(scaled.tau) < eta)
    # a set on (0, eta) with eta < 1 no longer covers (0, 1)
    assert scaled.full == (eta >= 1.0)
    # the normalised weights do not change under scaling
    np.testing.assert_allclose(np.asarray(scaled.weights), np.asarray(fr.weights), atol=1e-6)


def test_scale_keeps_partial_partial():
    fr = Fractions(tau=np.full((1, 2), 0.3), widths=np.ones((1, 2)), full=False)
    assert not scale_fractions(fr, 1.0).full


@SETTINGS
@given(seed=SEEDS)
def test_weights_normalise_widths(seed):
    w = np.random.default_rng(seed).uniform(0.01, 3.0, size=(3, 5))
    fr = Fractions(tau=np.sort(np.random.default_rng(seed + 1).uniform(size=(3, 5)), -1),
                   widths=w)
    np.testing.assert_allclose(np.asarray(fr.weights), w / w.sum(-1, keepdims=True), rtol=1e-5)
