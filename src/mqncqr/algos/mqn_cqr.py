"""MQN-CQR (Algorithm 1 of the paper): config, train state and one jitted update.

Read top to bottom: config -> state -> the penalty's fraction and gaps (eq. 15, CQL(H)) ->
the critic loss (the quantile loss of eq. 18-20 + penalty) -> the actor's risk (eq. 21) ->
`update`: TD target, critic step, Lagrange and temperature steps, actor step, soft targets,
diagnostics. The same update with ``critic="iqn"`` is IQN-CQR / CODAC (the paper's Fig. 7
ablation).

This is the reference computation: every quantile set read whole by
`networks.Critic.quantiles`. On a CPU the config's `execution` (default `auto`) hands the
critic loss, the actor's risk and the TD target's read to `fast.mqn_cqr`, which computes the
same values and gradients faster (tests/test_fast_equals_plain.py).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mqncqr.algos.common import (
    cql_penalty_actions,
    deterministic_action,
    soft_update,
    target_entropy_of,
    temperature_step,
    warm_start_actor_loss,
)
from mqncqr.data.dataset import Batch
from mqncqr.diagnostics import crossing_ratio, tail_means
from mqncqr.fast import EXECUTIONS, PLANS, ExecutionPlan, execution_plan
from mqncqr.fast import mqn_cqr as fast_mqn_cqr
from mqncqr.fractions import SCHEMES, Fractions, fixed_fractions, sample_fractions
from mqncqr.losses import (
    cql_gap,
    lagrange_alpha,
    lagrange_loss,
    location_gap,
    penalty_loss,
    quantile_huber_loss,
)
from mqncqr.networks import (
    ANCHORS,
    GAP_WEIGHTS,
    NONNEGS,
    Critic,
    TanhGaussianActor,
    tanh_gaussian_sample,
)
from mqncqr.risk import RiskMeasure, risk_fractions, risk_values
from mqncqr.validation import FieldError, check_fields

PENALTIES = ("cql", "paper", "none", "location")


# fields of older versions that changed speed or memory only, now `execution`'s
RETIRED_FIELDS = frozenset({"penalty_chunks", "penalty_by_fraction", "penalty_in_prediction",
                            "penalty_window", "penalty_batch_blocks", "critic_batch_blocks",
                            "matmul_dtype"})


def upgrade_saved_config(values: dict) -> dict:
    """A config.json's fields as this version reads them (`Algorithm.upgrade_config`): the
    retired speed fields dropped, bf16 matmuls kept as `execution = "cpu-bf16"`."""
    upgraded = {k: v for k, v in values.items() if k not in RETIRED_FIELDS}
    if values.get("matmul_dtype") == "bfloat16" and "execution" not in values:
        upgraded["execution"] = "cpu-bf16"
    return upgraded


@dataclasses.dataclass(frozen=True)
class MQNCQRConfig:
    """Every hyperparameter of MQN-CQR. Defaults: the paper's with the project's default MQN."""

    critic: str = "mqn"
    """Critic type: 'mqn' (monotonic, never crosses) or 'iqn' (ordinary; IQN-CQR / CODAC)."""
    anchor: str = "median"
    """MQN: where the base value sits, 'median' (default) or 'bottom' (paper eq. 13)."""
    gap_weight: str = "width"
    """MQN: gap weight c_j, 'width' = C * fraction spacing (default) or 'count' = 1/(10N)."""
    gap_scale: float = 32.0
    """MQN: the constant C of the 'width' gap weighting."""
    nonneg: str = "softplus"
    """MQN: non-negativity of the gaps, 'softplus' (default) or 'relu' (released code)."""
    grid_size: int = 8
    """MQN 'width': quadrature cells used to read fractions that do not cover (0, 1)."""
    hidden: int = 256
    """Critic hidden width H."""
    embed_dim: int = 64
    """Cosine embedding size E of the fraction features."""
    layer_norm_eps: float = 1e-6
    """Epsilon of the critics' LayerNorms: flax's 1e-6 (default) or PyTorch's 1e-5 (released
    code)."""
    actor_hidden: int = 256
    """Actor hidden width (two layers)."""
    tanh_log_prob_eps: float = 0.0
    """The tanh correction of the actor's log-probabilities (see docs/algorithm.md): 0 computes
    log(1 - tanh(u)^2) exactly (default); > 0 computes log(1 - tanh(u)^2 + eps) as the
    released code does, with 1e-6 (`networks.tanh_gaussian_log_prob`)."""
    n_quantiles: int = 32
    """N: fractions per sample for the prediction."""
    n_target_quantiles: int = 32
    """N': fractions per sample for the TD target."""
    n_risk_quantiles: int = 32
    """K: fractions used to estimate the actor's risk value."""
    fraction_scheme: str = "iqn"
    """Fraction sampling scheme: 'iqn' (released), 'uniform', 'fixed' or 'iid' (equal weights)."""
    risk: str = "neutral"
    """Risk measure of the actor: neutral, cvar:ETA, wang:BETA, cpw:ETA, pow:ETA."""
    released_cvar_clip: bool = False
    """Compatibility: the released code's CVaR weights (1/eta)1{tau<eta} clipped at 5 (CVaR
    only: the other risk measures are read as without it)."""
    gamma: float = 0.99
    """Discount factor."""
    kappa: float = 1.0
    """Huber threshold of the quantile loss."""
    target_update_rate: float = 5e-3
    """Soft target update rate (Polyak)."""
    target_policy: bool = False
    """Draw the TD target's next action from a soft-updated policy copy (released code)."""
    critic_lr: float = 3e-4
    """Critic Adam learning rate."""
    actor_lr: float = 3e-5
    """Actor Adam learning rate."""
    actor_lr_decay_start: int = 0
    """With `actor_lr_decay_steps` > 0: the update at which the actor's learning rate starts
    its cosine decay."""
    actor_lr_decay_steps: int = 0
    """Cosine-decay the actor's learning rate from `actor_lr` to 0 over this many updates,
    from `actor_lr_decay_start` on (0 at and after their end); 0 keeps it constant (the
    paper's). Lets the policy settle at the end of a run whose evaluations still swing
    (docs/pointmass.md)."""
    batch_size: int = 256
    """Minibatch size B."""
    penalty: str = "cql"
    """Conservative penalty: 'cql' (released, default), 'paper' (eq. 15), 'none', or
    'location' (MQN only): the `cql` gap read on the base value b(s, a) alone, so that it
    shifts every quantile of an action by the same amount and leaves the gaps, the shape of
    the distribution, to quantile regression (the shift c of the paper's eq. 32;
    docs/stochastic_mujoco.md). Tasks set their own: none on the built-in tasks, and for an
    MQN on a dataset file 'location' under a fixed weight (`tasks.FILE_CONFIG`)."""
    penalty_fraction_per_state: bool = False
    """IQN: draw the penalty's fraction as CODAC does (`distributional/codac.py` of
    JasonMa2016/CODAC): one index per update into the prediction's sorted sets, each state
    reading its own set's fraction there, tau_c(s) = tau_hat(s)[index]; off (default): one
    tau_c ~ U(0, 1) shared by the batch. (An MQN under `count` reads each state's set at one
    index either way; under `width` it is refused.)"""
    min_z_weight: float = 10.0
    """Weight w (alpha of eq. 15) of the conservative penalty."""
    lagrange_threshold: float = 10.0
    """'cql' Lagrange threshold kappa_lag; <= 0 turns the Lagrange multiplier off."""
    lagrange_lr: float = 3e-4
    """Adam learning rate of log alpha'."""
    num_penalty_actions: int = 10
    """'cql': actions per source (uniform, pi(s), pi(s')); 3x this many per state."""
    learn_alpha: bool = True
    """Learn the entropy temperature (else keep it fixed at `alpha`)."""
    alpha: float = 0.2
    """Entropy temperature: the fixed value, and the initial value when learned unless
    `alpha_init` is set."""
    alpha_init: float | None = None
    """Initial value of the learned temperature; None: `alpha`. (The released code starts a
    learned one at 1, log alpha 0, and keeps a fixed one at 0.2.)"""
    alpha_lr: float | None = 3e-4
    """Adam learning rate of log alpha; None: the actor's `actor_lr` (the released code's
    choice; the constant rate, without the actor's decay)."""
    temperature_first: bool = False
    """Learned temperature: step it first, from the log-probabilities of the actor's sample,
    and use the new alpha in this update's TD target and actor loss (released code); off
    (default): both use the alpha the update starts with, and the step comes last."""
    target_entropy: float | None = None
    """Target entropy of the learned temperature; None means -|A|."""
    backup_entropy: bool = True
    """Subtract alpha log pi(a'|s') in the TD target (eq. 18). Off, the critic learns the
    distribution of the return itself; on an episodic task the soft bonus can make never
    reaching a terminal goal worth more than reaching it (measured on PointMass)."""
    bc_warmup_steps: int = 0
    """Updates at the start in which the actor clones the dataset's actions instead of
    maximising the risk of Z (the release's `use_bc` with `policy_eval_start`; 0 = none)."""
    diagnostics_batch: int = 32
    """Samples of each minibatch used for the training diagnostics (crossing ratio, Z tails; 0
    turns them off)."""
    execution: str = "auto"
    """How the update is executed, never what it computes (`fast.ExecutionPlan`): 'plain'
    (the critic's quantiles read whole, the reference), 'cpu' (reads by fraction, through
    windows and in blocks of the batch: the same numbers, faster on a CPU), 'cpu-bf16' (and
    bf16 matmul inputs: within 1% of fp32), or 'auto' (default: 'cpu' on a CPU backend,
    else 'plain'; docs/performance.md)."""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        choices = dict(critic=("mqn", "iqn"), anchor=ANCHORS, gap_weight=GAP_WEIGHTS,
                       nonneg=NONNEGS, fraction_scheme=SCHEMES, penalty=PENALTIES,
                       execution=EXECUTIONS)
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise FieldError(name, getattr(self, name), f"is not one of {allowed}")
        check_fields(self, counts=("hidden", "embed_dim", "actor_hidden", "n_quantiles",
                                   "n_target_quantiles", "n_risk_quantiles", "batch_size",
                                   "num_penalty_actions", "grid_size"),
                     positive=("critic_lr", "actor_lr", "lagrange_lr", "gap_scale", "kappa",
                               "alpha", "layer_norm_eps")
                     + tuple(name for name in ("alpha_lr", "alpha_init")
                             if getattr(self, name) is not None),
                     unit=("gamma",), rates=("target_update_rate",),
                     nonnegative=("min_z_weight", "actor_lr_decay_start",
                                  "actor_lr_decay_steps", "tanh_log_prob_eps",
                                  "bc_warmup_steps"))
        RiskMeasure.parse(self.risk)
        if self.penalty == "location" and self.critic != "mqn":
            raise FieldError("penalty", self.penalty, "needs critic='mqn' (its base value b(s, "
                             "a) is what it moves; an IQN critic has none)")

    @property
    def critic_net(self) -> Critic:
        matmul_dtype = PLANS[self.execution].matmul_dtype if self.execution in PLANS else (
            "float32")  # `auto` never takes bf16
        return Critic(self.critic, self.hidden, self.embed_dim, self.anchor, self.gap_weight,
                      self.gap_scale, self.nonneg, self.grid_size, matmul_dtype,
                      layer_norm_eps=self.layer_norm_eps)


@struct.dataclass
class TrainState:
    actor_params: dict
    critic_params: dict  # twin critics stacked on a leading axis of size 2
    target_critic_params: dict
    target_actor_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    log_alpha: jax.Array
    alpha_opt: optax.OptState
    log_alpha_prime: jax.Array
    lagrange_opt: optax.OptState
    step: jax.Array
    act_dim: int = struct.field(pytree_node=False, default=1)


def actor_learning_rate(config: MQNCQRConfig):
    """The actor's learning rate: `actor_lr`, or a schedule of the update count that holds it
    until `actor_lr_decay_start` and then decays it to 0 along a cosine over
    `actor_lr_decay_steps` updates."""
    if config.actor_lr_decay_steps <= 0:
        return config.actor_lr
    return optax.join_schedules(
        [optax.constant_schedule(config.actor_lr),
         optax.cosine_decay_schedule(config.actor_lr, config.actor_lr_decay_steps)],
        [config.actor_lr_decay_start])


def _optimizers(config: MQNCQRConfig):
    alpha_lr = config.actor_lr if config.alpha_lr is None else config.alpha_lr
    return (optax.adam(actor_learning_rate(config)), optax.adam(config.critic_lr),
            optax.adam(alpha_lr), optax.adam(config.lagrange_lr))


def init(config: MQNCQRConfig, obs_dim: int, act_dim: int, key) -> TrainState:
    """Fresh parameters; target networks start as exact copies of the online ones."""
    config.validate()
    actor_key, critic_key = jax.random.split(key)
    actor = TanhGaussianActor(act_dim, config.actor_hidden)
    actor_params = actor.init(actor_key, jnp.zeros((1, obs_dim)))
    critic_params = config.critic_net.init(critic_key, obs_dim, act_dim, ensemble=2)
    actor_tx, critic_tx, alpha_tx, lagrange_tx = _optimizers(config)
    alpha = config.alpha if config.alpha_init is None else config.alpha_init
    log_alpha = jnp.asarray(math.log(alpha), jnp.float32)
    log_alpha_prime = jnp.asarray(0.0, jnp.float32)
    copy = lambda tree: jax.tree.map(jnp.array, tree)  # noqa: E731
    return TrainState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=copy(critic_params),
        target_actor_params=copy(actor_params),
        actor_opt=actor_tx.init(actor_params),
        critic_opt=critic_tx.init(critic_params),
        log_alpha=log_alpha,
        alpha_opt=alpha_tx.init(log_alpha),
        log_alpha_prime=log_alpha_prime,
        lagrange_opt=lagrange_tx.init(log_alpha_prime),
        step=jnp.asarray(0, jnp.int32),
        act_dim=act_dim,
    )


def penalty_fraction(config: MQNCQRConfig, key, pred: Fractions, lead: tuple) -> tuple:
    """The fraction tau_c at which the penalty reads Z (drawn once per update).

    Returns (fractions to evaluate, index to read or None). Under `count` it is a random index
    into the prediction's sorted set (released code); an IQN with
    `penalty_fraction_per_state` reads each state's own prediction fraction at one random
    index, tau [B, 1.., 1] (CODAC's); otherwise tau_c ~ U(0, 1), read alone (IQN) or through
    the grid between the anchor and tau_c (MQN `width`), shared by every state.
    """
    if config.critic == "mqn" and config.gap_weight == "count":
        index = jax.random.randint(key, (), 0, pred.tau.shape[-1])
        return Fractions(pred.tau[:, None, :], pred.widths[:, None, :], True), index  # [B,1,N]
    if config.penalty_fraction_per_state:
        if config.critic != "iqn":
            raise FieldError("penalty_fraction_per_state", True, "needs critic='iqn' (an MQN "
                             "under `count` reads each state's set at one index already; "
                             "under `width` at one tau_c for the batch)")
        index = jax.random.randint(key, (), 0, pred.tau.shape[-1])
        tau = jax.lax.dynamic_index_in_dim(pred.tau, index, axis=-1)  # [B, 1]
        tau = tau.reshape(tau.shape[:1] + (1,) * len(lead))  # [B, 1.., 1]: a state's own
        return Fractions(tau, jnp.ones_like(tau), full=False), 0
    tau_c = jax.random.uniform(key, (), minval=1e-3, maxval=1 - 1e-3)
    tau = jnp.full((1,) * len(lead) + (1,), tau_c)  # shared by every input: embedded once
    return Fractions(tau, jnp.ones_like(tau), full=False), 0


def penalty_gaps(config: MQNCQRConfig, critic: Critic, params, batch: Batch, z_data,
                 ood: tuple):
    """The conservative gap of every critic (docs/algorithm.md#the-cqr-penalty). -> [E].

    `cql`: E_s[logsumexp_m (Z_k(s, a_m, tau_c) - log q(a_m))] - E_D[mean_i Z_k(s, a, tau_i)]
    (`losses.cql_gap`); `paper` (eq. 15): the mean of Z_k(s, a, tau_c) over the sampled
    actions; `location`: the `cql` gap of the base values b_k(s, a) (`losses.location_gap`);
    `none`: 0. z_data [E, B, N]: the prediction's Z of the dataset actions; ood: the
    penalty's (actions [B, M, A], log q [B, M], fractions, index).
    """
    ood_action, ood_logq, fractions, index = ood
    if config.penalty == "none":
        return jnp.zeros(z_data.shape[0])
    if config.penalty == "location":  # Z = b + offsets: the base alone moves every quantile
        b_ood = critic.base_values(params, batch.obs[:, None, :], ood_action)  # [E, B, M]
        b_data = critic.base_values(params, batch.obs, batch.actions)  # [E, B]
        return jax.vmap(location_gap, in_axes=(0, None, 0))(b_ood, ood_logq, b_data)
    z_ood = critic.quantiles(params, batch.obs[:, None, :], ood_action,
                             fractions)[..., index]  # [E, B, M]: Z_k(s, a_m, tau_c)
    if config.penalty == "cql":
        return jax.vmap(cql_gap, in_axes=(0, None, 0))(z_ood, ood_logq, z_data)
    return jnp.mean(z_ood, axis=(1, 2))  # eq. 15: push Z of policy actions down


def critic_loss(critic_params, config: MQNCQRConfig, plan: ExecutionPlan, batch: Batch,
                pred: Fractions, target, target_weights, ood: tuple, log_alpha_prime):
    """The critic loss sum_k qr_k + penalty(gaps) (eq. 18-20, 15) -> (loss, (mean qr, gaps
    [E])). qr_k: the quantile Huber loss of critic k's Z(s, a, tau_i) at the dataset actions
    against the target [B, N'] (weights [B, N'], constants); the penalty: `penalty_gaps`
    through `losses.penalty_loss` (Lagrange-scaled for `cql` and `location`). Under a fast
    plan, `fast.mqn_cqr.critic_loss` computes the same value and gradient."""
    if not plan.plain:
        return fast_mqn_cqr.critic_loss(critic_params, config, plan, batch, pred, target,
                                        target_weights, ood, log_alpha_prime)
    critic = config.critic_net
    with jax.named_scope("prediction"):
        z = critic.quantiles(critic_params, batch.obs, batch.actions, pred)  # [E, B, N]
    qr = jax.vmap(lambda zk: quantile_huber_loss(zk, pred.tau, target, target_weights,
                                                 config.kappa))(z)  # [E]
    with jax.named_scope("penalty"):
        gaps = penalty_gaps(config, critic, critic_params, batch, z, ood)  # [E]
    penalty = penalty_loss(config.penalty, gaps, log_alpha_prime, config.min_z_weight,
                           config.lagrange_threshold)
    return jnp.sum(qr) + penalty, (jnp.mean(qr), gaps)


def actor_risk(config: MQNCQRConfig, plan: ExecutionPlan, critic: Critic, critic_params, obs,
               action, fractions: Fractions, weights):
    """mean_s min_k rho(Z_k(s, a)) (the actor's objective, eq. 21), differentiable in the
    actions: rho(Z) = sum_j weights_j Z(tau_j) at the risk's fractions. obs [B, S], action
    [B, A], fractions and weights [B, K] (`risk.risk_fractions`). Under a fast plan,
    `fast.mqn_cqr.actor_risk_sum` computes the same number."""
    if not plan.plain:
        return fast_mqn_cqr.actor_risk_sum(config, plan, critic, critic_params, obs, action,
                                           fractions, weights) / obs.shape[0]
    values = risk_values(critic, critic_params, obs, action, fractions, weights)  # [E, B]
    return jnp.mean(jnp.min(values, axis=0))


def update(config: MQNCQRConfig, state: TrainState, batch: Batch, key,
           plan: ExecutionPlan | None = None):
    """One MQN-CQR update: critic, Lagrange, actor, temperature, targets. Pure; jit it.
    plan: how to execute it (default: the one `config.execution` names); every plan computes
    the same numbers (`fast`)."""
    plan = execution_plan(config.execution) if plan is None else plan
    critic = config.critic_net
    batch_size, act_dim = batch.actions.shape
    actor = TanhGaussianActor(act_dim, config.actor_hidden)
    risk = RiskMeasure.parse(config.risk)
    actor_tx, critic_tx, alpha_tx, lagrange_tx = _optimizers(config)
    keys = jax.random.split(key, 10)
    eps = config.tanh_log_prob_eps

    # ---- entropy temperature: stepped here with `temperature_first`, else after the actor ----
    log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
    if config.learn_alpha and config.temperature_first:  # the actor loss's sample (keys[7])
        _, logp = tanh_gaussian_sample(keys[7], *actor.apply(state.actor_params, batch.obs),
                                       eps=eps)
        log_alpha, alpha_opt = temperature_step(log_alpha, alpha_opt, alpha_tx, logp,
                                                target_entropy_of(config, act_dim))
    alpha = jnp.exp(log_alpha) if config.learn_alpha else jnp.asarray(config.alpha)

    # ---- TD target (eq. 18): min over the twin target critics, per fraction ----
    # (named scopes label each pass in profiles: scripts/trace_update.py)
    pred = sample_fractions(config.fraction_scheme, keys[0], batch_size, config.n_quantiles)
    targ = sample_fractions(config.fraction_scheme, keys[1], batch_size,
                            config.n_target_quantiles)
    policy = state.target_actor_params if config.target_policy else state.actor_params
    with jax.named_scope("td_target"):
        next_action, next_logp = tanh_gaussian_sample(
            keys[2], *actor.apply(policy, batch.next_obs), eps=eps)
        if plan.plain:
            z_next = critic.quantiles(state.target_critic_params, batch.next_obs, next_action,
                                      targ)  # [E, B, N']
        else:  # the same, read in blocks of the batch
            z_next = fast_mqn_cqr.target_quantiles(plan, critic, state.target_critic_params,
                                                   batch.next_obs, next_action, targ)
    z_next = jnp.min(z_next, axis=0)  # [B, N']
    not_done = (1.0 - batch.dones)[:, None]  # [B, 1]
    soft_bonus = alpha * next_logp[:, None] if config.backup_entropy else 0.0  # [B, 1]
    target = batch.rewards[:, None] + config.gamma * not_done * (z_next - soft_bonus)  # [B, N']
    target = jax.lax.stop_gradient(target)

    # ---- actions for the conservative penalty (never differentiated) ----
    if config.penalty in ("cql", "location"):
        ood_action, ood_logq = cql_penalty_actions(
            keys[3], actor, state.actor_params, batch.obs, batch.next_obs,
            config.num_penalty_actions, eps)  # [B, 3M, A], [B, 3M]
    else:
        ood_action, _ = tanh_gaussian_sample(
            keys[4], *actor.apply(state.actor_params, batch.obs), num=1, eps=eps)  # [B, 1, A]
        ood_action = jax.lax.stop_gradient(ood_action)
        ood_logq = jnp.zeros(ood_action.shape[:2])
    ood_fractions, ood_index = penalty_fraction(config, keys[6], pred, ood_action.shape[:2])

    ood = (ood_action, ood_logq, ood_fractions, ood_index)
    (critic_loss_value, (qr_loss, gaps)), grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic_params, config, plan, batch, pred, target, targ.weights, ood,
        state.log_alpha_prime)
    updates, critic_opt = critic_tx.update(grads, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, updates)

    # ---- Lagrange multiplier: from the value of the gap only ----
    log_alpha_prime, lagrange_opt = state.log_alpha_prime, state.lagrange_opt
    if config.penalty in ("cql", "location") and config.lagrange_threshold > 0:
        lag_grad = jax.grad(lagrange_loss)(log_alpha_prime, gaps, config.min_z_weight,
                                          config.lagrange_threshold)
        lag_update, lagrange_opt = lagrange_tx.update(lag_grad, lagrange_opt)
        log_alpha_prime = optax.apply_updates(log_alpha_prime, lag_update)

    # ---- actor (eq. 21): maximise the risk of Z minus the entropy cost ----
    risk_at, risk_weights = risk_fractions(critic, risk, keys[8], batch_size,
                                           config.n_risk_quantiles, config.fraction_scheme,
                                           config.released_cvar_clip)  # [B, K], [B, K]

    def actor_loss_fn(actor_params):
        mean, log_std = actor.apply(actor_params, jax.lax.stop_gradient(batch.obs))  # [B, A]
        action, logp = tanh_gaussian_sample(keys[7], mean, log_std, eps=eps)
        with jax.named_scope("actor_risk"):
            value = actor_risk(config, plan, critic, critic_params, batch.obs, action,
                               risk_at, risk_weights)  # mean_s min_k rho(Z_k(s, a))
        loss = warm_start_actor_loss(state.step, config.bc_warmup_steps, jnp.mean(alpha * logp),
                                     value, mean, log_std, batch.actions)
        return loss, (logp, value)

    (actor_loss, (logp, risk_value)), actor_grads = jax.value_and_grad(
        actor_loss_fn, has_aux=True)(state.actor_params)
    actor_updates, actor_opt = actor_tx.update(actor_grads, state.actor_opt, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, actor_updates)

    # ---- entropy temperature (unless stepped first) ----
    if config.learn_alpha and not config.temperature_first:
        log_alpha, alpha_opt = temperature_step(log_alpha, alpha_opt, alpha_tx, logp,
                                                target_entropy_of(config, act_dim))

    rate = config.target_update_rate
    new_state = TrainState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=soft_update(state.target_critic_params, critic_params, rate),
        target_actor_params=(soft_update(state.target_actor_params, actor_params, rate)
                             if config.target_policy else state.target_actor_params),
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        log_alpha=log_alpha,
        alpha_opt=alpha_opt,
        log_alpha_prime=log_alpha_prime,
        lagrange_opt=lagrange_opt,
        step=state.step + 1,
        act_dim=state.act_dim,
    )
    metrics = dict(
        critic_loss=critic_loss_value,
        qr_loss=qr_loss,
        cql_gap=jnp.mean(gaps),
        alpha_prime=lagrange_alpha(log_alpha_prime),
        actor_loss=actor_loss,
        risk_value=risk_value,
        entropy=-jnp.mean(logp),
        alpha=alpha,
        target_mean=jnp.mean(target),
    )
    if config.diagnostics_batch > 0:
        metrics.update(head_diagnostics(critic, critic_params, batch, config.diagnostics_batch,
                                        keys[9]))
    return new_state, metrics


def head_diagnostics(critic: Critic, critic_params, batch: Batch, rows: int, key) -> dict:
    """`critic_diagnostics` on `rows` of the batch's states and actions: every (B / rows)-th
    where that divides, else the first: spread so, a batch split across devices holds as many
    of them on each device."""
    size = batch.actions.shape[0]
    if size % rows == 0:
        pick = lambda x: x.reshape((rows, size // rows) + x.shape[1:])[:, 0]  # noqa: E731
    else:
        pick = lambda x: x[:rows]  # noqa: E731
    obs, actions = pick(batch.obs), pick(batch.actions)
    with jax.named_scope("diagnostics"):
        return critic_diagnostics(critic, critic_params, obs, actions, key)


def critic_diagnostics(critic: Critic, critic_params, obs, actions, key) -> dict:
    """Section V-C: crossing ratio, Z_low/Z_mean/Z_high on the batch's states and actions, Q of data
    vs random actions. obs [b, S], actions [b, A]."""
    batch_size, act_dim = actions.shape
    fixed = fixed_fractions(batch_size, 32)
    first = jax.tree.map(lambda p: p[:1], critic_params)  # critic 0 only
    z_data = jax.lax.stop_gradient(critic.quantiles(first, obs, actions, fixed)[0])
    random_action = jax.random.uniform(key, (batch_size, act_dim), minval=-1, maxval=1)
    z_rand = jax.lax.stop_gradient(critic.quantiles(first, obs, random_action, fixed)[0])
    z_low, z_mean, z_high = tail_means(z_data, fixed.tau)
    return dict(crossing_ratio=crossing_ratio(z_data), z_low=z_low, z_mean=z_mean,
                z_high=z_high, q_data=z_mean, q_random=jnp.mean(z_rand))


act = deterministic_action


def quantiles(config: MQNCQRConfig, state: TrainState, obs, action, fractions: Fractions):
    """Learned Z of both critics at the given fractions. -> [2, ..., N]."""
    return config.critic_net.quantiles(state.critic_params, obs, action, fractions)
