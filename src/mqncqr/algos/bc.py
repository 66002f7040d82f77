"""Behaviour cloning: maximum likelihood of the dataset actions under the tanh-Gaussian
policy (docs/algorithm.md#the-actor-and-its-risk-measures). No critic, no reward: the
reference point for what imitation alone gets.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mqncqr.data.dataset import Batch
from mqncqr.networks import TanhGaussianActor, tanh_gaussian_log_prob_of_action
from mqncqr.validation import check_fields


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """Every hyperparameter of behaviour cloning."""

    actor_hidden: int = 256
    """Actor hidden width (two layers)."""
    actor_lr: float = 3e-4
    """Adam learning rate."""
    batch_size: int = 256
    """Minibatch size B."""
    action_eps: float = 1e-5
    """Dataset actions are clipped to [-1 + eps, 1 - eps], where atanh is finite."""

    def validate(self) -> None:
        check_fields(self, counts=("actor_hidden", "batch_size"), positive=("actor_lr",))
        if not 0 < self.action_eps < 0.5:
            raise ValueError(f"action_eps={self.action_eps} must lie in (0, 0.5)")


@struct.dataclass
class BCState:
    actor_params: dict
    actor_opt: optax.OptState
    step: jax.Array
    act_dim: int = struct.field(pytree_node=False, default=1)


def init(config: BCConfig, obs_dim: int, act_dim: int, key) -> BCState:
    config.validate()
    params = TanhGaussianActor(act_dim, config.actor_hidden).init(key, jnp.zeros((1, obs_dim)))
    return BCState(params, optax.adam(config.actor_lr).init(params),
                   jnp.asarray(0, jnp.int32), act_dim)


def bc_loss(actor: TanhGaussianActor, params, obs, actions, eps: float):
    """Negative log-likelihood -mean log pi(a|s) of the dataset actions. obs [B, S], a [B, A]."""
    mean, log_std = actor.apply(params, obs)  # [B, A] each
    return -jnp.mean(tanh_gaussian_log_prob_of_action(actions, mean, log_std, eps))


def update(config: BCConfig, state: BCState, batch: Batch, key):
    """One maximum-likelihood step. Pure; jit it. `key` is unused (the loss is exact)."""
    del key
    actor = TanhGaussianActor(state.act_dim, config.actor_hidden)
    loss, grads = jax.value_and_grad(lambda p: bc_loss(actor, p, batch.obs, batch.actions,
                                                       config.action_eps))(state.actor_params)
    updates, opt = optax.adam(config.actor_lr).update(grads, state.actor_opt, state.actor_params)
    mean, _ = actor.apply(state.actor_params, batch.obs)
    mse = jnp.mean((jnp.tanh(mean) - batch.actions) ** 2)  # of the deterministic action
    new_state = state.replace(actor_params=optax.apply_updates(state.actor_params, updates),
                              actor_opt=opt, step=state.step + 1)
    return new_state, dict(actor_loss=loss, action_mse=mse)
