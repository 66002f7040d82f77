"""Losses: the quantile Huber TD loss (eq. 18-20) and the conservative penalties
(eq. 15 and docs/algorithm.md#the-cqr-penalty).

Small pure functions of arrays; the algorithm modules decide what to feed them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def huber(delta, kappa: float = 1.0):
    """L_kappa(delta) of eq. 19: quadratic within kappa, linear outside."""
    abs_delta = jnp.abs(delta)
    return jnp.where(abs_delta <= kappa, 0.5 * delta**2, kappa * (abs_delta - 0.5 * kappa))


def quantile_huber_terms(z_pred, tau_pred, z_target, target_weights, kappa: float = 1.0):
    """Eq. 18-20 per prediction: sum_j w'_j |tau_i - 1{delta_ij < 0}| L(delta_ij)/kappa.

    z_pred, tau_pred: [B, N]; z_target, target_weights: [B, N'] (weights sum to one).
    delta_ij = y_j - Z_i. The target is treated as a constant. -> [B, N].
    """
    z_target = jax.lax.stop_gradient(z_target)
    delta = z_target[:, None, :] - z_pred[:, :, None]  # [B, N, N']
    indicator = (delta < 0).astype(z_pred.dtype)  # [B, N, N']
    rho = jnp.abs(tau_pred[:, :, None] - indicator) * huber(delta, kappa) / kappa  # [B, N, N']
    return jnp.sum(rho * target_weights[:, None, :], axis=-1)  # [B, N]


def quantile_huber_loss(z_pred, tau_pred, z_target, target_weights, kappa: float = 1.0):
    """Eq. 18-20: the mean over batch and i of `quantile_huber_terms`. -> scalar."""
    return jnp.mean(quantile_huber_terms(z_pred, tau_pred, z_target, target_weights, kappa))


def quantile_huber_per_row(z_pred, tau_pred, z_target, target_weights, kappa: float = 1.0):
    """Eq. 18-20 for each row: the mean over i of `quantile_huber_terms`. -> [B]."""
    return jnp.mean(quantile_huber_terms(z_pred, tau_pred, z_target, target_weights, kappa),
                    axis=-1)


def cql_gap(z_ood, log_q, z_data):
    """CQL(H) gap (docs/algorithm.md#the-cqr-penalty) for one critic.

    z_ood: [B, M] Z at tau_c for M sampled actions; log_q: [B, M] their log-densities (detached);
    z_data: [B, N] Z of the dataset action at the prediction fractions.
    gap = E_s[logsumexp_m (z_ood - log_q)] - E_{(s,a)~D}[mean_i z_data].
    """
    return jnp.mean(cql_ood_logsumexp(z_ood, log_q)) - jnp.mean(z_data)


def location_gap(b_ood, log_q, b_data):
    """The `location` penalty's gap for one MQN critic: the CQL(H) gap of its base values
    (docs/algorithm.md#the-cqr-penalty). b_ood [B, M] b(s, a_m) of the sampled actions,
    log_q [B, M] their log-densities (detached), b_data [B] b(s, a) of the dataset actions.
    The base shifts every quantile of an action alike (Z = b + offsets of the gaps), so the
    penalty moves the distribution's location and leaves its shape to quantile regression."""
    return cql_gap(b_ood, log_q, b_data[:, None])


def penalty_loss(penalty: str, gaps, log_alpha_prime, weight: float, threshold: float):
    """The critic loss's conservative term from the gaps [E] of a `penalty`: `cql` and
    `location`, :func:`conservative_term` (Lagrange-scaled when threshold > 0); `paper`
    (eq. 15), w * sum_k gap_k; `none`, 0."""
    if penalty in ("cql", "location"):
        return conservative_term(gaps, log_alpha_prime, weight, threshold)
    if penalty == "paper":
        return weight * jnp.sum(gaps)
    return jnp.zeros((), gaps.dtype)


def cql_ood_logsumexp(z_ood, log_q):
    """The gap's first term per state: logsumexp_m (z_ood - log_q). [..., M] -> [...]."""
    return jax.nn.logsumexp(z_ood - jax.lax.stop_gradient(log_q), axis=-1)


def lagrange_alpha(log_alpha_prime, max_value: float = 1e6):
    """alpha' = clip(exp(log alpha'), 0, 1e6)."""
    return jnp.clip(jnp.exp(log_alpha_prime), 0.0, max_value)


def lagrange_loss(log_alpha_prime, gaps, weight: float, threshold: float):
    """Loss minimised in log alpha': -alpha' * mean_k(w * gap_k - threshold).

    gaps: [E] values only; the gradient never runs through the critics.
    Minimising it raises alpha' while w * gap exceeds the threshold and lowers it otherwise.
    """
    excess = weight * jax.lax.stop_gradient(gaps) - threshold  # [E]
    return -lagrange_alpha(log_alpha_prime) * jnp.mean(excess)


def conservative_term(gaps, log_alpha_prime, weight: float, threshold: float):
    """The critic's penalty term summed over the ensemble. gaps: [E] (differentiable).

    Without Lagrange (threshold <= 0): sum_k w * gap_k.
    With it: sum_k alpha' (w * gap_k - threshold), alpha' held constant.
    """
    if threshold > 0:
        alpha_prime = jax.lax.stop_gradient(lagrange_alpha(log_alpha_prime))
        return jnp.sum(alpha_prime * (weight * gaps - threshold))
    return jnp.sum(weight * gaps)


def vae_loss(reconstruction, action, mean, log_std, kl_weight: float = 0.5):
    """BCQ / ORAAC behaviour-model loss: MSE(reconstruction, a) + kl_weight * KL(q(z|s,a)||N(0,1)).

    reconstruction, action: [B, A]; mean, log_std: [B, L]. Both terms are means over every
    element (BCQ's convention): KL = -0.5 mean(1 + 2 log_std - mean^2 - std^2).
    Returns (loss, reconstruction term, KL term).
    """
    recon = jnp.mean((reconstruction - action) ** 2)
    kl = -0.5 * jnp.mean(1.0 + 2.0 * log_std - mean**2 - jnp.exp(2.0 * log_std))
    return recon + kl_weight * kl, recon, kl
