"""Pieces the actor-critic algorithms share (SAC-style temperature, CQL penalty actions,
soft target updates). Pure functions; each algorithm module calls them by name."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax

from mqncqr.networks import (
    TanhGaussianActor,
    tanh_gaussian_log_prob_of_action,
    tanh_gaussian_sample,
)


def soft_update(target, online, rate: float):
    """target <- (1 - rate) target + rate online, leaf by leaf."""
    return jax.tree.map(lambda t, o: (1.0 - rate) * t + rate * o, target, online)


def cql_penalty_actions(key, actor: TanhGaussianActor, actor_params, obs, next_obs, m: int,
                        eps: float = 0.0):
    """The 3M actions per state of the CQL(H) penalty (docs/algorithm.md#the-cqr-penalty) and their
    log-densities.

    M uniform in [-1, 1]^A (log q = -A log 2), M from pi(.|s), M from pi(.|s'), all to be
    evaluated at s (eps: `networks.tanh_gaussian_log_prob`'s). Returns action [B, 3M, A] and
    log q [B, 3M], both without gradient.
    """
    batch_size, act_dim = obs.shape[0], actor.act_dim
    uniform_key, pi_key, next_key = jax.random.split(key, 3)
    random_action = jax.random.uniform(uniform_key, (batch_size, m, act_dim), minval=-1,
                                       maxval=1)  # [B, M, A]
    random_logq = jnp.full((batch_size, m), -act_dim * math.log(2.0))  # [B, M]
    pi_action, pi_logp = tanh_gaussian_sample(pi_key, *actor.apply(actor_params, obs), num=m,
                                              eps=eps)
    next_action, next_logp = tanh_gaussian_sample(next_key, *actor.apply(actor_params, next_obs),
                                                  num=m, eps=eps)
    action = jnp.concatenate([random_action, pi_action, next_action], axis=1)  # [B, 3M, A]
    logq = jnp.concatenate([random_logq, pi_logp, next_logp], axis=1)  # [B, 3M]
    return jax.lax.stop_gradient(action), jax.lax.stop_gradient(logq)


def temperature_step(log_alpha, alpha_opt, tx: optax.GradientTransformation, logp,
                     target_entropy: float):
    """One Adam step on log alpha towards the target entropy (SAC): minimise
    -mean(log_alpha * (log pi + target_entropy)), log pi held constant."""
    entropy_gap = jax.lax.stop_gradient(logp + target_entropy)  # [B]
    grad = jax.grad(lambda la: -jnp.mean(la * entropy_gap))(log_alpha)
    update, alpha_opt = tx.update(grad, alpha_opt)
    return optax.apply_updates(log_alpha, update), alpha_opt


def warm_start_actor_loss(step, warmup_steps: int, entropy_cost, objective, mean, log_std,
                          actions):
    """The actor's loss with the optional behaviour-cloning warm start of CQL and the
    authors' release (`policy_eval_start` with `use_bc` there): for the first `warmup_steps`
    updates the critic's objective is replaced by the log-likelihood of the dataset actions.

    step: the update's index (before it); entropy_cost: mean alpha log pi of the actor's own
    sample; objective: the critic's value it maximises (mean over states); mean, log_std
    [B, A]: the actor's output at the batch's states; actions [B, A]: the dataset's.
    warmup_steps = 0 leaves entropy_cost - objective untouched.
    """
    loss = entropy_cost - objective
    if warmup_steps <= 0:
        return loss
    log_likelihood = jnp.mean(tanh_gaussian_log_prob_of_action(actions, mean, log_std))
    return jnp.where(step < warmup_steps, entropy_cost - log_likelihood, loss)


def target_entropy_of(config, act_dim: int) -> float:
    """The configured target entropy, or -|A| when it is None."""
    return -float(act_dim) if config.target_entropy is None else config.target_entropy


def deterministic_action(config, state, obs):
    """Evaluation action tanh(mean) of a tanh-Gaussian actor. obs [..., S] -> [..., A]."""
    mean, _ = TanhGaussianActor(state.act_dim, config.actor_hidden).apply(state.actor_params, obs)
    return jnp.tanh(mean)
