"""Distortion risk measures and their estimators from a quantile critic (eq. 5, 21;
docs/algorithm.md#the-actor-and-its-risk-measures).

A risk measure is a distortion g of the fraction distribution: rho(Z) = E_{u~U(0,1)} Z_{g(u)}.
CVaR_eta is g(u) = eta * u. Two ways to estimate it from a critic:
* sample fractions tau = g(u) and average Z there with the u-cell weights (IQN critics and
  MQN with `width` weighting, which may be read at any fractions);
* evaluate a full sorted set on (0, 1) and weight each cell by the mass the distortion puts
  on it (MQN with `count` weighting, which must be read inside a full set).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from jax.scipy.special import ndtr, ndtri

from mqncqr.fractions import Fractions, sample_fractions, scale_fractions

KINDS = ("neutral", "cvar", "wang", "cpw", "pow")
_EPS = 1e-6
# cpw's u^eta / (u^eta + (1-u)^eta)^(1/eta) is increasing on (0, 1) only for eta >= 0.2792...
CPW_MIN_ETA = 0.28


@dataclasses.dataclass(frozen=True)
class RiskMeasure:
    kind: str = "neutral"
    param: float = 1.0

    @staticmethod
    def parse(spec: str) -> RiskMeasure:
        """'neutral', 'cvar:ETA' (0 < ETA <= 1), 'wang:BETA', 'cpw:ETA' (ETA >= 0.28), 'pow:ETA'."""
        kind, _, arg = spec.strip().partition(":")
        kind = kind.lower()
        if kind not in KINDS:
            raise ValueError(f"unknown risk measure {spec!r}; use neutral, cvar:ETA, wang:BETA, "
                             "cpw:ETA or pow:ETA")
        if kind == "neutral":
            if arg:
                raise ValueError(f"risk 'neutral' takes no parameter (got {spec!r})")
            return RiskMeasure("neutral", 1.0)
        try:
            value = float(arg)
        except ValueError:
            raise ValueError(f"risk {spec!r} needs a number after ':' (e.g. cvar:0.1)") from None
        if not math.isfinite(value):
            raise ValueError(f"risk {spec!r}: the parameter must be finite")
        if kind == "cvar" and not 0.0 < value <= 1.0:
            raise ValueError(f"risk {spec!r}: eta must lie in (0, 1]")
        if kind == "cpw" and value < CPW_MIN_ETA:
            # below this the weighting function is not monotone: no distortion of (0, 1)
            raise ValueError(f"risk {spec!r}: cpw needs eta >= {CPW_MIN_ETA} (below it the "
                             "weighting function is not increasing)")
        return RiskMeasure(kind, value)

    def __str__(self) -> str:
        return "neutral" if self.kind == "neutral" else f"{self.kind}:{self.param:g}"

    @property
    def low_tail(self) -> bool:
        """Whether its weights on a full set put mass on the few cells below eta only (a CVaR
        with eta <= 0.25), so that a reader of the set may skip the rest
        (`fast.reads.weighted_sum`'s window)."""
        return self.kind == "cvar" and self.param <= 0.25

    def distort(self, u):
        """g: fraction sampled uniformly -> fraction at which Z is read."""
        k, p = self.kind, self.param
        if k == "neutral":
            return u
        if k == "cvar":
            return p * u
        u = jnp.clip(u, _EPS, 1 - _EPS)
        if k == "wang":
            return ndtr(ndtri(u) + p)
        if k == "cpw":
            return u**p / (u**p + (1 - u) ** p) ** (1 / p)
        if k == "pow":
            e = 1.0 / (1.0 + abs(p))
            return u**e if p >= 0 else 1 - (1 - u) ** e
        raise ValueError(self.kind)

    def cumulative_weight(self, tau):
        """h = g^{-1}: the probability mass the measure puts on fractions below tau."""
        k, p = self.kind, self.param
        if k == "neutral":
            return tau
        if k == "cvar":
            return jnp.minimum(tau / p, 1.0)
        t = jnp.clip(tau, _EPS, 1 - _EPS)
        if k == "wang":
            return jnp.where(tau <= 0, 0.0, jnp.where(tau >= 1, 1.0, ndtr(ndtri(t) - p)))
        if k == "pow":
            e = 1.0 + abs(p)
            return t**e if p >= 0 else 1 - (1 - t) ** e
        # cpw has no closed-form inverse: bisection (g is increasing for eta >= CPW_MIN_ETA)
        lo, hi = jnp.zeros_like(t), jnp.ones_like(t)

        def body(_, bounds):
            lo, hi = bounds
            mid = (lo + hi) / 2
            below = self.distort(mid) < t
            return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

        lo, hi = jax.lax.fori_loop(0, 40, body, (lo, hi))
        return jnp.where(tau <= 0, 0.0, jnp.where(tau >= 1, 1.0, (lo + hi) / 2))


def distorted_fractions(risk: RiskMeasure, scheme: str, key, batch: int, n: int):
    """Fractions tau = g(u) for a sampled set u, and the u-cell weights (sum to one).

    Returns (Fractions [B, K] sorted, weights [B, K]).
    """
    u = sample_fractions(scheme, key, batch, n)
    if risk.kind == "neutral":
        return u, u.weights
    if risk.kind == "cvar":
        return scale_fractions(u, risk.param), u.weights
    return Fractions(tau=risk.distort(u.tau), widths=u.widths, full=False), u.weights


def full_set_weights(risk: RiskMeasure, fractions: Fractions, released_clip: bool = False):
    """Weights [B, N] of each cell of a full sorted set on (0, 1) under the risk measure.

    CVaR: the cells with tau < eta, weighted by width and renormalised. Other measures: the
    mass h(right edge) - h(left edge) of each cell. `released_clip` reproduces the authors'
    code: width * min(1{tau < eta} / eta, 5), not renormalised (half of CVaR_0.1). It is a
    CVaR weight: the other measures ignore it.
    """
    widths = fractions.widths  # [B, N]
    if released_clip and risk.kind == "cvar":
        return widths * jnp.minimum((fractions.tau < risk.param) / risk.param, 5.0)
    if risk.kind == "neutral":
        return fractions.weights
    if risk.kind == "cvar":
        w = widths * (fractions.tau < risk.param)
        # a set with no fraction below eta falls back to its lowest cell
        lowest = jax.nn.one_hot(0, widths.shape[-1], dtype=widths.dtype) * widths
        w = jnp.where(jnp.sum(w, -1, keepdims=True) > 0, w, lowest)
        return w / jnp.sum(w, axis=-1, keepdims=True)
    right = jnp.cumsum(widths, axis=-1) / jnp.sum(widths, axis=-1, keepdims=True)
    # the set covers (0, 1): pin the last edge at exactly 1 (rounding leaves it just below,
    # where h can still miss mass, e.g. wang with beta = 2 loses 0.3%) and share the edges
    right = right.at[..., -1].set(1.0)
    left = jnp.concatenate([jnp.zeros_like(right[..., :1]), right[..., :-1]], axis=-1)
    return risk.cumulative_weight(right) - risk.cumulative_weight(left)


def risk_fractions(critic, risk: RiskMeasure, key, batch: int, n: int, scheme: str = "iqn",
                   released_clip: bool = False):
    """The fractions at which `risk_values` reads Z, and their weights. -> (Fractions [B, K],
    weights [B, K])."""
    released_clip = released_clip and risk.kind == "cvar"  # a CVaR weight only
    needs_full_set = released_clip or (critic.kind == "mqn" and critic.gap_weight == "count")
    if needs_full_set:
        fractions = sample_fractions(scheme, key, batch, n)
        return fractions, full_set_weights(risk, fractions, released_clip)
    return distorted_fractions(risk, scheme, key, batch, n)


def risk_values(critic, params, obs, act, fractions, weights):
    """sum_k weights_k Z(s, a, tau_k) for every ensemble member. obs [B, S], act [B, A],
    fractions and weights [B, K] (`risk_fractions`) -> [E, B]."""
    z = critic.quantiles(params, obs, act, fractions)  # [E, B, K]
    return jnp.sum(z * weights, axis=-1)  # [E, B]


def estimate_risk(critic, params, obs, act, risk: RiskMeasure, key, n: int, scheme: str = "iqn",
                  released_clip: bool = False):
    """rho_eta of Z(s, a) for every ensemble member. obs [B, S], act [B, A] -> [E, B]."""
    fractions, weights = risk_fractions(critic, risk, key, obs.shape[0], n, scheme,
                                        released_clip)
    return risk_values(critic, params, obs, act, fractions, weights)
