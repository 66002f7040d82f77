"""Risky PointMass (after CODAC): reach a goal, past a disk where costs strike
(docs/algorithm.md#built-in-tasks).

A point moves in [0, 1]^2 from near (0.9, 0.9) to the goal (0.1, 0.1). Each step it moves by
`step_size * a` for an action a in [-1, 1]^2 (so [-0.1, 0.1]^2 in position units) and
is clipped to the square. Reward: -||pos - goal|| - 0.1 per step, and inside the risk disk,
with probability `hit_prob` per step, an extra `-hit_cost`. The episode terminates within
`goal_radius` of the goal and is cut (a timeout, not a terminal) after `max_steps` steps.

The straight route crosses the disk; going round it costs about 3.7 points of distance for
sure. The defaults (p = 0.03, cost 12) make a rare large cost: the straight route is better
on the mean and much worse on the worst-0.1. Scripted routes from (0.9, 0.9) +- 0.05,
20,000 episodes each (`tests/test_pointmass.py` checks the margins by Monte Carlo):

    route           mean    worst-0.1   steps in disk
    straight       -6.36     -17.66        4.39
    detour-right   -8.44      -8.62        0.00
    detour-left    -8.44      -8.62        0.00

Observation: [x, y, goal_x, goal_y] (the goal is fixed but part of the observation, as in
CODAC).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class PointMass:
    """Vectorised Risky PointMass with a numpy Generator (reset/step on n copies)."""

    hit_prob: float = 0.03
    hit_cost: float = 12.0
    disk_center: tuple[float, float] = (0.5, 0.5)
    disk_radius: float = 0.3
    goal: tuple[float, float] = (0.1, 0.1)
    goal_radius: float = 0.1
    start: tuple[float, float] = (0.9, 0.9)
    start_noise: float = 0.05
    step_size: float = 0.1
    step_cost: float = 0.1
    max_steps: int = 100
    obs_dim: int = 4
    act_dim: int = 2

    def __post_init__(self):
        if not 0.0 <= self.hit_prob <= 1.0:
            raise ValueError(f"pointmass hit_prob must be in [0, 1], got {self.hit_prob}")
        if self.disk_radius < 0 or self.goal_radius <= 0 or self.step_size <= 0:
            raise ValueError("pointmass radii and step size must be positive")
        self._pos = self._t = self._rng = None

    def in_disk(self, pos) -> np.ndarray:
        """[n, 2] positions -> [n] bool, inside the risk disk."""
        return np.linalg.norm(pos - np.asarray(self.disk_center), axis=-1) < self.disk_radius

    def goal_distance(self, pos) -> np.ndarray:
        return np.linalg.norm(pos - np.asarray(self.goal), axis=-1)

    def observe(self, pos) -> np.ndarray:
        goal = np.broadcast_to(np.asarray(self.goal, np.float32), pos.shape)
        return np.concatenate([pos, goal], axis=-1).astype(np.float32)  # [n, 4]

    def reset(self, n: int, rng: np.random.Generator, positions=None):
        """n episodes near `start` (+- start_noise), or at the given [n, 2] positions."""
        self._rng = rng
        self._pos = (np.asarray(self.start)
                     + rng.uniform(-self.start_noise, self.start_noise, (n, 2)))
        if positions is not None:
            self._pos = np.clip(np.asarray(positions, np.float64).reshape(n, 2), 0.0, 1.0)
        self._t = np.zeros(n, np.int64)
        return self.observe(self._pos)

    def step(self, action):
        """-> obs, reward, terminated, info (`risky`: the new position is in the disk;
        `hit`: the cost struck; `timeout`: the step limit cut the episode)."""
        action = np.clip(np.asarray(action, np.float64).reshape(len(self._t), 2), -1.0, 1.0)
        self._pos = np.clip(self._pos + self.step_size * action, 0.0, 1.0)
        self._t = self._t + 1
        risky = self.in_disk(self._pos)
        hit = risky & (self._rng.random(len(self._t)) < self.hit_prob)
        distance = self.goal_distance(self._pos)
        reward = -distance - self.step_cost - self.hit_cost * hit
        terminated = distance < self.goal_radius
        timeout = ~terminated & (self._t >= self.max_steps)
        info = {"risky": risky, "hit": hit, "timeout": timeout}
        return self.observe(self._pos), reward.astype(np.float32), terminated, info


ROUTES = ("straight", "detour-right", "detour-left")
DETOUR_WAYPOINTS = {"detour-right": (0.8, 0.25), "detour-left": (0.25, 0.8)}


def waypoint_action(pos, target, step_size: float = 0.1):
    """Full-speed move towards `target`: [n, 2] positions and targets -> [n, 2] in [-1, 1]."""
    return np.clip((target - pos) / step_size, -1.0, 1.0)


class RoutePolicy:
    """Scripted behaviour: straight to the goal, or first to a waypoint beside the disk.

    waypoints: [n, 2] per episode, NaN rows for the straight route. Stateful (remembers which
    episodes reached their waypoint); call `reset` with each new batch of episodes.
    """

    def __init__(self, env: PointMass, waypoints):
        self.env = env
        self.waypoints = np.asarray(waypoints, np.float64)
        self.reached = np.isnan(self.waypoints).any(axis=1)

    def __call__(self, obs):
        pos = np.asarray(obs, np.float64)[:, :2]
        waypoint = np.where(self.reached[:, None], 0.0, self.waypoints)
        self.reached |= np.linalg.norm(pos - waypoint, axis=1) < self.env.step_size
        target = np.where(self.reached[:, None], np.asarray(self.env.goal), waypoint)
        return waypoint_action(pos, target, self.env.step_size)

    @classmethod
    def route(cls, env: PointMass, name: str, n: int):
        """n episodes of one named route (`straight`, `detour-right`, `detour-left`)."""
        if name not in ROUTES:
            raise ValueError(f"unknown route {name!r}; choose one of {ROUTES}")
        point = DETOUR_WAYPOINTS.get(name, (np.nan, np.nan))
        return cls(env, np.tile(np.asarray(point, np.float64), (n, 1)))


def make_dataset(size: int = 20_000, seed: int = 0, env: PointMass | None = None,
                 route_probs=(0.4, 0.3, 0.3), noise_range=(0.1, 0.6), random_action_prob=0.1,
                 start_noise: float = 0.1, uniform_start_prob: float = 0.25,
                 goal_start_prob: float = 0.15):
    """Offline data from scripted behaviour covering the straight route and both detours.

    Each episode starts near (0.9, 0.9) (+- `start_noise`), or with probability
    `uniform_start_prob` anywhere in the square, or with probability `goal_start_prob` in
    the corner square [0, 0.35]^2 round the goal (so that states off the routes are in the
    data: without them the critic took the walls and the corner next to the goal for the goal
    itself, and a deterministic policy got stuck there). It then picks a route (straight to
    the goal, or via a jittered waypoint beside the disk), then follows it with Gaussian
    action noise of a per-episode scale drawn from `noise_range` and a uniformly random action
    with probability `random_action_prob`.
    Deterministic given the seed. Returns D4RL-form numpy arrays (observations, actions,
    rewards, next_observations, terminals, timeouts, plus `hits` and `routes` per row);
    each episode's steps are consecutive rows.
    """
    if size < 1:
        raise ValueError(f"pointmass dataset size must be positive, got {size}")
    env = dataclasses.replace(env or PointMass(), start_noise=start_noise)
    rng = np.random.default_rng(seed)
    parts, total = [], 0
    while total < size:
        n = max(64, (size - total) // 8)  # episodes in this lockstep batch
        route = rng.choice(len(ROUTES), n, p=route_probs)
        waypoint = np.where(route[:, None] == 1, DETOUR_WAYPOINTS["detour-right"],
                            DETOUR_WAYPOINTS["detour-left"])
        waypoint = waypoint + rng.uniform(-0.1, 0.1, (n, 2))
        behaviour = RoutePolicy(env, np.where(route[:, None] == 0, np.nan, waypoint))
        noise = rng.uniform(*noise_range, n)
        start = env.reset(n, rng)[:, :2]
        kind = rng.random(n)
        start = np.where((kind < uniform_start_prob)[:, None], rng.uniform(0, 1, (n, 2)), start)
        by_goal = (kind >= uniform_start_prob) & (kind < uniform_start_prob + goal_start_prob)
        start = np.where(by_goal[:, None], rng.uniform(0, 0.35, (n, 2)), start)
        obs = env.reset(n, rng, start)
        alive = np.ones(n, bool)
        steps = []
        for _ in range(env.max_steps):
            action = behaviour(obs) + noise[:, None] * rng.standard_normal((n, 2))
            uniform = rng.random(n) < random_action_prob
            action = np.where(uniform[:, None], rng.uniform(-1, 1, (n, 2)), action)
            action = np.clip(action, -1.0, 1.0).astype(np.float32)
            next_obs, reward, terminated, info = env.step(action)
            steps.append((alive.copy(), obs, action, reward, next_obs, terminated,
                          info["timeout"], info["hit"]))
            alive &= ~(terminated | info["timeout"])
            obs = next_obs
            if not alive.any():
                break
        # [T, n] -> episode-major rows, keeping only the steps taken while alive
        mask = np.stack([s[0] for s in steps], axis=1).reshape(-1)  # [n*T]
        cols = [np.stack([s[k] for s in steps], axis=1) for k in range(1, 8)]
        cols = [c.reshape((-1,) + c.shape[2:])[mask] for c in cols]
        cols.append(np.repeat(route, len(steps))[mask])
        parts.append(cols)
        total += int(mask.sum())
    keys = ("observations", "actions", "rewards", "next_observations", "terminals",
            "timeouts", "hits", "routes")
    data = {k: np.concatenate([p[i] for p in parts])[:size] for i, k in enumerate(keys)}
    for key in ("terminals", "timeouts"):
        data[key] = data[key].astype(np.float32)
    return data
