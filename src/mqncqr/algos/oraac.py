"""O-RAAC (Urpi et al. 2021): a risk-averse offline actor-critic that stays near the data by
construction instead of by a penalty.

Read top to bottom: config -> state -> behaviour VAE step (until its loss plateaus) ->
distributional critic step (IQN, fractions shared across the batch) -> every `policy_every`
updates: the perturbation actor maximises the risk of Z, and the targets move.
Hyperparameters: docs/algorithm.md#baselines.

What the authors' code (github.com/nuria95/O-RAAC) does, and where this module follows it:

* the critic, `critic_body = "oraac"` (default): its own IQN, `networks.ORAACCritic` (state
  and action layers of their own, a 16-wide product of psi(s, a) and phi(tau) with 16
  cosines i = 0..15, an extra layer of 32, a U(+-3e-4) head; `DeterministicNN_IQN` in
  `oraaclib/util/neural_networks/neural_networks.py`); `"shared"` is the project's trunk
  (`networks.IQNCritic`, with LayerNorms and 64 cosines);
* its N = 32 critic fractions and its K = 8 actor fractions are drawn once per update and
  shared by the batch (`oraaclib/agent/ORAAC.py`: `td` and `compute_actor_loss` sample
  `(N,)` and `(K,)`); `actor_fractions = "per-sample"` draws K per state instead;
* the VAE stops training once its loss plateaus (`train` in `ORAAC.py`; `vae_plateau`):
  after update 10,000, every 100th update's VAE loss is recorded; once more than 50 are
  recorded, a record whose last 50 span at most 0.03 counts one, any other resets the count;
  at 10 the VAE is frozen, its parameters and optimizer kept from then on
  (`vae_stop = "never"` trains it throughout);
* its per-task settings (`json_params/ORAAC/*.json`) are the presets `oraac-{env}-{level}`
  (`algos.presets`).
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
from mqncqr.networks import VAE, Critic, ORAACCritic, PerturbationActor, vae_sample
from mqncqr.risk import RiskMeasure, risk_fractions, risk_values
from mqncqr.validation import FieldError, check_fields

# ORAAC's fractions, for its critic's loss and its actor's CVaR: K ~ U(0, 1) averaged with
# equal weights (Monte Carlo), as its code does
ORAAC_FRACTIONS = "iid"
CRITIC_BODIES = ("oraac", "shared")
ACTOR_FRACTIONS = ("shared", "per-sample")
VAE_STOPS = ("plateau", "never")


@dataclasses.dataclass(frozen=True)
class ORAACConfig:
    """Every hyperparameter of O-RAAC (docs/algorithm.md#baselines)."""

    critic_body: str = "oraac"
    """The IQN critic: 'oraac' (O-RAAC's own, `networks.ORAACCritic`) or 'shared' (the
    project's trunk, `networks.IQNCritic`)."""
    hidden: int = 256
    """IQN critic hidden width H: 'oraac', the width of the state layer and of the action
    layer (O-RAAC's HIDDEN_UNITS_STATE / _ACTION: 256, 128 on hopper); 'shared', the trunk's."""
    embed_dim: int = 64
    """'shared': cosine embedding size of the fraction features."""
    cosine_features: int = 16
    """'oraac': cosines cos(pi i tau), i = 0..cosine_features - 1 (TAU_EMBEDDING_DIM)."""
    product_dim: int = 16
    """'oraac': width of psi(s, a) and phi(tau), whose product is mixed (EMBEDDING_DIM)."""
    f_hidden: tuple[int, ...] = (32,)
    """'oraac': ReLU layers after the product, before the head (HIDDEN_UNITS_F)."""
    n_quantiles: int = 32
    """N: fractions of the prediction, shared by the whole batch."""
    n_target_quantiles: int = 32
    """N': fractions of the TD target, shared by the whole batch."""
    risk: str = "cvar:0.1"
    """Risk measure of the actor: neutral, cvar:ETA, wang:BETA, cpw:ETA, pow:ETA."""
    risk_fractions: int = 8
    """K: fractions drawn on (0, eta) (uniform, then distorted) to estimate the actor's risk."""
    actor_fractions: str = "shared"
    """The actor's K fractions: 'shared', one set drawn per update for every state (O-RAAC's),
    or 'per-sample', a set per state."""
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
    vae_stop: str = "plateau"
    """'plateau': freeze the VAE once its loss plateaus (O-RAAC's rule, `vae_plateau`);
    'never': train it throughout."""
    vae_stop_start: int = 10_000
    """'plateau': the VAE's loss is recorded only at updates after this one."""
    vae_stop_every: int = 100
    """'plateau': the VAE's loss is recorded at updates that are multiples of this."""
    vae_stop_window: int = 50
    """'plateau': the records compared, the last this many, once more than this many exist."""
    vae_stop_tolerance: float = 0.03
    """'plateau': a record counts when its window's max - min is at most this."""
    vae_stop_patience: int = 10
    """'plateau': consecutive counting records that freeze the VAE."""
    batch_size: int = 128
    """Minibatch size B."""
    diagnostics_batch: int = 32
    """Samples of each minibatch used for the training diagnostics (crossing ratio, Z tails; 0
    turns them off)."""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        choices = dict(critic_body=CRITIC_BODIES, actor_fractions=ACTOR_FRACTIONS,
                       vae_stop=VAE_STOPS)
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise FieldError(name, getattr(self, name), f"is not one of {allowed}")
        check_fields(self, counts=("hidden", "embed_dim", "n_quantiles", "n_target_quantiles",
                                   "risk_fractions", "batch_size", "policy_every",
                                   "cosine_features", "product_dim", "vae_stop_every",
                                   "vae_stop_window", "vae_stop_patience"),
                     positive=("critic_lr", "actor_lr", "vae_lr", "kappa", "latent_clip"),
                     unit=("gamma",), rates=("target_update_rate",),
                     nonnegative=("vae_stop_start", "vae_stop_tolerance"))
        if any(width < 1 for width in self.f_hidden):
            raise FieldError("f_hidden", self.f_hidden, "needs widths of at least 1")
        if not 0 <= self.perturbation <= 2:
            raise FieldError("perturbation", self.perturbation, "must lie in [0, 2]")
        if self.kl_weight < 0:
            raise FieldError("kl_weight", self.kl_weight, "must be >= 0")
        if not self.vae_hidden or not self.perturb_hidden:
            raise ValueError("vae_hidden and perturb_hidden need at least one layer")
        RiskMeasure.parse(self.risk)

    @property
    def critic_net(self) -> Critic | ORAACCriticNet:
        if self.critic_body == "shared":
            return Critic("iqn", self.hidden, self.embed_dim)
        return ORAACCriticNet(ORAACCritic((self.hidden,), (self.hidden,), self.product_dim,
                                          self.cosine_features, tuple(self.f_hidden)))

    def vae(self, act_dim: int) -> VAE:
        return VAE(act_dim, 2 * act_dim, tuple(self.vae_hidden))

    def actor(self, act_dim: int) -> PerturbationActor:
        return PerturbationActor(act_dim, tuple(self.perturb_hidden), self.perturbation)


@dataclasses.dataclass(frozen=True)
class ORAACCriticNet:
    """`networks.ORAACCritic` read as the update, the risk estimate (`risk.risk_values`) and
    the diagnostics read a `networks.Critic`: params on a leading ensemble axis; an IQN
    (`kind`), read at any fractions."""

    module: ORAACCritic
    kind: str = "iqn"

    def init(self, key, obs_dim: int, act_dim: int, ensemble: int = 1):
        obs, act, tau = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim)), jnp.full((1, 4), 0.5)
        keys = jax.random.split(key, ensemble)
        return jax.vmap(lambda k: self.module.init(k, obs, act, tau))(keys)

    def quantiles(self, params, obs, act, fractions: Fractions):
        """Z at `fractions` for every member of the ensemble. -> [E, ..., N]."""
        lead = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
        obs = jnp.broadcast_to(obs, lead + obs.shape[-1:])
        act = jnp.broadcast_to(act, lead + act.shape[-1:])
        return jax.vmap(lambda p: self.module.apply(p, obs, act, fractions.tau))(params)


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
    # `vae_plateau`'s record: the last `vae_stop_window` recorded VAE losses (a ring), how
    # many were recorded, the count of consecutive plateaued records, whether the VAE is frozen
    vae_losses: jax.Array
    vae_records: jax.Array
    vae_plateau_count: jax.Array
    vae_frozen: jax.Array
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
        step=jnp.asarray(0, jnp.int32), vae_losses=jnp.zeros(config.vae_stop_window),
        vae_records=jnp.asarray(0, jnp.int32), vae_plateau_count=jnp.asarray(0, jnp.int32),
        vae_frozen=jnp.asarray(False), act_dim=act_dim,
    )


def shared_fractions(key, batch_size: int, n: int) -> Fractions:
    """N sorted U(0, 1) fractions drawn once and shared by every sample, weighted 1/N as
    ORAAC's IQN loss averages them. -> [B, N]."""
    drawn = sample_fractions(ORAAC_FRACTIONS, key, 1, n)  # [1, N]
    return Fractions(jnp.broadcast_to(drawn.tau, (batch_size, n)),
                     jnp.broadcast_to(drawn.widths, (batch_size, n)), full=True)


def actor_fractions(config: ORAACConfig, critic, risk: RiskMeasure, key, batch_size: int):
    """The actor's K fractions and their weights, [B, K] each: one set drawn for every state
    (`actor_fractions = "shared"`, O-RAAC's) or one per state ("per-sample")."""
    shared = config.actor_fractions == "shared"
    fractions, weights = risk_fractions(critic, risk, key, 1 if shared else batch_size,
                                        config.risk_fractions, ORAAC_FRACTIONS)
    if not shared:
        return fractions, weights
    shape = (batch_size, config.risk_fractions)
    return (Fractions(jnp.broadcast_to(fractions.tau, shape),
                      jnp.broadcast_to(fractions.widths, shape), fractions.full),
            jnp.broadcast_to(weights, shape))


def vae_plateau(config: ORAACConfig, losses, records, count, frozen, loss, step):
    """O-RAAC's rule for stopping the VAE (`ORAAC.train`), one update of it; pure, jittable.

    At update `step` (0-based: O-RAAC's `num_train_steps`) with the VAE still training, its
    loss (before this update's step) is recorded when step > `vae_stop_start` and step is a
    multiple of `vae_stop_every`. A record made when more than `vae_stop_window` exist checks
    the last `vae_stop_window`: max - min <= `vae_stop_tolerance` adds one to the count, else
    it is reset to 0. The count reaching `vae_stop_patience` freezes the VAE; this update
    still steps it. losses [W] (a ring of the last W records), records, count: int32 [],
    frozen: bool [] -> the same four, updated.
    """
    window = losses.shape[-1]
    record = (~frozen) & (step > config.vae_stop_start) & (step % config.vae_stop_every == 0)
    losses = jnp.where(record, losses.at[records % window].set(loss), losses)
    records = records + record.astype(records.dtype)
    flat = jnp.max(losses) - jnp.min(losses) <= config.vae_stop_tolerance
    count = jnp.where(record & (records > window), jnp.where(flat, count + 1, 0), count)
    return losses, records, count, frozen | (count >= config.vae_stop_patience)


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

    def vae_step(operand):
        params, opt = operand
        (total, (recon, kl)), grads = jax.value_and_grad(vae_loss_fn, has_aux=True)(params)
        updates, opt = vae_tx.update(grads, opt, params)
        return (optax.apply_updates(params, updates), opt), (total, recon, kl)

    def vae_hold(operand):  # frozen: parameters and optimizer kept, the loss only logged
        total, (recon, kl) = vae_loss_fn(operand[0])
        return operand, (total, recon, kl)

    vae_operand = (state.vae_params, state.vae_opt)
    if config.vae_stop == "never":
        (vae_params, vae_opt), (vae_total, recon, kl) = vae_step(vae_operand)
        plateau = (state.vae_losses, state.vae_records, state.vae_plateau_count,
                   state.vae_frozen)
    else:
        (vae_params, vae_opt), (vae_total, recon, kl) = jax.lax.cond(
            state.vae_frozen, vae_hold, vae_step, vae_operand)
        plateau = vae_plateau(config, state.vae_losses, state.vae_records,
                              state.vae_plateau_count, state.vae_frozen, vae_total, state.step)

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
    risk_at, risk_weights = actor_fractions(config, critic, risk, keys[5], batch_size)

    def actor_loss_fn(actor_params):
        action = policy_action(config, actor_params, vae_params, batch.obs, keys[4], act_dim)
        value = risk_values(critic, critic_params, batch.obs, action, risk_at,
                            risk_weights)[0]  # [B]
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
        critic_opt=critic_opt, actor_opt=actor_opt, vae_opt=vae_opt, step=state.step + 1,
        vae_losses=plateau[0], vae_records=plateau[1], vae_plateau_count=plateau[2],
        vae_frozen=plateau[3])
    metrics = dict(critic_loss=critic_loss, qr_loss=critic_loss, actor_loss=actor_loss,
                   risk_value=-actor_loss, vae_loss=vae_total, vae_reconstruction=recon,
                   vae_kl=kl, vae_frozen=plateau[3].astype(jnp.float32),
                   target_mean=jnp.mean(target))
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
