"""O-RAAC (Urpi et al. 2021): a risk-averse offline actor-critic that stays near the data by
construction instead of by a penalty.

Read top to bottom: config -> state -> behaviour VAE step -> distributional critic step
(IQN, fractions shared across the batch) -> every `policy_every` updates: the perturbation
actor maximises the risk of Z, and the targets move. Hyperparameters: docs/algorithm.md#baselines.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mqncqr.algos.common import soft_update
from mqncqr.algos.mqn_cqr import head_diagnostics
from mqncqr.data.dataset import Batch
from mqncqr.fractions import Fractions, sample_fractions
from mqncqr.losses import quantile_huber_loss, vae_loss
from mqncqr.networks import VAE, Critic, PerturbationActor, vae_sample
from mqncqr.risk import RiskMeasure, estimate_risk
from mqncqr.validation import FieldError, check_fields

# ORAAC's fractions, for its critic's loss and its actor's CVaR: K ~ U(0, 1) averaged with
# equal weights (Monte Carlo), as its code does
ORAAC_FRACTIONS = "iid"


@dataclasses.dataclass(frozen=True)
class ORAACConfig:
    """Every hyperparameter of O-RAAC (docs/algorithm.md#baselines)."""

    hidden: int = 256
    """IQN critic hidden width H."""
    embed_dim: int = 64
    """Cosine embedding size of the fraction features."""
    n_quantiles: int = 32
    """N: fractions of the prediction, shared by the whole batch."""
    n_target_quantiles: int = 32
    """N': fractions of the TD target, shared by the whole batch."""
    risk: str = "cvar:0.1"
    """Risk measure of the actor: neutral, cvar:ETA, wang:BETA, cpw:ETA, pow:ETA."""
    risk_fractions: int = 8
    """K: fractions drawn on (0, eta) (uniform, then distorted) to estimate the actor's risk."""
    vae_hidden: tuple[int, ...] = (750, 750)
    """Hidden widths of the VAE's encoder and of its decoder."""
    latent_clip: float = 0.5
    """|z| bound of the latent when decoding behaviour actions (BCQ)."""
    kl_weight: float = 0.5
    """Weight of the KL term of the VAE loss."""
    perturb_hidden: tuple[int, ...] = (400, 300)
    """Hidden widths of the perturbation network f."""
    perturbation: float = 0.25
    """lambda: the actor moves the VAE action by at most lambda * max_action per dimension."""
    gamma: float = 0.99
    """Discount factor."""
    kappa: float = 1.0
    """Huber threshold of the quantile loss."""
    target_update_rate: float = 5e-3
    """Soft target update rate of the critic and the actor."""
    policy_every: int = 2
    """Actor and target updates happen every this many updates."""
    critic_lr: float = 1e-3
    """Critic Adam learning rate."""
    actor_lr: float = 1e-4
    """Perturbation actor Adam learning rate."""
    vae_lr: float = 1e-3
    """VAE Adam learning rate (BCQ's)."""
    batch_size: int = 128
    """Minibatch size B."""
    diagnostics_batch: int = 32
    """Samples of each minibatch used for the training diagnostics (crossing ratio, Z tails; 0
    turns them off)."""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        check_fields(self, counts=("hidden", "embed_dim", "n_quantiles", "n_target_quantiles",
                                   "risk_fractions", "batch_size", "policy_every"),
                     positive=("critic_lr", "actor_lr", "vae_lr", "kappa", "latent_clip"),
                     unit=("gamma",), rates=("target_update_rate",))
        if not 0 <= self.perturbation <= 2:
            raise FieldError("perturbation", self.perturbation, "must lie in [0, 2]")
        if self.kl_weight < 0:
            raise FieldError("kl_weight", self.kl_weight, "must be >= 0")
        if not self.vae_hidden or not self.perturb_hidden:
            raise ValueError("vae_hidden and perturb_hidden need at least one layer")
        RiskMeasure.parse(self.risk)

    @property
    def critic_net(self) -> Critic:
        return Critic("iqn", self.hidden, self.embed_dim)

    def vae(self, act_dim: int) -> VAE:
        return VAE(act_dim, 2 * act_dim, tuple(self.vae_hidden))

    def actor(self, act_dim: int) -> PerturbationActor:
        return PerturbationActor(act_dim, tuple(self.perturb_hidden), self.perturbation)


@struct.dataclass
class ORAACState:
    critic_params: dict  # one IQN critic, on a leading ensemble axis of size 1
    target_critic_params: dict
    actor_params: dict
    target_actor_params: dict
    vae_params: dict
    critic_opt: optax.OptState
    actor_opt: optax.OptState
    vae_opt: optax.OptState
    step: jax.Array
    act_dim: int = struct.field(pytree_node=False, default=1)


def _optimizers(config: ORAACConfig):
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.vae_lr)


def init(config: ORAACConfig, obs_dim: int, act_dim: int, key) -> ORAACState:
    """Fresh parameters; targets start as exact copies."""
    config.validate()
    critic_key, actor_key, vae_key, noise_key = jax.random.split(key, 4)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    critic_params = config.critic_net.init(critic_key, obs_dim, act_dim, ensemble=1)
    actor_params = config.actor(act_dim).init(actor_key, obs, act)
    vae_params = config.vae(act_dim).init(vae_key, obs, act, noise_key)
    actor_tx, critic_tx, vae_tx = _optimizers(config)
    copy = lambda tree: jax.tree.map(jnp.array, tree)  # noqa: E731
    return ORAACState(
        critic_params=critic_params, target_critic_params=copy(critic_params),
        actor_params=actor_params, target_actor_params=copy(actor_params),
        vae_params=vae_params, critic_opt=critic_tx.init(critic_params),
        actor_opt=actor_tx.init(actor_params), vae_opt=vae_tx.init(vae_params),
        step=jnp.asarray(0, jnp.int32), act_dim=act_dim,
    )


def shared_fractions(key, batch_size: int, n: int) -> Fractions:
    """N sorted U(0, 1) fractions drawn once and shared by every sample, weighted 1/N as
    ORAAC's IQN loss averages them. -> [B, N]."""
    drawn = sample_fractions(ORAAC_FRACTIONS, key, 1, n)  # [1, N]
    return Fractions(jnp.broadcast_to(drawn.tau, (batch_size, n)),
                     jnp.broadcast_to(drawn.widths, (batch_size, n)), full=True)


def policy_action(config: ORAACConfig, actor_params, vae_params, obs, key, act_dim: int):
    """a = perturbation actor applied to a decoded behaviour action. obs [B, S] -> [B, A]."""
    base = vae_sample(config.vae(act_dim), vae_params, obs, key, config.latent_clip)
    return config.actor(act_dim).apply(actor_params, obs, base)


def update(config: ORAACConfig, state: ORAACState, batch: Batch, key):
    """One O-RAAC update: VAE, critic, and every `policy_every` steps actor and targets."""
    critic = config.critic_net
    batch_size, act_dim = batch.actions.shape
    vae = config.vae(act_dim)
    risk = RiskMeasure.parse(config.risk)
    actor_tx, critic_tx, vae_tx = _optimizers(config)
    keys = jax.random.split(key, 8)

    # ---- behaviour model: MSE + 0.5 KL ----
    def vae_loss_fn(params):
        reconstruction, mean, log_std = vae.apply(params, batch.obs, batch.actions, keys[0])
        loss, recon, kl = vae_loss(reconstruction, batch.actions, mean, log_std,
                                   config.kl_weight)
        return loss, (recon, kl)

    (vae_total, (recon, kl)), vae_grads = jax.value_and_grad(vae_loss_fn, has_aux=True)(
        state.vae_params)
    vae_updates, vae_opt = vae_tx.update(vae_grads, state.vae_opt, state.vae_params)
    vae_params = optax.apply_updates(state.vae_params, vae_updates)

    # ---- distributional critic: quantile regression on the target actor's next action ----
    pred = shared_fractions(keys[1], batch_size, config.n_quantiles)  # [B, N]
    targ = shared_fractions(keys[2], batch_size, config.n_target_quantiles)  # [B, N']
    next_action = policy_action(config, state.target_actor_params, vae_params, batch.next_obs,
                                keys[3], act_dim)  # [B, A]
    z_next = critic.quantiles(state.target_critic_params, batch.next_obs, next_action,
                              targ)[0]  # [B, N']
    target = jax.lax.stop_gradient(
        batch.rewards[:, None] + config.gamma * (1.0 - batch.dones)[:, None] * z_next)
    uniform_weights = jnp.full(target.shape, 1.0 / target.shape[-1])  # IQN: mean over j

    def critic_loss_fn(params):
        z = critic.quantiles(params, batch.obs, batch.actions, pred)[0]  # [B, N]
        return quantile_huber_loss(z, pred.tau, target, uniform_weights, config.kappa)

    critic_loss, critic_grads = jax.value_and_grad(critic_loss_fn)(state.critic_params)
    critic_updates, critic_opt = critic_tx.update(critic_grads, state.critic_opt,
                                                  state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, critic_updates)

    # ---- actor (every policy_every steps): maximise rho(Z(s, a)) of the perturbed action ----
    def actor_loss_fn(actor_params):
        action = policy_action(config, actor_params, vae_params, batch.obs, keys[4], act_dim)
        value = estimate_risk(critic, critic_params, batch.obs, action, risk, keys[5],
                              config.risk_fractions, ORAAC_FRACTIONS)[0]  # [B]
        return -jnp.mean(value)

    def policy_step(operand):
        actor_params, actor_opt, target_critic, target_actor = operand
        loss, grads = jax.value_and_grad(actor_loss_fn)(actor_params)
        updates, actor_opt = actor_tx.update(grads, actor_opt, actor_params)
        actor_params = optax.apply_updates(actor_params, updates)
        rate = config.target_update_rate
        return (actor_params, actor_opt, soft_update(target_critic, critic_params, rate),
                soft_update(target_actor, actor_params, rate)), loss

    def skip(operand):
        return operand, actor_loss_fn(operand[0])

    operand = (state.actor_params, state.actor_opt, state.target_critic_params,
               state.target_actor_params)
    (actor_params, actor_opt, target_critic, target_actor), actor_loss = jax.lax.cond(
        state.step % config.policy_every == 0, policy_step, skip, operand)

    new_state = state.replace(
        critic_params=critic_params, target_critic_params=target_critic,
        actor_params=actor_params, target_actor_params=target_actor, vae_params=vae_params,
        critic_opt=critic_opt, actor_opt=actor_opt, vae_opt=vae_opt, step=state.step + 1)
    metrics = dict(critic_loss=critic_loss, qr_loss=critic_loss, actor_loss=actor_loss,
                   risk_value=-actor_loss, vae_loss=vae_total, vae_reconstruction=recon,
                   vae_kl=kl, target_mean=jnp.mean(target))
    if config.diagnostics_batch > 0:
        metrics.update(head_diagnostics(critic, critic_params, batch, config.diagnostics_batch,
                                        keys[6]))
    return new_state, metrics


def act(config: ORAACConfig, state: ORAACState, obs):
    """Deterministic evaluation action: the decoder's output at latent 0, then perturbed."""
    vae = config.vae(state.act_dim)
    latent = jnp.zeros(obs.shape[:-1] + (vae.latent_dim,))
    base = vae.apply(state.vae_params, obs, latent, method=VAE.decode)
    return config.actor(state.act_dim).apply(state.actor_params, obs, base)


def quantiles(config: ORAACConfig, state: ORAACState, obs, action, fractions: Fractions):
    """Learned Z of the critic at the given fractions. -> [1, ..., N]."""
    return config.critic_net.quantiles(state.critic_params, obs, action, fractions)
