"""Risk-aware off-policy evaluation: a fixed policy's return distribution from the data alone
(docs/ope.md).

Distributional fitted evaluation: a monotonic quantile critic Z(s, a, tau) is regressed on
the policy's own Bellman target,

    Z(s, a, tau_i)  <-  r + gamma (1 - d) Zbar(s', pi(s'), tau'_j)      (eq. 18-20, pi fixed)

with the quantile Huber loss of training and a Polyak target Zbar, but no penalty, no actor
and no entropy bonus: the policy is given, so pi(s') is computed once for every row before
the first update. An ensemble of critics, each on its own Poisson bootstrap of the rows
(a row's weight in a member's loss is a Poisson(1) count drawn from the member's key and
the row's index), gives the interval. At the start states the policy's return distribution
is the equal-weight mixture of Z(s0, pi(s0), .) over them, read at fixed fractions; every
risk measure of `mqncqr.risk` is then a weighted sum of the mixture's sorted atoms.

The update is one pure function run by the trainer's `make_train_chunk` (seeds vmapped: one
per ensemble member), so evaluation is as fast as training and compiles once.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mqncqr.algos import Algorithm
from mqncqr.algos.common import soft_update
from mqncqr.data.dataset import TransitionDataset
from mqncqr.fractions import SCHEMES, fixed_fractions, sample_fractions
from mqncqr.losses import quantile_huber_per_row
from mqncqr.networks import Critic
from mqncqr.risk import RiskMeasure, full_set_weights

# what `mqncqr ope` reports by default: the mean, three CVaRs and one of each other kind
DEFAULT_RISKS = ("neutral", "cvar:0.05", "cvar:0.1", "cvar:0.25", "wang:-0.75", "cpw:0.71",
                 "pow:-2")
OPE_FILE = "ope.json"


@dataclasses.dataclass(frozen=True)
class OPEConfig:
    """Distributional fitted evaluation of a fixed policy pi (docs/ope.md).

    Each of the `ensemble` members is an MQN critic (`hidden` units, median anchor, `width`
    gaps) fitted for `steps` updates of `batch_size` rows by the quantile Huber loss (eq.
    18-20; N = `n_quantiles` prediction and N' = `n_target_quantiles` target fractions of the
    `fraction_scheme`) toward r + gamma (1 - d) Zbar(s', pi(s'), tau'), Zbar a Polyak copy
    (rate `target_update_rate`). `bootstrap`: each member weights a row by a Poisson(1)
    count of its own, so their spread reflects the data as well as the optimisation.
    `read_quantiles`: the fixed fractions (i + 0.5)/K at which each start state is read.
    """

    steps: int = 20_000
    ensemble: int = 5
    bootstrap: bool = True
    hidden: int = 256
    embed_dim: int = 64
    n_quantiles: int = 32
    n_target_quantiles: int = 32
    fraction_scheme: str = "iqn"
    kappa: float = 1.0
    gamma: float = 0.99
    lr: float = 3e-4
    lr_decay: bool = True
    target_update_rate: float = 0.02
    batch_size: int = 256
    read_quantiles: int = 64

    def validate(self) -> None:
        positive = ("steps", "ensemble", "hidden", "embed_dim", "n_quantiles",
                    "n_target_quantiles", "batch_size", "read_quantiles")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ope: {name} must be a positive integer, got {value!r}")
        if self.fraction_scheme not in SCHEMES:
            raise ValueError(f"ope: fraction_scheme must be one of {SCHEMES}, "
                             f"got {self.fraction_scheme!r}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"ope: gamma must lie in [0, 1), got {self.gamma}")
        if not 0.0 < self.target_update_rate <= 1.0:
            raise ValueError(f"ope: target_update_rate must lie in (0, 1], got "
                             f"{self.target_update_rate}")
        for name in ("kappa", "lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ope: {name} must be positive, got {getattr(self, name)}")

    @property
    def optimizer(self) -> optax.GradientTransformation:
        return optax.adam(optax.cosine_decay_schedule(self.lr, self.steps) if self.lr_decay
                          else self.lr)

    @property
    def critic(self) -> Critic:
        return Critic("mqn", self.hidden, self.embed_dim)


class EvaluationBatch(NamedTuple):
    """Rows of the dataset with the evaluated policy's action at the next state."""

    obs: jax.Array  # [B, S]
    actions: jax.Array  # [B, A]
    rewards: jax.Array  # [B]
    next_obs: jax.Array  # [B, S]
    dones: jax.Array  # [B]
    next_actions: jax.Array  # [B, A] pi(s')
    rows: jax.Array  # [B] int32: the row's index in the dataset (its bootstrap count)


@struct.dataclass
class EvaluationState:
    critic_params: dict  # one critic: a leading ensemble axis of size 1 (`Critic.init`)
    target_params: dict
    opt: optax.OptState
    bootstrap_key: jax.Array  # this member's Poisson counts of the rows
    step: jax.Array


def init(config: OPEConfig, obs_dim: int, act_dim: int, key) -> EvaluationState:
    """One ensemble member; the target starts as an exact copy."""
    config.validate()
    critic_key, bootstrap_key = jax.random.split(key)
    params = config.critic.init(critic_key, obs_dim, act_dim, ensemble=1)
    return EvaluationState(critic_params=params, target_params=jax.tree.map(jnp.array, params),
                           opt=config.optimizer.init(params), bootstrap_key=bootstrap_key,
                           step=jnp.asarray(0, jnp.int32))


# P(Poisson(1) <= k) for k = 0 .. 11; the mass beyond is below 1e-9
_POISSON_CDF = tuple(float(sum(math.exp(-1.0) / math.factorial(i) for i in range(k + 1)))
                     for k in range(12))


def bootstrap_counts(key, rows):
    """Poisson(1) counts of `rows` [B] under a member's `key` (by inversion of one uniform per
    row): the same row always gets the same count, so a member sees one fixed bootstrap
    resample of the dataset. -> [B] float."""
    u = jax.vmap(lambda row: jax.random.uniform(jax.random.fold_in(key, row)))(rows)  # [B]
    return jnp.sum(u[:, None] > jnp.asarray(_POISSON_CDF), axis=-1).astype(jnp.float32)


def update(config: OPEConfig, state: EvaluationState, batch: EvaluationBatch, key):
    """One fitted-evaluation step of one member. Pure; jit it."""
    critic = config.critic
    batch_size = batch.rewards.shape[0]
    pred_key, target_key = jax.random.split(key)
    pred = sample_fractions(config.fraction_scheme, pred_key, batch_size, config.n_quantiles)
    targ = sample_fractions(config.fraction_scheme, target_key, batch_size,
                            config.n_target_quantiles)

    # ---- the policy's Bellman target: pi(s') was computed before training ----
    z_next = critic.quantiles(state.target_params, batch.next_obs, batch.next_actions, targ)[0]
    not_done = (1.0 - batch.dones)[:, None]  # [B, 1]
    target = jax.lax.stop_gradient(batch.rewards[:, None] + config.gamma * not_done * z_next)

    # ---- quantile regression, each row weighted by its bootstrap count ----
    weights = (bootstrap_counts(state.bootstrap_key, batch.rows) if config.bootstrap
               else jnp.ones(batch_size))  # [B]

    def loss_fn(params):
        z = critic.quantiles(params, batch.obs, batch.actions, pred)[0]  # [B, N]
        per_row = quantile_huber_per_row(z, pred.tau, target, targ.weights, config.kappa)
        return jnp.sum(weights * per_row) / jnp.maximum(jnp.sum(weights), 1.0)

    loss, grads = jax.value_and_grad(loss_fn)(state.critic_params)
    updates, opt = config.optimizer.update(grads, state.opt, state.critic_params)
    params = optax.apply_updates(state.critic_params, updates)
    new_state = EvaluationState(
        critic_params=params,
        target_params=soft_update(state.target_params, params, config.target_update_rate),
        opt=opt, bootstrap_key=state.bootstrap_key, step=state.step + 1)
    return new_state, dict(critic_loss=loss, target_mean=jnp.mean(target))


def _no_policy(config, state, obs):
    raise TypeError("fitted evaluation learns a critic of a given policy; it has no policy")


# the trainer's view of fitted evaluation: `make_train_chunk` runs it like any algorithm
FITTED_EVALUATION = Algorithm("ope", OPEConfig, init, update, _no_policy,
                              description="distributional fitted evaluation of a fixed policy")


def start_rows(dataset: TransitionDataset) -> np.ndarray:
    """Indices of the rows that begin an episode: the first row, and every row whose state
    is not the previous row's next state (after a terminal or a timeout, whichever the file
    marks). -> [S0] int."""
    obs, next_obs = dataset.observations, dataset.next_observations
    continues = np.all(obs[1:] == next_obs[:-1], axis=1)
    return np.concatenate([[0], 1 + np.flatnonzero(~continues)])


def policy_actions(policy: Callable, obs: np.ndarray, rows: int = 65_536) -> np.ndarray:
    """policy(obs) for every row of `obs` [T, S], `rows` at a time -> float32 [T, A];
    ValueError if the policy returns non-finite actions or leaves the box [-1, 1]."""
    parts = [np.asarray(policy(obs[i:i + rows]), np.float32) for i in range(0, len(obs), rows)]
    actions = np.concatenate(parts) if parts else np.zeros((0, 0), np.float32)
    if actions.ndim != 2 or len(actions) != len(obs):
        raise ValueError(f"the policy returned actions of shape {actions.shape} for "
                         f"{len(obs)} states")
    if not np.isfinite(actions).all() or np.abs(actions).max(initial=0.0) > 1.0 + 1e-6:
        raise ValueError("the policy returned actions that are not finite or lie outside "
                         "[-1, 1]")
    return actions


def evaluation_data(dataset: TransitionDataset, policy: Callable) -> EvaluationBatch:
    """The dataset with pi(s') of every row, as numpy arrays (move them to the device once)."""
    next_actions = policy_actions(policy, dataset.next_observations)
    if next_actions.shape[1] != dataset.act_dim:
        raise ValueError(f"the policy acts in {next_actions.shape[1]} dimensions, the dataset "
                         f"{dataset.source} in {dataset.act_dim}")
    return EvaluationBatch(dataset.observations, dataset.actions, dataset.rewards,
                           dataset.next_observations, dataset.dones, next_actions,
                           np.arange(len(dataset), dtype=np.int32))


def mixture_risk(z, risks: tuple[RiskMeasure, ...]) -> jax.Array:
    """Risk measures of the equal-weight mixture of the rows of quantiles z [..., S0, K]
    (each row read at the fixed fractions (i + 0.5)/K): the S0 * K atoms, sorted, are one
    full set of cells of width 1/(S0 K), each weighted by the mass the measure puts on it
    (`risk.full_set_weights`). -> [..., R]."""
    atoms = jnp.sort(z.reshape(z.shape[:-2] + (-1,)), axis=-1)  # [..., M]
    cells = fixed_fractions(1, atoms.shape[-1])
    weights = jnp.stack([full_set_weights(r, cells)[0] for r in risks])  # [R, M]
    return atoms @ weights.T


def start_quantiles(config: OPEConfig, params, obs, actions) -> jax.Array:
    """Z of every member at (s0, pi(s0)) on the fixed read fractions. params: members
    stacked on a leading axis; obs [S0, S], actions [S0, A] -> [members, S0, K]."""
    read = fixed_fractions(obs.shape[0], config.read_quantiles)
    return jax.vmap(lambda p: config.critic.quantiles(p, obs, actions, read)[0])(params)


def fit(config: OPEConfig, data: EvaluationBatch, seed: int = 0, chunk: int = 500,
        progress: bool = True):
    """Fit the ensemble: (member states stacked on a leading axis, per-chunk mean metrics of
    every member). FloatingPointError if the loss stops being finite."""
    from mqncqr.train import make_train_chunk

    config.validate()
    obs_dim, act_dim = data.obs.shape[1], data.actions.shape[1]
    keys = jax.random.split(jax.random.PRNGKey(seed), config.ensemble + 1)
    states = jax.vmap(lambda k: init(config, obs_dim, act_dim, k))(keys[1:])
    device_data = jax.device_put(data)
    chunk = min(chunk, config.steps)
    sizes = [chunk] * (config.steps // chunk) + ([config.steps % chunk] if config.steps % chunk
                                                 else [])
    programs = {n: make_train_chunk(FITTED_EVALUATION, config, n, config.ensemble)
                for n in set(sizes)}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.steps, unit="upd", dynamic_ncols=True, desc="ope")
    history, key, done = [], keys[0], 0
    try:
        for n in sizes:
            key, chunk_key = jax.random.split(key)
            states, metrics = programs[n](states, device_data,
                                          jax.random.split(chunk_key, config.ensemble))
            metrics = {k: np.asarray(v) for k, v in metrics.items()}  # [members] each
            done += n
            if not np.isfinite(metrics["critic_loss"]).all():
                raise FloatingPointError(f"ope: the critic loss is not finite after {done} "
                                         "updates; lower --lr")
            history.append(dict(step=done, **{k: v.tolist() for k, v in metrics.items()}))
            if bar is not None:
                bar.update(n)
                bar.set_postfix(loss=f"{metrics['critic_loss'].mean():.3g}")
    finally:
        if bar is not None:
            bar.close()
    return states, history


def estimate(config: OPEConfig, states: EvaluationState, start_obs, start_actions,
             risks: tuple[str, ...] = DEFAULT_RISKS) -> dict:
    """{risk: {estimate, low, high, members}} at the start states: the members' mean, and
    their range as the interval."""
    measures = tuple(RiskMeasure.parse(r) for r in risks)
    z = start_quantiles(config, states.critic_params, jnp.asarray(start_obs),
                        jnp.asarray(start_actions))  # [members, S0, K]
    values = np.asarray(mixture_risk(z, measures), np.float64)  # [members, R]
    return {str(m): dict(estimate=float(values[:, i].mean()), low=float(values[:, i].min()),
                         high=float(values[:, i].max()), members=values[:, i].tolist())
            for i, m in enumerate(measures)}


def evaluate_policy(policy: Callable, dataset: TransitionDataset, config: OPEConfig,
                    seed: int = 0, initial_obs: np.ndarray | None = None,
                    risks: tuple[str, ...] = DEFAULT_RISKS, progress: bool = True) -> dict:
    """Fit the ensemble to `policy` (numpy obs [n, S] -> actions [n, A]) on `dataset` and
    report its risks at the dataset's start states (and at `initial_obs`, an initial-state
    sample of the task, where given). The result is JSON-ready."""
    from mqncqr.train import dataset_fingerprint

    for r in risks:
        RiskMeasure.parse(r)  # a bad measure fails before the fit, not after
    started = time.perf_counter()
    data = evaluation_data(dataset, policy)
    states, history = fit(config, data, seed, progress=progress)
    starts = start_rows(dataset)
    start_obs = dataset.observations[starts]
    result = dict(
        dataset=dict(source=dataset.source, fingerprint=dataset_fingerprint(dataset),
                     rows=len(dataset), start_states=len(starts)),
        config=dataclasses.asdict(config), seed=seed,
        start_states=estimate(config, states, start_obs, policy_actions(policy, start_obs),
                              risks),
    )
    if initial_obs is not None:
        initial_obs = np.asarray(initial_obs, np.float32)
        result["initial_states"] = estimate(config, states, initial_obs,
                                            policy_actions(policy, initial_obs), risks)
    result.update(final_loss=history[-1]["critic_loss"], history=history,
                  seconds=time.perf_counter() - started)
    return result


def default_out(source) -> Path:
    """Where `mqncqr ope` writes: RUN_DIR/ope.json, or POLICY.ope.json beside a policy file."""
    source = Path(source)
    return source / OPE_FILE if source.is_dir() else source.with_suffix(".ope.json")


def load_policy_source(source, checkpoint: str = "last"):
    """(policy: numpy obs -> actions, description, the run's (run args, config) or None) of a
    run directory's checkpoint or of an exported policy file (`mqncqr export`)."""
    from mqncqr.train import load_run, read_run_config

    path = Path(source)
    if path.is_dir():
        algo, config, run, state, loop = load_run(path, checkpoint)
        act = jax.jit(lambda obs: algo.act(config, state, obs))
        dims = read_run_config(path)[3]
        described = dict(run_dir=str(path), algorithm=algo.name, checkpoint=checkpoint,
                         step=int(loop["step"]), obs_dim=dims[0], act_dim=dims[1])
        return (lambda obs: np.asarray(act(jnp.asarray(obs, jnp.float32))), described,
                (run, config))
    if not path.exists():
        raise ValueError(f"{path} not found: give a run directory or a policy file "
                         "(`mqncqr export`)")
    from mqncqr.policy_file import load_policy

    policy = load_policy(path)
    described = dict(policy_file=str(path), algorithm=policy.algorithm,
                     checkpoint=policy.header.get("checkpoint"), obs_dim=policy.obs_dim,
                     act_dim=policy.act_dim)
    return policy.act, described, None


def run_gamma(trained) -> float:
    """The discount a run trained with (`load_policy_source`'s third value), else 0.99."""
    return getattr(trained[1], "gamma", OPEConfig.gamma) if trained else OPEConfig.gamma


def check_dimensions(described: dict, dataset: TransitionDataset) -> None:
    """ValueError unless the policy of `load_policy_source` reads the dataset's states and
    acts in its action space."""
    want = (described["obs_dim"], described["act_dim"])
    if want != (dataset.obs_dim, dataset.act_dim):
        where = described.get("run_dir") or described.get("policy_file")
        raise ValueError(f"{where}: the policy reads {want[0]}-dimensional states and acts in "
                         f"{want[1]} dimensions, {dataset.source} has {dataset.obs_dim} and "
                         f"{dataset.act_dim}")


def source_dataset(trained, dataset: str | None = None, size: int | None = None,
                   seed: int = 0):
    """(task, dataset) to evaluate on: `dataset` (a built-in of `size` rows from `seed`, or a
    file), or the run's own as it trained on it (`trained` from `load_policy_source`)."""
    from mqncqr.tasks import get_task

    if dataset is None:
        if trained is None:
            raise ValueError("a policy file carries no dataset: give one with --dataset")
        run = trained[0]
        task = get_task(run.dataset, run.env, run.stochastic)
        size, seed = run.dataset_size, run.dataset_seed
    else:
        task = get_task(dataset)
    if size is not None and size < 1:
        raise ValueError(f"--dataset-size must be positive, got {size}")
    return task, task.make_dataset(size or task.default_size, seed)


def initial_states(task, count: int = 1000, seed: int = 0) -> np.ndarray | None:
    """A sample of a built-in task's initial states (its env's reset; no step is taken), or
    None for a dataset file's task, whose start states are the dataset's."""
    from mqncqr.tasks import is_builtin

    if not is_builtin(task.name):
        return None
    return np.asarray(task.make_env().reset(count, np.random.default_rng(seed)), np.float32)


def own_critic_risks(run_dir, obs: np.ndarray, risks: tuple[str, ...] = DEFAULT_RISKS,
                     reads: int = 64) -> dict | None:
    """What the run's own critic says of its last policy at the states `obs` [S0, S]: the
    mixture's risks (the twin critics' mean), or None for a critic without quantiles (the
    scalar Q of CQL)."""
    from mqncqr.train import load_run

    algo, config, _, state, _ = load_run(run_dir)
    if algo.quantiles is None:
        return None
    obs = jnp.asarray(obs, jnp.float32)
    z = algo.quantiles(config, state, obs, algo.act(config, state, obs),
                       fixed_fractions(len(obs), reads))
    values = mixture_risk(jnp.mean(z, axis=0), tuple(RiskMeasure.parse(r) for r in risks))
    return dict(zip(risks, np.asarray(values, np.float64).tolist(), strict=True))


def evaluate_run_dir(run_dir, config: OPEConfig | None = None, seed: int = 0,
                     risks: tuple[str, ...] = DEFAULT_RISKS, progress: bool = True) -> dict:
    """`mqncqr ope RUN_DIR` on the run's own data with the run's gamma: the result, also
    written to RUN_DIR/ope.json; a file there made with the same settings, seed and
    checkpoint step is read instead of fitting again. `own_critic` is added: the run's own
    critic's reading at the same states (`own_critic_risks`)."""
    from mqncqr.io import read_json, write_json_atomic

    run_dir = Path(run_dir)
    policy, described, trained = load_policy_source(run_dir)
    config = dataclasses.replace(config or OPEConfig(), gamma=run_gamma(trained))
    path = run_dir / OPE_FILE
    if path.is_file():
        saved = read_json(path)
        if (saved.get("config") == json.loads(json.dumps(dataclasses.asdict(config)))
                and saved.get("seed") == seed and saved.get("policy") == described
                and set(risks) <= set(saved.get("start_states", {}))):
            return saved
    task, dataset = source_dataset(trained)
    check_dimensions(described, dataset)
    initial = initial_states(task, seed=seed)
    result = dict(policy=described, **evaluate_policy(policy, dataset, config, seed, initial,
                                                      risks, progress))
    obs = initial if initial is not None else dataset.observations[start_rows(dataset)]
    result["own_critic"] = own_critic_risks(run_dir, obs, risks)
    write_json_atomic(path, result)
    return result


def headline(result: dict) -> dict:
    """The estimates a selection reads: at the task's initial states where it has them, else
    at the dataset's start states."""
    return result.get("initial_states") or result["start_states"]
