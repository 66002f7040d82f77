"""Stochastic locomotion tasks (Section V-B, docs/algorithm.md#stochastic-mujoco): presets, live
wrapper vs offline relabelling."""

from __future__ import annotations

import dataclasses
import functools

import gymnasium as gym
import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.data.dataset import DatasetError
from mqncqr.data.formats import read_hdf5_arrays, save_hdf5
from mqncqr.data.relabel import (
    ACT_DIMS,
    HEALTH,
    OBS_DIMS,
    healthy_from_obs,
    next_observations,
    relabel,
    replay_halfcheetah,
)
from mqncqr.envs.stochastic import (
    ENV_IDS,
    PRESETS,
    RiskyLocomotion,
    RiskyParams,
    VectorRiskyEnv,
    make_risky_env,
    risky_params,
    to_env_action,
)
from mqncqr.evaluate import evaluate

# (task, variant): kind, threshold, prob, cost, forward reward removed (the table of
# docs/algorithm.md#stochastic-mujoco)
SPEC_TABLE = {
    ("halfcheetah", "official"): ("velocity", 4.0, 0.05, 70.0, True),
    ("halfcheetah", "paper"): ("velocity", 4.0, 0.1, 70.0, False),  # r - q 1{v >= 4} B
    ("halfcheetah-expert", "official"): ("velocity", 10.0, 0.05, 60.0, True),
    ("halfcheetah-expert", "paper"): ("velocity", 10.0, 0.1, 70.0, False),
    ("hopper", "official"): ("angle", 0.1, 0.1, 50.0, False),
    ("hopper", "paper"): ("angle", 0.5, 0.1, 50.0, False),
    ("walker2d", "official"): ("angle", 0.5, 0.1, 30.0, False),
    ("walker2d", "paper"): ("angle", 0.5, 0.1, 30.0, False),
}

# Lower thresholds than the presets, so that a random policy visits risky and safe states.
TEST_THRESHOLDS = {"halfcheetah": 0.3, "hopper": 0.05, "walker2d": 0.1}
STEPS = 300
EPISODE_STEPS = 100  # short TimeLimit so that the rollouts contain timeouts


def test_presets_hold_the_spec_numbers():
    assert set(PRESETS) == set(SPEC_TABLE)
    for key, (kind, threshold, prob, cost, remove_forward) in SPEC_TABLE.items():
        expected = RiskyParams(kind, threshold, prob, cost, remove_forward)
        assert PRESETS[key] == expected, key
        assert risky_params(*key) == expected


@pytest.mark.parametrize("kwargs", [dict(kind="speed"), dict(prob=1.5), dict(prob=-0.1),
                                    dict(threshold=float("nan")), dict(threshold=-0.1)])
def test_params_are_validated(kwargs):
    with pytest.raises(ValueError):
        RiskyParams(**{**dict(kind="angle", threshold=0.1, prob=0.1, cost=1.0), **kwargs})


def test_unknown_task_or_variant_or_kind_is_refused():
    with pytest.raises(ValueError, match="ant"):
        risky_params("ant")
    with pytest.raises(ValueError, match="text"):
        risky_params("hopper", "text")
    with pytest.raises(ValueError, match="velocity"):
        make_risky_env("halfcheetah", params=PRESETS[("hopper", "official")])


@pytest.mark.parametrize("task", ["hopper", "walker2d"])
def test_health_rules_match_the_installed_gymnasium(task):
    env = gym.make(ENV_IDS[task]).unwrapped
    assert env._healthy_z_range == HEALTH[task]["z"]
    assert env._healthy_angle_range == HEALTH[task]["angle"]
    assert getattr(env, "_healthy_state_range", None) == HEALTH[task]["state"]
    assert env.observation_space.shape == (OBS_DIMS[task],)
    env.close()


def test_action_rescaling():
    a = np.array([[-1.0, 1.0], [0.0, 0.5]])
    np.testing.assert_array_equal(to_env_action(a, -np.ones(2), np.ones(2)), a)
    scaled = to_env_action(a, np.array([-2.0, 0.0]), np.array([2.0, 1.0]))
    np.testing.assert_allclose(scaled, [[-2.0, 1.0], [0.0, 0.75]])


def low_threshold_params(task: str, prob: float) -> RiskyParams:
    """The preset of `task` with a low threshold and the given probability."""
    return dataclasses.replace(PRESETS[(task, "official")], threshold=TEST_THRESHOLDS[task],
                               prob=prob)




def rollout(task: str, params: RiskyParams, seed: int = 0, steps: int = STEPS) -> dict:
    """Random policy on the live risky env and on an unwrapped twin with the same seeds.

    Returns D4RL-style float64 arrays (rewards = the twin's base rewards) plus the live
    `live_rewards`, `live_risky`, `live_penalized`, `forward` and the twin's `healthy`.
    """
    env = make_risky_env(task, params=params, seed=seed, max_episode_steps=EPISODE_STEPS)
    twin = gym.make(ENV_IDS[task], max_episode_steps=EPISODE_STEPS)
    rng = np.random.default_rng(seed + 1)
    obs, _ = env.reset(seed=seed)
    twin_obs, _ = twin.reset(seed=seed)
    rows = []
    for t in range(steps):
        action = rng.uniform(-1.0, 1.0, env.action_space.shape)
        next_obs, reward, terminated, truncated, info = env.step(action)
        twin_next, base, twin_term, twin_trunc, twin_info = twin.step(action)
        assert np.array_equal(next_obs, twin_next) and terminated == twin_term
        assert info["base_reward"] == base
        healthy = bool(getattr(twin.unwrapped, "is_healthy", True))
        rows.append(dict(observations=obs, actions=action, rewards=base,
                         next_observations=next_obs, terminals=float(terminated),
                         timeouts=float(truncated and not terminated), live_rewards=reward,
                         live_risky=info["risky"], live_penalized=info["penalized"],
                         forward=twin_info["reward_forward"], healthy=healthy))
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + t + 1)
            twin_obs, _ = twin.reset(seed=seed + t + 1)
            assert np.array_equal(obs, twin_obs)
    env.close()
    twin.close()
    return {k: np.asarray([r[k] for r in rows]) for k in rows[0]}


D4RL_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals",
             "timeouts")


def d4rl(record: dict, with_next: bool = True) -> dict:
    keys = D4RL_KEYS if with_next else tuple(k for k in D4RL_KEYS if k != "next_observations")
    return {k: record[k] for k in keys}


def expected_penalized_rewards(record: dict, params: RiskyParams) -> np.ndarray:
    return record["rewards"] - params.cost - (record["forward"] if params.remove_forward
                                              else 0.0)


@functools.cache
def certain_rollout(task: str) -> tuple[RiskyParams, dict]:
    """(params, rollout) with prob 1, so that every risky step is penalized; made once."""
    params = low_threshold_params(task, 1.0)
    return params, rollout(task, params)


LIVE_TASKS = ["hopper", "walker2d", "halfcheetah"]


@pytest.mark.parametrize("task", LIVE_TASKS)
def test_live_and_offline_agree_when_every_risky_step_is_penalized(task):
    params, record = certain_rollout(task)
    live_risky = record["live_risky"]
    assert 0 < live_risky.sum() < len(live_risky), "need both risky and safe steps"
    np.testing.assert_array_equal(record["live_penalized"], live_risky)
    result = relabel(d4rl(record), task, params=params, seed=0)
    np.testing.assert_array_equal(result.risky, live_risky)
    np.testing.assert_array_equal(result.penalized, live_risky)
    rewards = result.data["rewards"]
    np.testing.assert_allclose(rewards, record["live_rewards"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rewards[live_risky],
                               expected_penalized_rewards(record, params)[live_risky],
                               rtol=0, atol=1e-9)
    np.testing.assert_array_equal(rewards[~live_risky], record["rewards"][~live_risky])
    assert result.metadata["risky_rows"] == result.metadata["penalized_rows"] == live_risky.sum()
    assert result.metadata["variant"] == "custom"


@pytest.mark.parametrize("task", LIVE_TASKS)
def test_offline_without_next_observations_uses_the_next_row(task):
    params, record = certain_rollout(task)
    result = relabel(d4rl(record, with_next=False), task, params=params, seed=0)
    ends = (record["terminals"] + record["timeouts"]) > 0
    assert ends[:-1].any(), "the rollout should cross episode boundaries"
    if task.startswith("halfcheetah"):  # re-simulated: every row is known
        np.testing.assert_array_equal(result.risky, record["live_risky"])
        return
    known = np.append(~ends[:-1], False)
    np.testing.assert_array_equal(result.risky[known], record["live_risky"][known])
    assert not result.risky[~known].any()
    np.testing.assert_array_equal(result.data["rewards"][~known], record["rewards"][~known])
    assert result.metadata["unknown_next_rows"] == (~known).sum()


@pytest.mark.parametrize("task", ["hopper", "walker2d"])
def test_health_from_observation_matches_is_healthy(task):
    record = certain_rollout(task)[1]
    np.testing.assert_array_equal(healthy_from_obs(task, record["next_observations"]),
                                  record["healthy"])
    assert not record["healthy"].all(), "the rollout should contain falls"


@pytest.mark.parametrize("task", ["hopper", "walker2d", "halfcheetah"])
def test_live_and_offline_with_half_probability(task):
    params = low_threshold_params(task, 0.5)
    record = rollout(task, params, seed=3)
    result = relabel(d4rl(record), task, params=params, seed=3)
    np.testing.assert_array_equal(result.risky, record["live_risky"])
    assert not (result.penalized & ~result.risky).any()
    assert not (record["live_penalized"] & ~record["live_risky"]).any()
    hit = result.penalized
    assert 0 < hit.sum() < result.risky.sum()
    rewards = result.data["rewards"]
    np.testing.assert_array_equal(rewards[~hit], record["rewards"][~hit])
    np.testing.assert_allclose(rewards[hit], expected_penalized_rewards(record, params)[hit],
                               rtol=0, atol=1e-9)
    # one draw per step (live) and per row (offline) from the same seed: the same penalties
    np.testing.assert_array_equal(hit, record["live_penalized"])


def test_halfcheetah_replay_reproduces_the_recorded_rewards():
    record = certain_rollout("halfcheetah")[1]
    replay = replay_halfcheetah(record["observations"], record["actions"])
    np.testing.assert_allclose(replay["reward"], record["rewards"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(replay["reward_forward"], record["forward"], rtol=0, atol=1e-6)
    result = relabel(d4rl(record), "halfcheetah", seed=0)
    assert result.metadata["replay_reward_max_abs_error"] < 1e-6


def test_halfcheetah_resimulated_reward_replaces_the_files():
    """`halfcheetah_reward="resimulated"` (the release) writes the re-simulated reward into
    every row, penalized or not; the default keeps the file's own."""
    params, record = certain_rollout("halfcheetah")
    data = dict(d4rl(record), rewards=np.zeros_like(record["rewards"]))  # wrong rewards
    own = relabel(data, "halfcheetah", params=params)
    resimulated = relabel(data, "halfcheetah", params=params, halfcheetah_reward="resimulated")
    np.testing.assert_array_equal(resimulated.penalized, own.penalized)
    assert 0 < own.penalized.sum() < len(own.penalized)
    loss = params.cost + record["forward"]
    np.testing.assert_allclose(own.data["rewards"], np.where(own.penalized, -loss, 0.0),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(resimulated.data["rewards"], record["live_rewards"], rtol=0,
                               atol=1e-6)
    assert own.metadata["halfcheetah_reward"] == "file" and "pitch" not in own.metadata
    assert resimulated.metadata["halfcheetah_reward"] == "resimulated"


def synthetic_poses(task: str, rows: int, seed: int) -> dict:
    """Rows of `task` whose heights and pitches reach beyond v5's health limits, with
    `next_observations` unrelated to the next row."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(0.0, 1.0, (2, rows, OBS_DIMS[task])).astype(np.float32)
    obs[:, :, 0] = rng.uniform(0.3, 2.5, (2, rows))
    obs[:, :, 1] = rng.uniform(-1.5, 1.5, (2, rows)) * HEALTH[task]["angle"][1]
    return dict(observations=obs[0], next_observations=obs[1],
                actions=rng.uniform(-1, 1, (rows, ACT_DIMS[task])).astype(np.float32),
                rewards=rng.normal(0, 1, rows).astype(np.float32),
                terminals=(rng.random(rows) < 0.1).astype(np.float32),
                timeouts=np.zeros(rows, np.float32))


@pytest.mark.parametrize("task, seed", [("hopper", 0), ("walker2d", 1)])
def test_current_pitch_reads_the_rows_own_angle_without_a_health_check(task, seed):
    """`pitch="current"` (the release's and O-RAAC's rule) against NumPy: risky when the
    row's own obs[1] is outside (-threshold, threshold), healthy or not."""
    data = synthetic_poses(task, 400, seed)
    params = dataclasses.replace(PRESETS[(task, "official")], prob=0.5)
    result = relabel(data, task, params=params, seed=seed + 7, pitch="current")
    angle = data["observations"][:, 1].astype(np.float64)
    risky = (angle <= -params.threshold) | (angle >= params.threshold)
    hit = risky & (np.random.default_rng(seed + 7).random(len(angle)) < 0.5)
    rewards = data["rewards"].astype(np.float64)
    np.testing.assert_array_equal(result.risky, risky)
    np.testing.assert_array_equal(result.penalized, hit)
    np.testing.assert_array_equal(
        result.data["rewards"], np.where(hit, rewards - params.cost, rewards).astype(np.float32))
    unhealthy = ~healthy_from_obs(task, data["observations"])
    assert (risky & unhealthy).any() and (risky & ~unhealthy).any() and 0 < hit.sum()
    assert result.metadata["pitch"] == "current" and result.metadata["unknown_next_rows"] == 0
    assert "halfcheetah_reward" not in result.metadata
    default = relabel(data, task, params=params, seed=seed + 7)
    assert default.metadata["pitch"] == "next"
    assert not np.array_equal(default.risky, result.risky)


def test_relabel_rules_are_checked():
    data = synthetic_hopper(8, 0, with_next=True)
    with pytest.raises(DatasetError, match="pitch 'bogus'"):
        relabel(data, "hopper", pitch="bogus")
    with pytest.raises(DatasetError, match="halfcheetah_reward 'resimulated' does not apply"):
        relabel(data, "hopper", halfcheetah_reward="resimulated")


@pytest.mark.parametrize("flags, needle", [
    (["--pitch", "bogus"], "argument --pitch: invalid choice: 'bogus'"),
    (["--halfcheetah-reward", "bogus"], "argument --halfcheetah-reward: invalid choice"),
    (["--halfcheetah-reward", "file"], "--halfcheetah-reward does not apply to --task hopper"),
    (["--task", "halfcheetah", "--pitch", "next"], "--pitch does not apply to --task halfc"),
])
def test_relabel_cli_refuses_a_bad_rule_in_one_line(flags, needle, tmp_path, capsys):
    out = tmp_path / "out.hdf5"
    code, _, err = run_cli(["relabel", str(tmp_path / "in.hdf5"), "--task", "hopper",
                            "--out", str(out), *flags], capsys)
    assert_one_line_error(code, err, needle)
    assert not out.exists()


def test_relabel_cli_records_the_pitch_rule(tmp_path, capsys):
    data = synthetic_poses("hopper", 50, 2)
    save_hdf5(tmp_path / "in.hdf5", data, {})
    code, stdout, _ = run_cli(["relabel", str(tmp_path / "in.hdf5"), "--task", "hopper",
                               "--pitch", "current", "--out", str(tmp_path / "out.hdf5")],
                              capsys)
    assert code == 0 and "pitch current" in stdout
    arrays, meta = read_hdf5_arrays(tmp_path / "out.hdf5")
    assert meta["stochastic"]["pitch"] == "current"
    expected = relabel(data, "hopper", pitch="current").data["rewards"]
    np.testing.assert_array_equal(arrays["rewards"], expected)


def synthetic_hopper(rows: int, seed: int, with_next: bool) -> dict:
    """Hopper-shaped rows with pitches and heights around the health limits."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(0.0, 1.0, (rows, 11)).astype(np.float32)
    obs[:, 0] = rng.uniform(0.5, 1.5, rows)
    obs[:, 1] = rng.uniform(-0.3, 0.3, rows)
    data = dict(observations=obs,
                actions=rng.uniform(-1, 1, (rows, 3)).astype(np.float32),
                rewards=rng.normal(0, 1, rows).astype(np.float32),
                terminals=(rng.random(rows) < 0.1).astype(np.float32),
                timeouts=(rng.random(rows) < 0.1).astype(np.float32))
    if with_next:
        data["next_observations"] = np.roll(obs, -1, axis=0)
    return data


@settings(max_examples=30, deadline=None)
@given(rows=st.integers(1, 60), seed=st.integers(0, 2**16), with_next=st.booleans(),
       prob=st.sampled_from([0.0, 0.3, 1.0]))
def test_relabel_properties(rows, seed, with_next, prob):
    data = synthetic_hopper(rows, seed, with_next)
    before = {k: v.copy() for k, v in data.items()}
    params = dataclasses.replace(PRESETS[("hopper", "official")], prob=prob)
    result = relabel(data, "hopper", params=params, seed=seed)
    for key, value in before.items():  # the input is untouched
        assert data[key].tobytes() == value.tobytes() and data[key].dtype == value.dtype
    assert set(result.data) == set(data)
    for key in data:
        assert result.data[key].shape == data[key].shape
        assert result.data[key] is not data[key]
        if key != "rewards":
            np.testing.assert_array_equal(result.data[key], data[key])
    assert result.data["rewards"].dtype == np.float32
    _, known = next_observations(data)
    assert not (result.penalized & ~result.risky).any()
    assert not (result.risky & ~known).any()
    if prob == 1.0:
        np.testing.assert_array_equal(result.penalized, result.risky)
    if prob == 0.0:
        assert not result.penalized.any()
    changed = result.data["rewards"] != data["rewards"]
    np.testing.assert_array_equal(changed, result.penalized)
    np.testing.assert_allclose(result.data["rewards"][changed],
                               data["rewards"][changed] - params.cost, rtol=1e-6)
    again = relabel(data, "hopper", params=params, seed=seed)
    np.testing.assert_array_equal(again.data["rewards"], result.data["rewards"])
    np.testing.assert_array_equal(again.risky, result.risky)


def test_relabel_records_parameters_and_depends_on_the_seed():
    data = synthetic_hopper(2000, 0, with_next=True)
    a = relabel(data, "hopper", "official", seed=1)
    b = relabel(data, "hopper", "official", seed=2)
    meta = a.metadata
    assert meta["task"] == "hopper" and meta["variant"] == "official" and meta["seed"] == 1
    for field, value in dataclasses.asdict(PRESETS[("hopper", "official")]).items():
        assert meta[field] == value
    assert meta["risky_rows"] == a.risky.sum() > 0
    assert meta["penalized_rows"] == a.penalized.sum() > 0
    assert not np.array_equal(a.penalized, b.penalized)
    np.testing.assert_array_equal(a.risky, b.risky)


def test_last_row_without_next_observation_keeps_its_reward():
    data = synthetic_hopper(5, 0, with_next=False)
    data["terminals"][:] = 0.0
    data["timeouts"][:] = 0.0
    data["observations"][:, 0] = 1.0  # healthy height
    data["observations"][:, 1] = 0.15  # risky, healthy pitch
    data["observations"][:, 2:] = 0.0
    params = dataclasses.replace(PRESETS[("hopper", "official")], prob=1.0)
    result = relabel(data, "hopper", params=params)
    np.testing.assert_array_equal(result.risky, [True, True, True, True, False])
    assert result.data["rewards"][-1] == data["rewards"][-1]
    np.testing.assert_allclose(result.data["rewards"][:-1], data["rewards"][:-1] - 50.0)


def _drop(key):
    return lambda d: {k: v for k, v in d.items() if k != key}


def _set(key, fn):
    return lambda d: {**d, key: fn(d[key])}


@pytest.mark.parametrize("mutate, key", [
    (_drop("timeouts"), "timeouts"),
    (_drop("observations"), "observations"),
    (_set("observations", lambda v: v[:, :10]), "observations"),
    (_set("next_observations", lambda v: v[:, :5]), "next_observations"),
    (_set("actions", lambda v: v[:, :2]), "actions"),
    (_set("actions", lambda v: 2.0 * v + 2.0), "actions"),
    (_set("rewards", lambda v: v[:-1]), "rewards"),
    (_set("rewards", lambda v: v[:, None]), "rewards"),
    (_set("terminals", lambda v: np.full(v.shape, np.nan)), "terminals"),
    (_set("observations", lambda v: v[:0]), "observations"),
])
def test_bad_input_names_the_key(mutate, key):
    data = mutate(synthetic_hopper(8, 0, with_next=True))
    with pytest.raises(DatasetError, match=f"'{key}'"):
        relabel(data, "hopper")


def test_unknown_task_or_variant_is_a_dataset_error():
    data = synthetic_hopper(8, 0, with_next=True)
    with pytest.raises(DatasetError, match="ant"):
        relabel(data, "ant")
    with pytest.raises(DatasetError, match="bogus"):
        relabel(data, "hopper", variant="bogus")
    with pytest.raises(DatasetError, match="width 11"):
        relabel(data, "walker2d")


def test_wrapper_adds_info_and_make_risky_env_builds_v5():
    env = make_risky_env("walker2d", "paper", seed=0)
    assert isinstance(env, RiskyLocomotion) and env.spec.id == "Walker2d-v5"
    assert env.params == PRESETS[("walker2d", "paper")]
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(env.action_space.shape))
    for key, kind in (("risky", bool), ("penalized", bool), ("x_velocity", float),
                      ("angle", float), ("base_reward", float)):
        assert isinstance(info[key], kind), key
    assert info["angle"] == env.unwrapped.data.qpos[2]
    env.close()


@pytest.mark.parametrize("task, mean_key", [("hopper", "abs_angle"),
                                            ("halfcheetah", "velocity")])
def test_vector_env_works_with_the_evaluator(task, mean_key):
    env = VectorRiskyEnv(task, n_max=3,
                         params=low_threshold_params(task, 1.0))
    assert env.info_means == (mean_key,) and env.max_steps == 1000
    first = env.reset(3, np.random.default_rng(0))
    assert first.shape == (3, env.obs_dim)
    np.testing.assert_array_equal(first, env.reset(3, np.random.default_rng(0)))
    assert not np.array_equal(first, env.reset(3, np.random.default_rng(1)))
    rng = np.random.default_rng(0)
    env.reset(3, np.random.default_rng(0))
    done = np.zeros(3, bool)
    for _ in range(40):
        obs, reward, done_now, info = env.step(rng.uniform(-1, 1, (3, env.act_dim)))
        assert obs.shape == (3, env.obs_dim) and reward.shape == done_now.shape == (3,)
        assert info["risky"].dtype == bool and info[mean_key].shape == (3,)
        assert (reward[done] == 0).all() and done_now[done].all()
        np.testing.assert_array_equal(info["abs_angle"], np.abs(info["angle"]))
        done = done_now
    with pytest.raises(ValueError):
        env.reset(4, rng)
    result = evaluate(env, lambda o: np.zeros((len(o), env.act_dim)), episodes=2, seed=0,
                      max_steps=30)
    key = "mean_velocity" if mean_key == "velocity" else "mean_abs_angle"
    assert result[key] is not None and 0.0 <= result["violation_ratio"] <= 1.0
    env.close()
