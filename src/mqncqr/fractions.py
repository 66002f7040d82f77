"""Quantile fraction schemes (docs/algorithm.md#quantile-fractions).

A critic is always evaluated at a *sorted* vector of fractions per sample. Every scheme
returns a :class:`Fractions` record: the fractions ``tau`` (the midpoints tau_hat), their
``widths`` (which sum to the length of the interval the set covers) and whether the set
covers all of (0, 1) (``full``). Under the ``count`` gap weighting of the MQN a quantile
can only be read inside a full set, so the flag travels with the fractions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

SCHEMES = ("iqn", "uniform", "fixed", "iid")


@struct.dataclass
class Fractions:
    tau: jax.Array  # [..., N] sorted fractions in (0, 1)
    widths: jax.Array  # [..., N] width of the cell around each fraction
    full: bool = struct.field(pytree_node=False, default=True)

    @property
    def weights(self) -> jax.Array:
        """Widths normalised to sum to one (quadrature weights over the covered interval)."""
        return self.widths / jnp.sum(self.widths, axis=-1, keepdims=True)


def iqn_fractions(key: jax.Array, batch: int, n: int) -> Fractions:
    """The released code's scheme: w = (u + 0.1)/sum(u + 0.1), tau = cumsum(w), midpoints."""
    u = jax.random.uniform(key, (batch, n))  # [B, N]
    w = (u + 0.1) / jnp.sum(u + 0.1, axis=-1, keepdims=True)  # [B, N]
    tau = jnp.cumsum(w, axis=-1)  # [B, N] right edges, tau[-1] = 1
    left = jnp.concatenate([jnp.zeros((batch, 1)), tau[:, :-1]], axis=-1)  # [B, N]
    return Fractions(tau=(tau + left) / 2, widths=w, full=True)


def uniform_fractions(key: jax.Array, batch: int, n: int) -> Fractions:
    """N sorted U(0,1) samples; each cell runs between the midpoints to its neighbours."""
    tau = jnp.sort(jax.random.uniform(key, (batch, n), minval=1e-6, maxval=1.0 - 1e-6), axis=-1)
    mids = (tau[:, 1:] + tau[:, :-1]) / 2  # [B, N-1]
    edges = jnp.concatenate([jnp.zeros((batch, 1)), mids, jnp.ones((batch, 1))], axis=-1)
    return Fractions(tau=tau, widths=jnp.diff(edges, axis=-1), full=True)


def iid_fractions(key: jax.Array, batch: int, n: int) -> Fractions:
    """N sorted U(0,1) samples weighted 1/N each: the plain Monte Carlo average (ORAAC, IQN).

    Unbiased for any integrand, where `uniform`'s midpoint cells are not (at N = 8 they read
    the mass below 0.1 as about 0.079); the widths are weights here, not cells."""
    tau = jnp.sort(jax.random.uniform(key, (batch, n), minval=1e-6, maxval=1.0 - 1e-6), axis=-1)
    return Fractions(tau=tau, widths=jnp.full_like(tau, 1.0 / n), full=True)


def fixed_fractions(batch: int, n: int) -> Fractions:
    """QR-DQN fractions tau_i = (i + 0.5)/N with widths 1/N (evaluation and plots)."""
    tau = (jnp.arange(n) + 0.5) / n  # [N]
    return Fractions(
        tau=jnp.broadcast_to(tau, (batch, n)),
        widths=jnp.full((batch, n), 1.0 / n),
        full=True,
    )


def sample_fractions(scheme: str, key: jax.Array, batch: int, n: int) -> Fractions:
    """Dispatch on the scheme name (a static string)."""
    if scheme == "iqn":
        return iqn_fractions(key, batch, n)
    if scheme == "uniform":
        return uniform_fractions(key, batch, n)
    if scheme == "fixed":
        return fixed_fractions(batch, n)
    if scheme == "iid":
        return iid_fractions(key, batch, n)
    raise ValueError(f"unknown fraction scheme {scheme!r}; choose one of {SCHEMES}")


def scale_fractions(fractions: Fractions, eta: float) -> Fractions:
    """Map a set on (0, 1) onto (0, eta). The result no longer covers (0, 1) when eta < 1."""
    return Fractions(
        tau=fractions.tau * eta,
        widths=fractions.widths * eta,
        full=fractions.full and eta >= 1.0,
    )
