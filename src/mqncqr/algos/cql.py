"""CQL (Kumar et al. 2020): SAC with twin scalar Q networks and the CQL(H) penalty of
docs/algorithm.md#the-cqr-penalty on Q. Risk-neutral by nature: it learns the expected return only.

Read top to bottom: config -> state -> critic loss (TD + penalty) -> Lagrange -> actor
(SAC) -> temperature -> soft target update (`actor_first`: the released code's order). It
shares the penalty's actions, the gap and the Lagrange rule with MQN-CQR, so the two differ
only in the critic.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import optax

from mqncqr.algos.common import (
    cql_penalty_actions,
    soft_update,
    target_entropy_of,
    temperature_step,
    warm_start_actor_loss,
)
from mqncqr.algos.mqn_cqr import TrainState
from mqncqr.data.dataset import Batch
from mqncqr.losses import conservative_term, cql_gap, lagrange_alpha, lagrange_loss
from mqncqr.networks import (
    ScalarQ,
    TanhGaussianActor,
    ensemble_apply,
    ensemble_init,
    tanh_gaussian_sample,
)
from mqncqr.validation import check_fields


@dataclasses.dataclass(frozen=True)
class CQLConfig:
    """Every hyperparameter of CQL(H); the shared ones default as in MQN-CQR."""

    hidden: int = 256
    """Hidden width of each Q network."""
    q_layers: int = 3
    """Hidden layers of each Q network (3 x 256, as in CQL; the release's `sac/cql.py` has 2,
    preset `cql-released`; see docs/algorithm.md)."""
    actor_hidden: int = 256
    """Actor hidden width (two layers)."""
    gamma: float = 0.99
    """Discount factor."""
    target_update_rate: float = 5e-3
    """Soft target update rate (Polyak)."""
    critic_lr: float = 3e-4
    """Q networks' Adam learning rate."""
    actor_lr: float = 3e-5
    """Actor Adam learning rate."""
    batch_size: int = 256
    """Minibatch size B."""
    cql_penalty: bool = True
    """Apply the CQL(H) penalty; off, this is offline SAC (the `sac` bench case)."""
    min_z_weight: float = 10.0
    """Weight w of the CQL(H) penalty (the name is shared with MQN-CQR)."""
    lagrange_threshold: float = 10.0
    """Lagrange threshold; <= 0 turns the Lagrange multiplier off (fixed weight w)."""
    lagrange_lr: float = 3e-4
    """Adam learning rate of log alpha'."""
    num_penalty_actions: int = 10
    """Actions per source (uniform, pi(s), pi(s')); 3x this many per state."""
    learn_alpha: bool = True
    """Learn the entropy temperature (else keep it fixed at `alpha`)."""
    alpha: float = 0.2
    """Entropy temperature: the fixed value, and the initial value when learned unless
    `alpha_init` is set."""
    alpha_init: float | None = None
    """Initial value of the learned temperature; None: `alpha`. (The release's CQL starts a
    learned one at 1, log alpha 0, and keeps a fixed one at 0.2.)"""
    alpha_lr: float = 3e-4
    """Adam learning rate of log alpha."""
    target_entropy: float | None = None
    """Target entropy of the learned temperature; None means -|A|."""
    backup_entropy: bool = True
    """Subtract alpha log pi(a'|s') in the TD target (soft Q-learning)."""
    bc_warmup_steps: int = 0
    """Updates at the start in which the actor clones the dataset's actions instead of
    maximising Q (CQL's `policy_eval_start`; 0 = none)."""
    actor_first: bool = False
    """Update in the released code's order (`sac/cql.py`; preset `cql-released`): (1) the
    learned temperature, from the log-probabilities of the actor's sample, whose new alpha
    the actor's loss and the TD target then use; (2) the actor, against the Q networks as
    the update starts (before their step); (3) the Q networks, whose TD target and penalty
    actions sample the policy as the update starts (drawn before the actor's step); (4) the
    Lagrange multiplier, from the gap of the Q networks before their step; (5) the targets.
    The actor and the Q networks both step from the update's starting parameters. Off
    (default): the Q networks, the Lagrange multiplier, the actor against the stepped Q
    networks, the temperature (every part uses the alpha the update starts with), targets."""
    diagnostics_batch: int = 32
    """Samples of each minibatch used for Q of data vs random actions (0 turns them off)."""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        check_fields(self, counts=("hidden", "q_layers", "actor_hidden", "batch_size",
                                   "num_penalty_actions"),
                     positive=("critic_lr", "actor_lr", "lagrange_lr", "alpha_lr", "alpha")
                     + (("alpha_init",) if self.alpha_init is not None else ()),
                     unit=("gamma",), rates=("target_update_rate",),
                     nonnegative=("min_z_weight", "bc_warmup_steps"))

    @property
    def q_net(self) -> ScalarQ:
        return ScalarQ(self.hidden, self.q_layers)


def _optimizers(config: CQLConfig):
    return (optax.adam(config.actor_lr), optax.adam(config.critic_lr),
            optax.adam(config.alpha_lr), optax.adam(config.lagrange_lr))


def init(config: CQLConfig, obs_dim: int, act_dim: int, key) -> TrainState:
    """Fresh parameters; twin Q networks stacked on a leading axis, targets exact copies."""
    config.validate()
    actor_key, critic_key = jax.random.split(key)
    actor_params = TanhGaussianActor(act_dim, config.actor_hidden).init(
        actor_key, jnp.zeros((1, obs_dim)))
    q_params = ensemble_init(config.q_net, critic_key, jnp.zeros((1, obs_dim)),
                             jnp.zeros((1, act_dim)))
    actor_tx, critic_tx, alpha_tx, lagrange_tx = _optimizers(config)
    alpha = config.alpha if config.alpha_init is None else config.alpha_init
    log_alpha = jnp.asarray(math.log(alpha), jnp.float32)
    log_alpha_prime = jnp.asarray(0.0, jnp.float32)
    copy = lambda tree: jax.tree.map(jnp.array, tree)  # noqa: E731
    return TrainState(
        actor_params=actor_params, critic_params=q_params, target_critic_params=copy(q_params),
        target_actor_params={}, actor_opt=actor_tx.init(actor_params),
        critic_opt=critic_tx.init(q_params), log_alpha=log_alpha,
        alpha_opt=alpha_tx.init(log_alpha), log_alpha_prime=log_alpha_prime,
        lagrange_opt=lagrange_tx.init(log_alpha_prime), step=jnp.asarray(0, jnp.int32),
        act_dim=act_dim,
    )


def penalty_gaps(config: CQLConfig, q_params, obs, actions, ood_action, ood_logq):
    """CQL(H) gap per Q network (docs/algorithm.md#the-cqr-penalty) and Q of the dataset actions.

    obs [B, S], actions [B, A], ood_action [B, M, A], ood_logq [B, M] -> gaps [E], q [E, B].
    """
    q = ensemble_apply(config.q_net, q_params, obs, actions)  # [E, B]
    q_ood = ensemble_apply(config.q_net, q_params, obs[:, None, :], ood_action)  # [E, B, M]
    gaps = jax.vmap(cql_gap, in_axes=(0, None, 0))(q_ood, ood_logq, q[..., None])  # [E]
    return gaps, q


def update(config: CQLConfig, state: TrainState, batch: Batch, key):
    """One CQL update: Q networks, Lagrange, actor, temperature, targets (with `actor_first`
    temperature, actor, Q networks, Lagrange, targets). Pure; jit it."""
    q_net = config.q_net
    act_dim = batch.actions.shape[1]
    actor = TanhGaussianActor(act_dim, config.actor_hidden)
    actor_tx, critic_tx, alpha_tx, lagrange_tx = _optimizers(config)
    keys = jax.random.split(key, 4)

    def actor_step(q_params, alpha):
        """The SAC actor's step: maximise min_k Q_k(s, a) of `q_params` minus the entropy
        cost. -> (actor params, optimiser state, loss, log pi [B] of its sample, mean Q)."""
        def actor_loss_fn(actor_params):
            mean, log_std = actor.apply(actor_params, batch.obs)  # [B, A] each
            action, logp = tanh_gaussian_sample(keys[2], mean, log_std)
            q_pi = jnp.mean(jnp.min(ensemble_apply(q_net, q_params, batch.obs, action), axis=0))
            loss = warm_start_actor_loss(state.step, config.bc_warmup_steps,
                                         jnp.mean(alpha * logp), q_pi, mean, log_std,
                                         batch.actions)
            return loss, (logp, q_pi)

        (loss, (logp, q_pi)), grads = jax.value_and_grad(
            actor_loss_fn, has_aux=True)(state.actor_params)
        updates, opt = actor_tx.update(grads, state.actor_opt, state.actor_params)
        return optax.apply_updates(state.actor_params, updates), opt, loss, logp, q_pi

    def temperature(logp):
        """The learned temperature's step from log pi [B] of the actor's sample."""
        if not config.learn_alpha:
            return state.log_alpha, state.alpha_opt
        return temperature_step(state.log_alpha, state.alpha_opt, alpha_tx, logp,
                                target_entropy_of(config, act_dim))

    def alpha_of(log_alpha):
        return jnp.exp(log_alpha) if config.learn_alpha else jnp.asarray(config.alpha)

    # ---- `actor_first` (the released code): temperature, then the actor on the unstepped Q ----
    log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
    if config.actor_first:
        _, first_logp = tanh_gaussian_sample(  # the sample of the actor's loss (keys[2])
            keys[2], *actor.apply(state.actor_params, batch.obs))
        log_alpha, alpha_opt = temperature(first_logp)
        actor_result = actor_step(state.critic_params, alpha_of(log_alpha))
    alpha = alpha_of(log_alpha)

    # ---- TD target: min over the twin target Q networks ----
    next_action, next_logp = tanh_gaussian_sample(
        keys[0], *actor.apply(state.actor_params, batch.next_obs))  # [B, A], [B]
    q_next = jnp.min(ensemble_apply(q_net, state.target_critic_params, batch.next_obs,
                                    next_action), axis=0)  # [B]
    soft_bonus = alpha * next_logp if config.backup_entropy else 0.0
    target = jax.lax.stop_gradient(
        batch.rewards + config.gamma * (1.0 - batch.dones) * (q_next - soft_bonus))  # [B]
    if config.cql_penalty:
        ood_action, ood_logq = cql_penalty_actions(
            keys[1], actor, state.actor_params, batch.obs, batch.next_obs,
            config.num_penalty_actions)  # [B, 3M, A], [B, 3M]

    def critic_loss_fn(q_params):
        if not config.cql_penalty:  # SAC
            q = ensemble_apply(q_net, q_params, batch.obs, batch.actions)  # [E, B]
            td = jnp.mean((q - target[None]) ** 2, axis=1)  # [E]
            return jnp.sum(td), (jnp.mean(td), jnp.zeros(td.shape))
        gaps, q = penalty_gaps(config, q_params, batch.obs, batch.actions, ood_action, ood_logq)
        td = jnp.mean((q - target[None]) ** 2, axis=1)  # [E]
        penalty = conservative_term(gaps, state.log_alpha_prime, config.min_z_weight,
                                    config.lagrange_threshold)
        return jnp.sum(td) + penalty, (jnp.mean(td), gaps)

    (critic_loss, (td_loss, gaps)), grads = jax.value_and_grad(
        critic_loss_fn, has_aux=True)(state.critic_params)
    updates, critic_opt = critic_tx.update(grads, state.critic_opt, state.critic_params)
    q_params = optax.apply_updates(state.critic_params, updates)

    # ---- Lagrange multiplier: from the value of the gap only ----
    log_alpha_prime, lagrange_opt = state.log_alpha_prime, state.lagrange_opt
    if config.cql_penalty and config.lagrange_threshold > 0:
        lag_grad = jax.grad(lagrange_loss)(log_alpha_prime, gaps, config.min_z_weight,
                                          config.lagrange_threshold)
        lag_update, lagrange_opt = lagrange_tx.update(lag_grad, lagrange_opt)
        log_alpha_prime = optax.apply_updates(log_alpha_prime, lag_update)

    # ---- default order: the actor on the stepped Q networks, then the temperature ----
    if not config.actor_first:
        actor_result = actor_step(q_params, alpha)
        log_alpha, alpha_opt = temperature(actor_result[3])  # log pi of the actor's sample
    actor_params, actor_opt, actor_loss, logp, q_policy = actor_result

    new_state = state.replace(
        actor_params=actor_params, critic_params=q_params,
        target_critic_params=soft_update(state.target_critic_params, q_params,
                                         config.target_update_rate),
        actor_opt=actor_opt, critic_opt=critic_opt, log_alpha=log_alpha, alpha_opt=alpha_opt,
        log_alpha_prime=log_alpha_prime, lagrange_opt=lagrange_opt, step=state.step + 1,
    )
    metrics = dict(critic_loss=critic_loss, td_loss=td_loss, cql_gap=jnp.mean(gaps),
                   alpha_prime=lagrange_alpha(log_alpha_prime), actor_loss=actor_loss,
                   risk_value=q_policy, entropy=-jnp.mean(logp), alpha=alpha,
                   target_mean=jnp.mean(target))
    if config.diagnostics_batch > 0:  # no quantiles: only Q of data vs random actions (Fig. 8)
        head = jax.tree.map(lambda x: x[: config.diagnostics_batch], batch)
        random_action = jax.random.uniform(keys[3], head.actions.shape, minval=-1, maxval=1)
        first = jax.tree.map(lambda p: p[0], q_params)
        metrics.update(q_data=jnp.mean(q_net.apply(first, head.obs, head.actions)),
                       q_random=jnp.mean(q_net.apply(first, head.obs, random_action)))
    return new_state, metrics


def q_values(config: CQLConfig, state: TrainState, obs, action):
    """Q of both networks. -> [2, ...]."""
    return ensemble_apply(config.q_net, state.critic_params, obs, action)
