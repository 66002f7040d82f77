"""Training diagnostics (Section V-C; docs/algorithm.md), pure functions of quantiles."""

from __future__ import annotations

import jax.numpy as jnp


def crossing_ratio(z):
    """Fraction of adjacent pairs along the last (sorted-fraction) axis where Z decreases."""
    return jnp.mean((z[..., 1:] < z[..., :-1]).astype(jnp.float32))


def tail_means(z, tau):
    """(Z_low, Z_mean, Z_high): mean of Z over tau < 0.1, all tau, tau > 0.9. z, tau: [..., N]."""
    low = tau < 0.1
    high = tau > 0.9
    z_low = jnp.sum(jnp.where(low, z, 0.0)) / jnp.maximum(jnp.sum(low * jnp.ones_like(z)), 1)
    z_high = jnp.sum(jnp.where(high, z, 0.0)) / jnp.maximum(jnp.sum(high * jnp.ones_like(z)), 1)
    return z_low, jnp.mean(z), z_high
