"""Risk-aware off-policy evaluation (`mqncqr.ope`, `mqncqr ope`): its pieces against NumPy,
its estimates against the closed forms of Two-paths and of a two-step chain whose answer
depends on the evaluated policy, and the command's outputs and refusals."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_one_line_error, optimised_compiles, run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr import ope
from mqncqr.algos import get_algorithm
from mqncqr.data.dataset import TransitionDataset
from mqncqr.envs import two_paths
from mqncqr.export import export_run
from mqncqr.fractions import sample_fractions
from mqncqr.io import write_json_atomic
from mqncqr.risk import RiskMeasure
from mqncqr.tasks import get_task
from mqncqr.train import RunArgs, dataset_fingerprint, save_checkpoint

SEEDS = st.integers(0, 2**31 - 1)
GAMMA = 0.99
# small enough to fit in seconds, wide enough (N = 32) to learn Two-paths' step at tau = 0.1
FIT = ope.OPEConfig(steps=2000, ensemble=2, hidden=32, embed_dim=16, lr=1e-3, batch_size=128,
                    target_update_rate=0.05, gamma=GAMMA)
TINY = ope.OPEConfig(steps=20, ensemble=2, hidden=8, embed_dim=8, n_quantiles=4,
                     n_target_quantiles=4, batch_size=16, read_quantiles=8)


# ---- the pieces ----


@settings(max_examples=10, deadline=None)
@given(seed=SEEDS, states=st.integers(1, 5), k=st.sampled_from([10, 20]))
def test_mixture_risk_sorts_the_atoms_of_every_start_state(seed, states, k):
    """CVaR_eta of the equal mixture = the mean of its lowest eta * M atoms (M = S0 K, eta M
    whole); neutral = the mean; every measure lies between the smallest and largest atom."""
    z = np.random.default_rng(seed).normal(size=(2, states, k)).astype(np.float32)
    risks = tuple(RiskMeasure.parse(r) for r in ("neutral", "cvar:0.1", "cvar:0.5", "wang:-0.75",
                                                 "pow:-2", "cpw:0.71"))
    got = np.asarray(ope.mixture_risk(jnp.asarray(z), risks))  # [2, R]
    atoms = np.sort(z.reshape(2, -1), axis=-1).astype(np.float64)
    m = atoms.shape[1]
    np.testing.assert_allclose(got[:, 0], atoms.mean(-1), rtol=1e-5, atol=1e-5)
    for column, eta in ((1, 0.1), (2, 0.5)):
        if float(eta * m).is_integer():
            lowest = atoms[:, :round(eta * m)].mean(-1)
            np.testing.assert_allclose(got[:, column], lowest, rtol=1e-5, atol=1e-5)
    assert (got >= atoms.min(-1, keepdims=True) - 1e-5).all()
    assert (got <= atoms.max(-1, keepdims=True) + 1e-5).all()
    assert (got[:, 3:5] <= got[:, :1] + 1e-5).all()  # wang:-0.75, pow:-2 are risk-averse


@settings(max_examples=20, deadline=None)
@given(seed=SEEDS, lengths=st.lists(st.integers(1, 6), min_size=1, max_size=8))
def test_start_rows_are_the_first_rows_of_the_episodes(seed, lengths):
    """Episodes laid end to end, ending in terminals or timeouts: the start rows are the
    cumulative lengths, whatever the states."""
    rng = np.random.default_rng(seed)
    obs, next_obs = [], []
    for n in lengths:
        states = rng.normal(size=(n + 1, 3)).astype(np.float32)
        obs.append(states[:-1])
        next_obs.append(states[1:])
    obs, next_obs = np.concatenate(obs), np.concatenate(next_obs)
    size = len(obs)
    dataset = TransitionDataset(obs, np.zeros((size, 1)), np.zeros(size), next_obs,
                                np.zeros(size))
    np.testing.assert_array_equal(ope.start_rows(dataset), np.cumsum([0] + lengths[:-1]))


def test_bootstrap_counts_are_one_poisson_resample_per_member():
    rows = jnp.arange(40_000, dtype=jnp.int32)
    key, other = jax.random.PRNGKey(3), jax.random.PRNGKey(4)
    counts = np.asarray(ope.bootstrap_counts(key, rows))
    # the same row keeps its count in any batch, in any order
    picked = np.asarray(ope.bootstrap_counts(key, rows[::-7]))
    np.testing.assert_array_equal(picked, counts[::-7])
    # Poisson(1): P(k) = e^-1 / k!, within 4 standard errors for k = 0 .. 3
    for k in range(4):
        p = math.exp(-1) / math.factorial(k)
        assert abs(np.mean(counts == k) - p) < 4 * math.sqrt(p * (1 - p) / len(counts)), k
    assert np.mean(counts != np.asarray(ope.bootstrap_counts(other, rows))) > 0.5


def test_update_regresses_on_the_policys_bellman_target():
    """One update's loss is the quantile Huber loss (NumPy) of Z(s, a) against r + gamma
    (1 - d) Zbar(s', pi(s')), each row weighted by its bootstrap count; the dataset's own
    next actions never enter."""
    config = dataclasses.replace(TINY, gamma=0.9)
    rng = np.random.default_rng(0)
    size = 16
    data = ope.EvaluationBatch(
        obs=jnp.asarray(rng.normal(size=(size, 3)), jnp.float32),
        actions=jnp.asarray(rng.uniform(-1, 1, (size, 2)), jnp.float32),
        rewards=jnp.asarray(rng.normal(size=size), jnp.float32),
        next_obs=jnp.asarray(rng.normal(size=(size, 3)), jnp.float32),
        dones=jnp.asarray(rng.uniform(size=size) < 0.3, jnp.float32),
        next_actions=jnp.asarray(rng.uniform(-1, 1, (size, 2)), jnp.float32),
        rows=jnp.arange(size, dtype=jnp.int32) * 5)
    state = ope.init(config, 3, 2, jax.random.PRNGKey(1))
    state = state.replace(target_params=jax.tree.map(  # a target that differs from the critic
        lambda x: x + 0.05 * jnp.asarray(rng.normal(size=x.shape), x.dtype), state.target_params))
    key = jax.random.PRNGKey(2)
    _, metrics = jax.jit(ope.update, static_argnums=0)(config, state, data, key)

    pred_key, target_key = jax.random.split(key)
    pred = sample_fractions(config.fraction_scheme, pred_key, size, config.n_quantiles)
    targ = sample_fractions(config.fraction_scheme, target_key, size, config.n_target_quantiles)
    critic = config.critic
    z = np.asarray(critic.quantiles(state.critic_params, data.obs, data.actions, pred)[0],
                   np.float64)
    z_next = np.asarray(critic.quantiles(state.target_params, data.next_obs, data.next_actions,
                                         targ)[0], np.float64)
    y = (np.asarray(data.rewards)[:, None]
         + 0.9 * (1 - np.asarray(data.dones))[:, None] * z_next)  # [B, N']
    tau, w = np.asarray(pred.tau, np.float64), np.asarray(targ.weights, np.float64)
    delta = y[:, None, :] - z[:, :, None]
    huber = np.where(np.abs(delta) <= 1.0, 0.5 * delta**2, np.abs(delta) - 0.5)
    per_row = (np.abs(tau[:, :, None] - (delta < 0)) * huber * w[:, None, :]).sum(-1).mean(-1)
    counts = np.asarray(ope.bootstrap_counts(state.bootstrap_key, data.rows))
    want = (counts * per_row).sum() / max(counts.sum(), 1.0)
    assert float(metrics["critic_loss"]) == pytest.approx(want, rel=1e-4)
    assert float(metrics["target_mean"]) == pytest.approx(y.mean(), rel=1e-4, abs=1e-5)


def test_config_and_policy_refusals():
    with pytest.raises(ValueError, match="gamma"):
        ope.OPEConfig(gamma=1.0).validate()
    with pytest.raises(ValueError, match="ensemble"):
        ope.OPEConfig(ensemble=0).validate()
    with pytest.raises(ValueError, match="outside"):
        ope.policy_actions(lambda o: np.full((len(o), 1), 2.0), np.zeros((3, 4), np.float32))
    with pytest.raises(ValueError, match="shape"):
        ope.policy_actions(lambda o: np.zeros((1, 1)), np.zeros((3, 4), np.float32))


# ---- against the truth ----


def _constant(action: float):
    return lambda obs: np.full((len(obs), 1), action, np.float32)


def test_two_paths_estimates_match_the_closed_form():
    """On Two-paths the estimated mean, CVaR_0.25 and CVaR_0.1 at the start state of the safe
    (a < 0) and the risky (a >= 0) choice match `two_paths.true_cvar`. The critic smooths the
    risky quantile function's step at tau = 0.1: measured, its CVaR_0.1 reads 12% above the
    truth, hence 30% (docs/ope.md#accuracy); the means are allowed 5% (the 3,000 risky rows'
    own mean is off the truth by 0.1 at one standard error). Still, the risky tail sits far
    below the safe path's. (Through more backups the tail fades more: docs/ope.md.)"""
    dataset = get_task("two-paths").make_dataset(6000, 0)
    data = ope.evaluation_data(dataset, _constant(-0.5))  # one step: no next action matters
    with optimised_compiles():
        states, _ = ope.fit(FIT, data, seed=0, progress=False)
    start = dataset.observations[ope.start_rows(dataset)][:1]
    estimates = {}
    for path, action in ((1, -0.5), (2, 0.5)):
        got = ope.estimate(FIT, states, start, np.full((1, 1), action, np.float32))
        for risk, eta, rel in (("neutral", 1.0, 0.05), ("cvar:0.25", 0.25, 0.12),
                               ("cvar:0.1", 0.1, 0.3 if path == 2 else 0.05)):
            truth = two_paths.true_cvar(path, eta, GAMMA)
            assert got[risk]["estimate"] == pytest.approx(truth, rel=rel), (path, risk, got)
        estimates[path] = {k: v["estimate"] for k, v in got.items()}
    risky = estimates[2]
    assert risky["cvar:0.1"] < risky["cvar:0.25"] < risky["neutral"]
    assert risky["cvar:0.1"] < 2 * estimates[1]["cvar:0.1"]  # the tail the actor must avoid


def test_two_paths_l_estimates_carry_the_tail_through_three_backups():
    """On two-paths-2 the path is chosen at the first step and its outcome paid two steps
    later (later actions do nothing): once the tail has been backed up three times the start
    state's estimates approach `two_paths.true_cvar(..., length=2)`. The bounds are what
    4,000 updates gave on two datasets (`scripts/ope_two_paths.py`,
    docs/results/ope/two_paths.json): the safe path within 5%, the risky mean within 10%
    (2-7%), CVaR_0.25 within 20% (0-15%), the risky CVaR_0.1 milder, within 40% (15-34%),
    as on one step. A fit that had not carried the tail back (2,000 updates here) reads the
    risky CVaR_0.1 near -3.5 against -19.6 and fails."""
    length = 2
    dataset = get_task(f"two-paths-{length}").make_dataset(6000 * (length + 1), 0)
    data = ope.evaluation_data(dataset, _constant(-0.5))
    config = dataclasses.replace(FIT, steps=4000)
    with optimised_compiles():
        states, _ = ope.fit(config, data, seed=0, progress=False)
    start = dataset.observations[ope.start_rows(dataset)][:1]
    assert start[0, 0] == 1.0  # the first step's state
    estimates = {}
    for path, action in ((1, -0.5), (2, 0.5)):
        got = ope.estimate(config, states, start, np.full((1, 1), action, np.float32))
        on_risky = path == 2
        for risk, eta, rel in (("neutral", 1.0, 0.1 if on_risky else 0.05),
                               ("cvar:0.25", 0.25, 0.2 if on_risky else 0.05),
                               ("cvar:0.1", 0.1, 0.4 if on_risky else 0.05)):
            truth = two_paths.true_cvar(path, eta, GAMMA, length)
            assert got[risk]["estimate"] == pytest.approx(truth, rel=rel), (path, risk, got)
        estimates[path] = {k: v["estimate"] for k, v in got.items()}
    risky = estimates[2]
    assert risky["cvar:0.1"] < risky["cvar:0.25"] < risky["neutral"]
    assert risky["cvar:0.1"] < 2 * estimates[1]["cvar:0.1"]


def _chain(size: int, seed: int) -> TransitionDataset:
    """s0 -> s1 (reward 0) -> end: the action at s1 picks the payoff (a < 0: -5; a >= 0: -3,
    or -20 with probability 0.1); the action at s0 does nothing. Uniform behaviour."""
    rng = np.random.default_rng(seed)
    episodes = size // 2
    s0, s1, end = np.eye(3, dtype=np.float32)
    a1 = rng.uniform(-1, 1, episodes)
    payoff = np.where(a1 < 0, -5.0, np.where(rng.uniform(size=episodes) < 0.1, -20.0, -3.0))
    obs = np.stack([np.tile(s0, (episodes, 1)), np.tile(s1, (episodes, 1))], 1).reshape(-1, 3)
    next_obs = np.stack([np.tile(s1, (episodes, 1)), np.tile(end, (episodes, 1))],
                        1).reshape(-1, 3)
    actions = np.stack([rng.uniform(-1, 1, episodes), a1], 1).reshape(-1, 1)
    rewards = np.stack([np.zeros(episodes), payoff], 1).reshape(-1)
    dones = np.tile([0.0, 1.0], episodes)
    return TransitionDataset(obs, actions, rewards, next_obs, dones, source="chain")


def test_the_backup_follows_the_evaluated_policy():
    """On the chain, the safe policy's start-state distribution is gamma * (-5) for sure:
    CVaR_0.1 = -5 gamma, where the data's own uniform actions at s1 would give -12.5 gamma
    (a 5% tail at -20 and the safe payoff above it)."""
    dataset = _chain(6000, 1)
    config = dataclasses.replace(FIT, ensemble=1)
    policy = _constant(-0.5)
    with optimised_compiles():
        states, _ = ope.fit(config, ope.evaluation_data(dataset, policy), progress=False)
    start = dataset.observations[:1]
    got = ope.estimate(config, states, start, policy(start))
    for risk in ("neutral", "cvar:0.1"):
        assert got[risk]["estimate"] == pytest.approx(-5.0 * GAMMA, rel=0.05), (risk, got)


# ---- the command ----


def _fake_run(root, size: int = 400):
    """A two-paths run directory as `train` leaves it (config.json, checkpoints)."""
    algo = get_algorithm("mqn-cqr")
    config = dataclasses.replace(algo.default_config(), hidden=16, embed_dim=8, actor_hidden=16,
                                 n_quantiles=8, n_target_quantiles=8, n_risk_quantiles=8)
    state = algo.init(config, 4, 1, jax.random.PRNGKey(0))
    out = root / "run"
    (out / "checkpoints").mkdir(parents=True)
    run = RunArgs(algo=algo.name, dataset="two-paths", dataset_size=size)
    write_json_atomic(out / "config.json", {
        "algo": algo.name, "run": dataclasses.asdict(run), "config": dataclasses.asdict(config),
        "dataset": {"source": "built-in:two-paths", "size": size, "obs_dim": 4, "act_dim": 1}})
    save_checkpoint(out / "checkpoints" / "last.msgpack", state,
                    {"step": 7, "chunk": 1, "best_step": None, "best_score": None})
    return out


def _flags(config: ope.OPEConfig) -> list[str]:
    return [f"--{name.replace('_', '-')}={getattr(config, name)}"
            for name in ("steps", "ensemble", "hidden", "embed_dim", "n_quantiles",
                         "n_target_quantiles", "batch_size", "read_quantiles")]


def test_ope_command_writes_ope_json_and_leaves_the_run_alone(tmp_path, capsys):
    run = _fake_run(tmp_path)
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
              for p in (run / "checkpoints").iterdir()}
    code, out, err = run_cli(["ope", str(run), "--no-progress", *_flags(TINY)], capsys)
    assert code == 0, err
    result = json.loads((run / "ope.json").read_text())
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in (run / "checkpoints").iterdir()} == before
    dataset = get_task("two-paths").make_dataset(400, 0)  # the run's own data
    assert result["dataset"]["fingerprint"] == dataset_fingerprint(dataset)
    assert result["dataset"]["start_states"] == 400
    assert result["policy"]["step"] == 7 and result["config"]["gamma"] == 0.99
    for where in ("start_states", "initial_states"):  # a built-in task has its own starts
        assert set(result[where]) == set(ope.DEFAULT_RISKS)
        for value in result[where].values():
            assert value["low"] <= value["estimate"] <= value["high"]
            assert len(value["members"]) == TINY.ensemble
    assert "cvar:0.1" in out and "ope.json" in out
    # the same seed: the same numbers
    assert run_cli(["ope", str(run), "--no-progress", "--out", str(tmp_path / "again.json"),
                    *_flags(TINY)], capsys)[0] == 0
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["start_states"] == result["start_states"]

    # the exported policy file, on the same data: the same estimates (its actions agree
    # with the JAX actor's to float32 rounding)
    policy_file, _ = export_run(run)
    code, _, err = run_cli(["ope", str(policy_file), "--dataset", "two-paths",
                            "--dataset-size", "400", "--no-progress", *_flags(TINY)], capsys)
    assert code == 0, err
    from_file = json.loads(policy_file.with_suffix(".ope.json").read_text())
    for risk, value in result["start_states"].items():
        assert from_file["start_states"][risk]["estimate"] == pytest.approx(
            value["estimate"], rel=1e-3, abs=1e-3)


def test_ope_command_refusals(tmp_path, capsys):
    run = _fake_run(tmp_path)
    policy_file, _ = export_run(run)
    cases = [
        (["ope", str(tmp_path / "nowhere")], "not found"),
        (["ope", str(policy_file)], "--dataset"),
        (["ope", str(run), "--risk", "cvar:2"], "eta"),
        (["ope", str(run), "--gamma", "1.5"], "gamma"),
        (["ope", str(run), "--dataset", "pointmass"], "dimensions"),
    ]
    for argv, needle in cases:
        code, _, err = run_cli(argv + ["--no-progress"], capsys)
        assert_one_line_error(code, err, needle)
    assert not (run / "ope.json").exists()
