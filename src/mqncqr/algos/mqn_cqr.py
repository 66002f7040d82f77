"""MQN-CQR (Algorithm 1 of the paper): config, train state and one jitted update.

Read top to bottom: config -> state -> critic loss (TD + conservative penalty) -> Lagrange
and temperature steps -> actor loss (risk of Z) -> soft target update -> diagnostics.
The same update with ``critic="iqn"`` is IQN-CQR / CODAC (the paper's Fig. 7 ablation).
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
from mqncqr.blocks import block_sum, merge_blocks, split_blocks
from mqncqr.data.dataset import Batch
from mqncqr.diagnostics import crossing_ratio, tail_means
from mqncqr.fractions import SCHEMES, Fractions, fixed_fractions, sample_fractions
from mqncqr.losses import (
    conservative_term,
    cql_gap,
    cql_ood_logsumexp,
    lagrange_alpha,
    lagrange_loss,
    quantile_huber_loss,
)
from mqncqr.networks import (
    ANCHORS,
    GAP_WEIGHTS,
    MATMUL_DTYPES,
    NONNEGS,
    Critic,
    TanhGaussianActor,
    block_count,
    read_window,
    read_window_sizes,
    tanh_gaussian_sample,
)
from mqncqr.risk import RiskMeasure, risk_fractions, risk_values
from mqncqr.validation import FieldError, check_fields

PENALTIES = ("cql", "paper", "none", "location")


# fields of older versions that changed speed or memory only (`Algorithm.retired_fields`)
RETIRED_FIELDS = frozenset({"penalty_chunks"})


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
    penalty_by_fraction: bool = True
    """MQN: read the penalty's quantile (an index of a full sorted set under `count`, tau_c
    through its grid under `width`) one fraction at a time, visiting only the fractions it
    depends on (j <= index under the bottom anchor), in blocks of the batch, the gap's
    gradient computed with it block by block (`Critic.read_index_reduced`): the same gaps
    and gradients as evaluating the whole set at once (off), faster, in far less memory
    (docs/performance.md#the-penalty-read-one-fraction-at-a-time)."""
    penalty_in_prediction: bool = True
    """MQN `count` with the `paper` penalty: evaluate the penalty's policy action in the
    prediction's own pass, beside the dataset action at the same fractions (under `count`
    the penalty reads the prediction's set), its fraction features shared and its gradient
    computed block by block with the prediction's; off: the penalty on its own
    (`penalty_by_fraction`). The same gaps and gradients, one pass fewer
    (docs/performance.md#windowed-reads)."""
    penalty_window: bool = True
    """With `penalty_in_prediction`: evaluate the policy action only at the smallest window of
    the set's fractions (a multiple of N/8) that its index needs, j <= index under the bottom
    anchor (`networks.Critic.quantiles_and_read`, a `lax.switch` over the window sizes around
    each block's value and gradient), instead of all N: the same gaps and gradients, 50
    instead of 64 rows per state on average at N = 32 (docs/performance.md#windowed-reads)."""
    penalty_batch_blocks: int = 8
    """Most blocks of the batch for `penalty_by_fraction` (see `networks.block_count`): small
    blocks keep one fraction's activations in cache."""
    critic_batch_blocks: int = 8
    """Most blocks of the batch (see `networks.block_count`: a pass small enough to stay in
    cache whole, as on PointMass, is not split) for the critic's passes over the
    dataset actions and the actor's risk (1: the whole batch at once; with
    `penalty_in_prediction`, 1 + M times as many for the prediction's 1 + M actions per
    state, so that a block holds as many rows as without the penalty). The prediction's loss
    and the actor's risk are sums over states: each block's value and gradient are computed
    together while its activations are in cache (`blocks.block_sum`); the TD target is read
    in blocks. The same numbers as the whole batch (tests/test_mqn_cqr_update.py), with a
    smaller peak of memory (docs/performance.md#block-sums)."""
    matmul_dtype: str = "float32"
    """Critic hidden-layer matmuls: 'float32', or 'bfloat16' inputs with fp32 accumulation
    and fp32 results (parameters, losses and optimiser stay fp32)."""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        choices = dict(critic=("mqn", "iqn"), anchor=ANCHORS, gap_weight=GAP_WEIGHTS,
                       nonneg=NONNEGS, fraction_scheme=SCHEMES, penalty=PENALTIES,
                       matmul_dtype=MATMUL_DTYPES)
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise FieldError(name, getattr(self, name), f"is not one of {allowed}")
        check_fields(self, counts=("hidden", "embed_dim", "actor_hidden", "n_quantiles",
                                   "n_target_quantiles", "n_risk_quantiles", "batch_size",
                                   "num_penalty_actions", "grid_size",
                                   "penalty_batch_blocks", "critic_batch_blocks"),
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
        return Critic(self.critic, self.hidden, self.embed_dim, self.anchor, self.gap_weight,
                      self.gap_scale, self.nonneg, self.grid_size, self.matmul_dtype,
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


def _by_fraction_reading(config: MQNCQRConfig, critic: Critic, fractions: Fractions, index,
                         batch: int, m: int):
    """(fractions of a full sorted set, index into it, blocks of the batch) for reading the
    penalty one fraction at a time, or None when `penalty_by_fraction` does not apply."""
    if not (config.penalty_by_fraction and config.critic == "mqn"):
        return None
    tau = fractions.tau
    if not fractions.full:  # `width`: tau_c through the grid between the anchor and it
        tau, index = critic.grid_union(tau)
        index = index[..., 0]
    return tau, index, block_count(batch, m, config.penalty_batch_blocks)


def penalty_values(config: MQNCQRConfig, critic: Critic, params, obs, ood_action,
                   fractions: Fractions, index):
    """Z_k(s, a_m, tau_c) of every sampled action. obs [B, S], ood_action [B, M, A] -> [E, B, M].

    The penalty is where the update's activations are largest ([E, B, M, N, H] under
    `count`). An index of a full set is read one fraction at a time when
    `penalty_by_fraction` is on (:meth:`Critic.read_index`).
    """
    batch, m = ood_action.shape[:2]
    if by_fraction := _by_fraction_reading(config, critic, fractions, index, batch, m):
        tau, index, blocks = by_fraction
        shared = tau.shape[0] == 1  # one set for every state (tau_c's grid): embedded once
        blocked = split_blocks(blocks, (obs, ood_action) + (() if shared else (tau,)))
        values = jax.lax.map(lambda xs: critic.read_index(
            params, xs[0][:, None, :], xs[1], tau if shared else xs[2], index),
            blocked)  # [blocks, E, B/blocks, M]
        return merge_blocks(jnp.moveaxis(values, 0, 1), axis=1)  # [E, B, M]
    return critic.quantiles(params, obs[:, None, :], ood_action, fractions)[..., index]


def penalty_gaps(config: MQNCQRConfig, critic: Critic, params, obs, ood_action, ood_logq,
                 fractions: Fractions, index, z_data):
    """The conservative gap of every critic (docs/algorithm.md#the-cqr-penalty). -> [E].

    `cql`: E_s[logsumexp_m (Z_k(s, a_m, tau_c) - log q(a_m))] - E[mean_i Z(s, a, tau_i)] of
    the dataset actions (`cql_gap`); `paper` (eq. 15): the mean of Z_k(s, a, tau_c) over the
    sampled actions. obs [B, S], ood_action [B, M, A], ood_logq [B, M], z_data [E, B, N].
    """
    data_term = jnp.mean(z_data, axis=(1, 2)) if config.penalty == "cql" else 0.0  # [E]
    return penalty_ood_terms(config, critic, params, obs, ood_action, ood_logq, fractions,
                             index) - data_term


def penalty_ood_terms(config: MQNCQRConfig, critic: Critic, params, obs, ood_action, ood_logq,
                      fractions: Fractions, index):
    """The sampled actions' term of each critic's gap (`penalty_gaps` without its data term).

    `cql`: E_s[logsumexp_m (Z_k(s, a_m, tau_c) - log q(a_m))]; `paper`: the mean of
    Z_k(s, a, tau_c). -> [E]. With `penalty_by_fraction` on an MQN it is read by
    :meth:`Critic.read_index_reduced`, which computes its gradient with it, block by block
    (the same numbers as `penalty_values`, tests/test_mqn_cqr_update.py).
    """
    batch, m = ood_action.shape[:2]
    if config.penalty == "cql":
        per_state = cql_ood_logsumexp  # (z [..., M], log q [..., M]) -> [...]
    else:
        per_state = lambda z, log_q: jnp.mean(z, axis=-1)  # noqa: E731
    if by_fraction := _by_fraction_reading(config, critic, fractions, index, batch, m):
        tau, index, blocks = by_fraction
        total = critic.read_index_reduced(
            params, obs, ood_action, tau, index,
            lambda z, log_q: jnp.sum(per_state(z, log_q)), ood_logq, blocks)  # [E]
        return total / batch
    z_ood = penalty_values(config, critic, params, obs, ood_action, fractions, index)
    return jnp.mean(per_state(z_ood, ood_logq), axis=1)  # [E, B, M] -> [E]


def penalty_in_prediction(config: MQNCQRConfig) -> bool:
    """Whether the `paper` penalty is read in the prediction's own pass (the field
    `penalty_in_prediction`): under `count` its fractions are the prediction's set, and it
    reads one action per state, so its rows cost no more than the dataset action's."""
    return (config.penalty_in_prediction and config.penalty == "paper"
            and config.critic == "mqn" and config.gap_weight == "count")


def reads_penalty_window(config: MQNCQRConfig) -> bool:
    """Whether `prediction_terms` reads the penalty's actions through a window of the set
    (the field `penalty_window`, with `penalty_in_prediction`, on a set of at least 8)."""
    return penalty_in_prediction(config) and config.penalty_window and config.n_quantiles >= 8


def gap_weight_in_loss(config: MQNCQRConfig, log_alpha_prime):
    """d(critic loss) / d(gap_k) of the `cql` penalty, the same for every k: its conservative
    term is linear in the gaps (w alpha' with the Lagrange multiplier, w without it). Taken
    from `conservative_term` itself; 0 for the other penalties, whose gaps have no data term."""
    if config.penalty != "cql":
        return jnp.asarray(0.0)
    slope = jax.grad(lambda gaps: conservative_term(gaps, log_alpha_prime, config.min_z_weight,
                                                    config.lagrange_threshold))
    return jax.lax.stop_gradient(slope(jnp.zeros(1))[0])


def prediction_terms(config: MQNCQRConfig, critic: Critic, params, obs, act, pred: Fractions,
                     target, target_weights, data_weight, penalty=None):
    """The critic loss's terms that read Z at the dataset actions, and their gradient.

    Returns (sum_k qr_k - data_weight * sum_k data_k + w * sum_k ood_k, qr [E], data [E],
    ood [E]): qr_k the quantile Huber loss of critic k (eq. 18-20), data_k the mean of its
    Z(s, a, tau_i), the `cql` gap's second term. The first is the one to differentiate (the
    others are values only). obs [B, S], act [B, A], pred [B, N], target and target_weights
    [B, N'] (constants), data_weight: `gap_weight_in_loss` (0 unless `cql`).

    penalty: None (ood = 0), or (actions [B, M, A], index, w) of a penalty read at the
    prediction's own fractions (`penalty_in_prediction`): ood_k is the mean over states and
    actions of Z_k(s, a_m, tau_index), evaluated in the same pass as the dataset actions, the
    fraction features phi(tau_i) computed once for all 1 + M actions of a state; with
    `penalty_window`, the M actions only at the window of fractions the index needs
    (`networks.Critic.quantiles_and_read`, one branch per window size).

    With `critic_batch_blocks` > 1, it is a sum over blocks of states computed with its
    gradient block by block (`blocks.block_sum`), each block's activations back-propagated
    while in cache: the same numbers as the whole batch (tests/test_mqn_cqr_update.py).
    """
    batch, n = obs.shape[0], pred.tau.shape[-1]
    ood_action, index, ood_weight = (None, 0, 0.0) if penalty is None else penalty
    m = 0 if ood_action is None else ood_action.shape[1]
    # 1 + M actions per state: (1 + M) times the blocks, so that each holds as many rows as
    # the prediction alone and stays in cache (docs/performance.md#windowed-reads);
    # 1 stays the whole batch
    most = config.critic_batch_blocks * (1 + m) if config.critic_batch_blocks > 1 else 1
    blocks = block_count(batch, n * (1 + m), most, width=config.hidden)

    # the penalty action through a window of the set (`penalty_window`): one branch per size
    window = penalty is not None and reads_penalty_window(config)
    sizes = read_window_sizes(n)
    c = first = size_index = None
    if window:
        c = jax.lax.stop_gradient(critic.offset_weights(
            jnp.broadcast_to(pred.tau, (batch, n)), index))  # [B, N]
        first, size_index = read_window(c, sizes)

    def terms(params, _, data, shared, branch=None):  # b states -> their share of the sums
        o, a, tau, widths, y, y_weights, a_ood, c = data
        data_weight, index, ood_weight, first = shared
        if a_ood is None:
            z = critic.quantiles(params, o, a, Fractions(tau, widths, pred.full))  # [E, b, N]
            ood = jnp.zeros(z.shape[0])
        elif branch is not None:  # the dataset action's N rows and M x window the others'
            z, z_ood = critic.quantiles_and_read(params, o, a, a_ood, tau, c, first,
                                                 sizes[branch])  # [E, b, N], [E, b, M]
            ood = jnp.sum(z_ood, axis=(1, 2)) / (batch * m)  # [E]
        else:  # all 1 + M actions of a state in one pass, sharing phi(tau_i)
            actions = jnp.concatenate([a[:, None, :], a_ood], axis=1)  # [b, 1 + M, A]
            z_all = critic.quantiles(params, o[:, None, :], actions, Fractions(
                tau[:, None, :], widths[:, None, :], pred.full))  # [E, b, 1 + M, N]
            z = z_all[:, :, 0]  # [E, b, N]
            ood = jnp.sum(jnp.take(z_all[:, :, 1:], index, axis=-1), axis=(1, 2)) / (
                batch * m)  # [E]
        share = o.shape[0] / batch
        qr = share * jax.vmap(lambda zk: quantile_huber_loss(
            zk, tau, y, y_weights, config.kappa))(z)  # [E]
        data_term = jnp.sum(z, axis=(1, 2)) / (batch * n)  # [E]
        value = jnp.sum(qr) - data_weight * jnp.sum(data_term) + ood_weight * jnp.sum(ood)
        return value, (qr, data_term, ood)

    data = (obs, act, jnp.broadcast_to(pred.tau, (batch, n)),
            jnp.broadcast_to(pred.widths, (batch, n)), target,
            jnp.broadcast_to(target_weights, target.shape), ood_action, c)
    shared = (data_weight, jnp.asarray(index), jnp.asarray(ood_weight), first)
    value, (qr, data_term, ood) = block_sum(terms, blocks, params, (), data, shared,
                                            (size_index, len(sizes)) if window else None)
    return value, qr, data_term, ood


def actor_risk_sum(config: MQNCQRConfig, critic: Critic, critic_params, obs, action,
                   fractions: Fractions, weights):
    """sum over states of min_k rho(Z_k(s, a)) (the actor's objective, eq. 21), differentiable
    in the actions. obs [B, S], action [B, A], fractions and weights [B, K] (`risk_fractions`).

    With `critic_batch_blocks` > 1 its gradient in the actions is computed with it, one block
    of states at a time (`blocks.block_sum`); the same numbers as the whole batch. For a
    low-tail risk (`RiskMeasure.low_tail`) each block reads only the fractions its weights
    need (`networks.Critic.weighted_sum`).
    """
    batch, k = obs.shape[0], fractions.tau.shape[-1]
    low_tail = RiskMeasure.parse(config.risk).low_tail

    def risk_sum(_, action, data, critic_params):  # b states -> their sum
        o, tau, widths, w = data
        values = risk_values(critic, critic_params, o, action,
                             Fractions(tau, widths, fractions.full), w, low_tail)  # [E, b]
        return jnp.sum(jnp.min(values, axis=0)), ()

    data = (obs,) + tuple(jnp.broadcast_to(x, (batch, k))
                          for x in (fractions.tau, fractions.widths, weights))
    blocks = block_count(batch, k, config.critic_batch_blocks, width=config.hidden)
    return block_sum(risk_sum, blocks, (), action, data, critic_params)[0]


def location_gaps(critic: Critic, params, obs, act, ood_action, ood_logq):
    """The `location` penalty's gap of every critic: the CQL(H) gap (`losses.cql_gap`) of the
    base values, E_s[logsumexp_m (b_k(s, a_m) - log q(a_m))] - E_D[b_k(s, a)]. -> [E].

    Z_k(s, a, tau) = b_k(s, a) + offsets of the gaps, and the base has no parameter in common
    with the gaps (`networks.MQNCritic`): the penalty's gradient moves every quantile of an
    action together. obs [B, S], act [B, A], ood_action [B, M, A], ood_logq [B, M].
    """
    b_ood = critic.base_values(params, obs[:, None, :], ood_action)  # [E, B, M]
    b_data = critic.base_values(params, obs, act)[..., None]  # [E, B, 1]
    return jax.vmap(cql_gap, in_axes=(0, None, 0))(b_ood, ood_logq, b_data)


def critic_loss_of(critic_params, config: MQNCQRConfig, batch: Batch, pred: Fractions, target,
                   target_weights, ood: tuple, log_alpha_prime):
    """The critic loss sum_k qr_k + penalty (eq. 18-20 and docs/algorithm.md#the-cqr-penalty)
    -> (loss, (mean qr, gaps [E])). target and target_weights [B, N'] (constants); ood: the
    penalty's (actions [B, M, A], log q [B, M], fractions, index).

    The conservative term is linear in the gaps with the same weight on each
    (`gap_weight_in_loss`), so the `cql` gap's data term, whose Z values are the
    prediction's, is differentiated inside `prediction_terms` (block by block with
    `critic_batch_blocks` > 1) and enters the gaps here as a value only; so does the whole
    `paper` gap when `penalty_in_prediction` reads it in the same pass.
    """
    critic = config.critic_net
    ood_action, ood_logq, ood_fractions, ood_index = ood
    data_weight = gap_weight_in_loss(config, log_alpha_prime)  # 0 unless `cql`
    fused = penalty_in_prediction(config)
    with jax.named_scope("prediction"):
        prediction, qr, data_term, ood_term = prediction_terms(
            config, critic, critic_params, batch.obs, batch.actions, pred, target,
            target_weights, data_weight,
            (ood_action, ood_index, config.min_z_weight) if fused else None)
    gaps = jnp.zeros(qr.shape[0])
    penalty = jnp.asarray(0.0)
    if fused:  # eq. 15, its value only: its gradient is in `prediction`
        gaps = ood_term
        penalty = config.min_z_weight * jnp.sum(gaps)
    elif config.penalty == "location":
        with jax.named_scope("penalty"):
            gaps = location_gaps(critic, critic_params, batch.obs, batch.actions, ood_action,
                                 ood_logq)  # [E]
        penalty = conservative_term(gaps, log_alpha_prime, config.min_z_weight,
                                    config.lagrange_threshold)
    elif config.penalty != "none":
        with jax.named_scope("penalty"):
            gaps = penalty_ood_terms(config, critic, critic_params, batch.obs, ood_action,
                                     ood_logq, ood_fractions, ood_index)  # [E]
        if config.penalty == "cql":
            gaps = gaps - jax.lax.stop_gradient(data_term)  # its gradient: in `prediction`
            penalty = conservative_term(gaps, log_alpha_prime, config.min_z_weight,
                                        config.lagrange_threshold)
        else:  # eq. 15: push Z of policy actions down
            penalty = config.min_z_weight * jnp.sum(gaps)
    # the value sum_k qr_k + penalty, the gradient of `prediction` + penalty
    loss = jnp.sum(qr) + penalty + (prediction - jax.lax.stop_gradient(prediction))
    return loss, (jnp.mean(qr), gaps)


def update(config: MQNCQRConfig, state: TrainState, batch: Batch, key):
    """One MQN-CQR update: critic, Lagrange, actor, temperature, targets. Pure; jit it."""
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
    # (named scopes label each pass in profiles: scripts/trace_update.py; the prediction and
    # the TD target read the critic in blocks of the batch, `critic_batch_blocks`)
    in_blocks = dataclasses.replace(critic, batch_blocks=config.critic_batch_blocks)
    pred = sample_fractions(config.fraction_scheme, keys[0], batch_size, config.n_quantiles)
    targ = sample_fractions(config.fraction_scheme, keys[1], batch_size,
                            config.n_target_quantiles)
    policy = state.target_actor_params if config.target_policy else state.actor_params
    with jax.named_scope("td_target"):
        next_action, next_logp = tanh_gaussian_sample(
            keys[2], *actor.apply(policy, batch.next_obs), eps=eps)
        z_next = in_blocks.quantiles(state.target_critic_params, batch.next_obs, next_action,
                                     targ)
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
    (critic_loss, (qr_loss, gaps)), grads = jax.value_and_grad(critic_loss_of, has_aux=True)(
        state.critic_params, config, batch, pred, target, targ.weights, ood,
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
            value = actor_risk_sum(config, critic, critic_params, batch.obs, action, risk_at,
                                   risk_weights) / batch_size  # mean_s min_k rho(Z_k(s, a))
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
        critic_loss=critic_loss,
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
