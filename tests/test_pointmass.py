"""Risky PointMass (docs/algorithm.md#built-in-tasks): dynamics against a direct computation, the
Monte Carlo check that the parameters separate the two objectives, and the offline data
generator."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mqncqr.envs.pointmass import ROUTES, PointMass, RoutePolicy, make_dataset
from mqncqr.evaluate import run_episodes, worst_fraction_mean
from mqncqr.tasks import get_task


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=4, max_size=4), st.integers(0, 2**31 - 1))
def test_step_matches_direct_computation(values, seed):
    env = PointMass()
    obs = env.reset(2, np.random.default_rng(seed))
    pos = obs[:, :2].astype(np.float64)
    action = np.asarray(values, np.float64).reshape(2, 2)
    # the env draws its hit coins from the same generator: replay them
    coins = np.random.default_rng(seed)
    coins.uniform(size=(2, 2))  # the reset's start noise
    u = coins.random(2)
    new_obs, reward, terminated, info = env.step(action)
    expected = np.clip(pos + 0.1 * np.clip(action, -1, 1), 0, 1)
    np.testing.assert_allclose(new_obs[:, :2], expected, atol=1e-6)
    np.testing.assert_allclose(new_obs[:, 2:], [[0.1, 0.1]] * 2)
    in_disk = np.hypot(*(expected - 0.5).T) < 0.3
    hit = in_disk & (u < 0.03)
    distance = np.hypot(*(expected - 0.1).T)
    np.testing.assert_allclose(reward, -distance - 0.1 - 12.0 * hit, atol=1e-5)
    np.testing.assert_array_equal(info["risky"], in_disk)
    np.testing.assert_array_equal(terminated, distance < 0.1)


def test_episode_limits_and_hit_rate():
    env = PointMass()
    rng = np.random.default_rng(0)
    env.reset(4000, rng)
    env._pos[:] = 0.5  # park at the disk's centre
    hits, steps = 0, 0
    for t in range(1, 101):
        _, _, terminated, info = env.step(np.zeros((4000, 2)))
        assert not terminated.any()
        assert info["timeout"].all() == (t == 100)
        hits += info["hit"].sum()
        steps += 4000
    rate = hits / steps
    assert abs(rate - 0.03) < 4 * np.sqrt(0.03 * 0.97 / steps)


def test_invalid_parameters_are_rejected():
    with pytest.raises(ValueError, match="hit_prob"):
        PointMass(hit_prob=1.5)
    with pytest.raises(ValueError, match="unknown route"):
        RoutePolicy.route(PointMass(), "sideways", 3)


def route_returns(name, n=20_000, seed=0):
    env = PointMass()
    returns, risky, lengths, _ = run_episodes(env, RoutePolicy.route(env, name, n), n, seed,
                                              env.max_steps)
    return returns, risky, lengths


def test_monte_carlo_separates_mean_and_worst_case():
    """The straight route wins on the mean and loses on worst-0.1, each by a wide margin."""
    straight, straight_risky, _ = route_returns("straight")
    assert straight_risky.mean() > 3  # it really crosses the disk
    for detour in ("detour-right", "detour-left"):
        returns, risky, lengths = route_returns(detour, seed=1)
        assert risky.mean() < 0.01 and lengths.max() < 100  # round the disk, to the goal
        assert straight.mean() - returns.mean() > 2.0  # the design asks 2 points of mean
        assert worst_fraction_mean(returns) - worst_fraction_mean(straight) > 8  # >= 5 asked
    # the margins are far outside Monte Carlo error (standard error of the mean ~0.03)
    assert straight.std() / np.sqrt(len(straight)) < 0.05


def test_dataset_is_deterministic_and_covers_both_routes():
    a, b = make_dataset(3000, 5), make_dataset(3000, 5)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(make_dataset(3000, 6)["actions"], a["actions"])
    data = make_dataset(20_000, 0)
    assert len(data["rewards"]) == 20_000
    env = PointMass()
    counts = np.bincount(data["routes"], minlength=len(ROUTES))
    assert (counts > 4000).all()
    # penalised steps are there to learn the tail from, and only inside the disk
    assert data["hits"].sum() > 100
    assert env.in_disk(data["next_observations"][data["hits"], :2]).all()
    np.testing.assert_allclose(
        data["rewards"], -np.hypot(*(data["next_observations"][:, :2] - 0.1).T) - 0.1
        - 12.0 * data["hits"], atol=1e-5)
    assert np.abs(data["actions"]).max() <= 1.0


def test_dataset_rows_form_consecutive_episodes():
    data = make_dataset(5000, 1)
    end = (data["terminals"] + data["timeouts"]) > 0
    # within an episode each row starts where the previous one ended
    cont = ~end[:-1]
    np.testing.assert_array_equal(data["observations"][1:][cont],
                                  data["next_observations"][:-1][cont])
    # terminal rows reach the goal; most episodes start near (0.9, 0.9), others anywhere or
    # in the corner round the goal
    goal_dist = np.hypot(*(data["next_observations"][data["terminals"] > 0, :2] - 0.1).T)
    assert (goal_dist < 0.1).all()
    starts = data["observations"][1:][end[:-1], :2]
    near = (np.abs(starts - 0.9) <= 0.1 + 1e-6).all(axis=1)
    assert 0.5 < near.mean() < 0.75
    assert (starts[~near] < 0.35).all(axis=1).mean() > 0.3  # by the goal, past the disk


def test_task_builds_a_valid_dataset():
    task = get_task("pointmass")
    dataset = task.make_dataset(2000, 0)
    assert (dataset.obs_dim, dataset.act_dim) == (4, 2)
    assert dataset.metadata["task"] == "pointmass" and dataset.metadata["hits"] >= 0
    assert task.max_steps == 100
