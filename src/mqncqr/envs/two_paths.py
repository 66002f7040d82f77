"""Two paths (Fig. 1 of the paper): a task whose return distributions are known
(docs/algorithm.md#built-in-tasks).

The first action's sign picks the path: a < 0 -> path 1 (safe, cost 5 for sure), a >= 0 ->
path 2 (risky, cost 3 with probability 0.9 and 20 with probability 0.1). Mean -5 vs -4.7,
CVaR_0.1 -5 vs -20. With ``length`` L > 0 the path is chosen at the first step, then L
deterministic steps follow and the outcome is paid at the last one, so the discounted return
is gamma^L times the outcome: a test that the distributional backup carries a tail through time.

Observation: [at_start, on_path_1, on_path_2, steps_done / (L + 1)]. Actions live in [-1, 1].
"""

from __future__ import annotations

import dataclasses

import numpy as np

SAFE_COST = 5.0
RISKY_COST = 3.0
RISKY_TAIL_COST = 20.0
RISKY_TAIL_PROB = 0.1


@dataclasses.dataclass
class TwoPaths:
    """Vectorised Two-paths environment with a numpy Generator (reset/step on n copies)."""

    length: int = 0
    obs_dim: int = 4
    act_dim: int = 1

    def __post_init__(self):
        if self.length < 0:
            raise ValueError(f"two-paths length must be >= 0, got {self.length}")
        self._t = self._path = None

    def _obs(self):
        n = self._t.shape[0]
        obs = np.zeros((n, 4), np.float32)
        obs[:, 0] = self._t == 0
        obs[:, 1] = self._path == 1
        obs[:, 2] = self._path == 2
        obs[:, 3] = self._t / (self.length + 1)
        return obs

    def reset(self, n: int, rng: np.random.Generator):
        self._rng = rng
        self._t = np.zeros(n, np.int64)
        self._path = np.zeros(n, np.int64)
        return self._obs()

    def step(self, action):
        """-> obs, reward, terminated, info (info['risky'] marks steps on the risky path)."""
        action = np.asarray(action, np.float32).reshape(len(self._t), -1)
        start = self._t == 0
        self._path = np.where(start, np.where(action[:, 0] >= 0, 2, 1), self._path)
        self._t = self._t + 1
        final = self._t == self.length + 1
        tail = self._rng.random(len(self._t)) < RISKY_TAIL_PROB
        outcome = np.where(self._path == 1, -SAFE_COST,
                           np.where(tail, -RISKY_TAIL_COST, -RISKY_COST))
        reward = np.where(final, outcome, 0.0).astype(np.float32)
        info = {"risky": self._path == 2}
        return self._obs(), reward, final, info


def true_quantile(path: int, tau, gamma: float = 0.99, length: int = 0):
    """Closed-form quantile function of the discounted return on `path` (1 safe, 2 risky)."""
    tau = np.asarray(tau, np.float64)
    scale = gamma**length
    if path == 1:
        return np.full_like(tau, -SAFE_COST * scale)
    return np.where(tau < RISKY_TAIL_PROB, -RISKY_TAIL_COST, -RISKY_COST) * scale


def true_cvar(path: int, eta: float, gamma: float = 0.99, length: int = 0) -> float:
    """Closed-form CVaR_eta of the discounted return on `path`."""
    scale = gamma**length
    if path == 1:
        return -SAFE_COST * scale
    tail = min(eta, RISKY_TAIL_PROB)
    return scale * (-RISKY_TAIL_COST * tail - RISKY_COST * (eta - tail)) / eta


def make_dataset(size: int = 10_000, seed: int = 0, length: int = 0, gamma: float = 0.99):
    """Offline data from a uniform behaviour policy on [-1, 1] (both paths about equally).

    Deterministic given the seed. Returns a dict of numpy arrays in D4RL transition form
    (observations, actions, rewards, next_observations, terminals, timeouts).
    """
    if size < 1:
        raise ValueError(f"two-paths dataset size must be positive, got {size}")
    rng = np.random.default_rng(seed)
    env = TwoPaths(length)
    episodes = -(-size // (length + 1))
    cols = {k: [] for k in ("observations", "actions", "rewards", "next_observations",
                            "terminals")}
    obs = env.reset(episodes, rng)
    for _ in range(length + 1):
        action = rng.uniform(-1, 1, (episodes, 1)).astype(np.float32)
        next_obs, reward, done, _ = env.step(action)
        for key, value in zip(cols, (obs, action, reward, next_obs, done), strict=True):
            cols[key].append(value)
        obs = next_obs
    # interleave so that each episode's steps are consecutive rows
    data = {k: np.stack(v, axis=1).reshape((-1,) + np.asarray(v[0]).shape[1:])[:size]
            for k, v in cols.items()}
    data["terminals"] = data["terminals"].astype(np.float32)
    data["timeouts"] = np.zeros(len(data["rewards"]), np.float32)
    return data
