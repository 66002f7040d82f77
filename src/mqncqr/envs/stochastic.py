"""Stochastic (risk-sensitive) MuJoCo locomotion tasks (Section V-B; ORAAC's benchmark).

A risky event is a state predicate; in a risky state a cost strikes with probability `prob`:

    task               risky event                              prob   cost   forward reward
    halfcheetah        x-velocity > 4                           0.05   70     removed
    halfcheetah-expert x-velocity > 10                          0.05   60     removed
    hopper             pitch outside (-0.1, 0.1) while healthy  0.1    50     kept
    walker2d           pitch outside (-0.5, 0.5) while healthy  0.1    30     kept

(`official`: the released code that produced the paper's Table III; `paper`: the printed
text, which says p 0.1, cost 70 for halfcheetah and threshold 0.5 for hopper and walker2d.)

Three ways in: the Gymnasium wrapper `RiskyLocomotion` (one env, `make_risky_env`), the
vectorised evaluation adapter `VectorRiskyEnv` (the `reset(n, rng)` / `step(actions)`
interface of `mqncqr.evaluate`), and the offline relabelling in `mqncqr.data.relabel`, which
shares the predicates and the penalty below so that live and offline agree.

Penalty draws: each wrapper owns a numpy Generator and draws exactly one uniform per step
(risky or not); the penalty fires when the state is risky and the draw is < prob. The
offline relabelling draws one uniform per row in row order from `Generator(seed)`, so a
dataset recorded in step order from one wrapper seeded with `seed` relabels to the same
penalties.

Needs `gymnasium` with its MuJoCo environments (v5).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

KINDS = ("velocity", "angle")
TASKS = ("halfcheetah", "halfcheetah-expert", "hopper", "walker2d")
VARIANTS = ("official", "paper")
ENV_IDS = {"halfcheetah": "HalfCheetah-v5", "halfcheetah-expert": "HalfCheetah-v5",
           "hopper": "Hopper-v5", "walker2d": "Walker2d-v5"}
MAX_STEPS = 1000  # Gymnasium's TimeLimit for the three v5 envs


@dataclasses.dataclass(frozen=True)
class RiskyParams:
    """Every number of a risky event.

    kind: 'velocity' (risky when x-velocity > threshold) or 'angle' (risky when the pitch
    qpos[2] is outside the open interval (-threshold, threshold) and the body is healthy).
    When the penalty fires (probability `prob` in a risky state), `cost` is subtracted from
    the reward, and with `remove_forward` the forward reward is subtracted as well.
    """

    kind: str
    threshold: float
    prob: float
    cost: float
    remove_forward: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"RiskyParams.kind must be one of {KINDS}, got {self.kind!r}")
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"RiskyParams.prob must be in [0, 1], got {self.prob}")
        if not (np.isfinite(self.threshold) and np.isfinite(self.cost)):
            raise ValueError("RiskyParams.threshold and cost must be finite")
        if self.kind == "angle" and self.threshold < 0:
            raise ValueError(f"an angle threshold must be >= 0, got {self.threshold}")


_CHEETAH = dict(kind="velocity", remove_forward=True)
# the paper's text: r - q 1{v >= v_bar} B_0.1, the forward reward kept
_CHEETAH_PAPER = dict(kind="velocity", remove_forward=False)
PRESETS: dict[tuple[str, str], RiskyParams] = {
    ("halfcheetah", "official"): RiskyParams(threshold=4.0, prob=0.05, cost=70.0, **_CHEETAH),
    ("halfcheetah", "paper"): RiskyParams(threshold=4.0, prob=0.1, cost=70.0,
                                          **_CHEETAH_PAPER),
    ("halfcheetah-expert", "official"): RiskyParams(threshold=10.0, prob=0.05, cost=60.0,
                                                    **_CHEETAH),
    # the paper's text gives one halfcheetah setting (p 0.1, q 70) for every dataset
    ("halfcheetah-expert", "paper"): RiskyParams(threshold=10.0, prob=0.1, cost=70.0,
                                                 **_CHEETAH_PAPER),
    ("hopper", "official"): RiskyParams("angle", threshold=0.1, prob=0.1, cost=50.0),
    # v5's Hopper is unhealthy beyond |pitch| 0.2, so with 0.5 no healthy state is risky
    ("hopper", "paper"): RiskyParams("angle", threshold=0.5, prob=0.1, cost=50.0),
    ("walker2d", "official"): RiskyParams("angle", threshold=0.5, prob=0.1, cost=30.0),
    ("walker2d", "paper"): RiskyParams("angle", threshold=0.5, prob=0.1, cost=30.0),
}


def risky_params(task: str, variant: str = "official") -> RiskyParams:
    """The preset for (task, variant); ValueError naming the choices otherwise."""
    if task not in TASKS:
        raise ValueError(f"unknown risky task {task!r}; choose one of {TASKS}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown risky variant {variant!r}; choose one of {VARIANTS}")
    return PRESETS[(task, variant)]


def check_params(task: str, params: RiskyParams) -> None:
    """The event kind must suit the task (velocity for halfcheetah, angle otherwise)."""
    expected = "velocity" if task.startswith("halfcheetah") else "angle"
    if params.kind != expected:
        raise ValueError(f"task {task!r} needs a {expected!r} risky event, got {params.kind!r}")


def velocity_risky(x_velocity, threshold: float) -> np.ndarray:
    """[...] x-velocities -> [...] bool, strictly faster than the threshold."""
    return np.asarray(x_velocity) > threshold


def angle_risky(angle, threshold: float) -> np.ndarray:
    """[...] pitch angles -> [...] bool, outside the open interval (-threshold, threshold)."""
    angle = np.asarray(angle)
    return ~((-threshold < angle) & (angle < threshold))


def penalize(reward, penalized, forward_reward, params: RiskyParams) -> np.ndarray:
    """reward - cost (- forward reward with `remove_forward`) where `penalized`; float64."""
    reward = np.asarray(reward, np.float64)
    loss = params.cost + (np.asarray(forward_reward, np.float64) if params.remove_forward
                          else 0.0)
    return np.where(penalized, reward - loss, reward)


def to_env_action(action, low, high) -> np.ndarray:
    """Actions in [-1, 1] -> the env's box [low, high] (unchanged when the box is [-1, 1],
    which is the case for all three tasks; avoiding the affine map keeps replays bit-exact)."""
    action = np.asarray(action, np.float64)
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if np.all(low == -1.0) and np.all(high == 1.0):
        return action
    return low + 0.5 * (action + 1.0) * (high - low)


class RiskyLocomotion(gym.Wrapper):
    """Adds the paper's risky event (Section V-B) to HalfCheetah-v5, Hopper-v5 or Walker2d-v5.

    After each step: risky = x_velocity > threshold (velocity kind) or pitch qpos[2] outside
    (-threshold, threshold) while `is_healthy` (angle kind); one uniform is drawn from the
    wrapper's own Generator every step and the penalty fires when risky and the draw < prob.
    info gains `risky`, `penalized` (bool), `x_velocity`, `angle` (qpos[2]) and
    `base_reward` (the reward before the penalty).
    """

    def __init__(self, env: gym.Env, params: RiskyParams, seed: int = 0):
        super().__init__(env)
        self.params = params
        self.seed_penalty(seed)

    def seed_penalty(self, seed) -> None:
        """Restart the penalty draws from `Generator(seed)` (env resets do not touch them)."""
        self._penalty_rng = np.random.default_rng(seed)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        base = self.env.unwrapped
        x_velocity = float(info["x_velocity"])
        angle = float(base.data.qpos[2])
        if self.params.kind == "velocity":
            risky = bool(velocity_risky(x_velocity, self.params.threshold))
        else:
            risky = bool(angle_risky(angle, self.params.threshold)) and bool(base.is_healthy)
        draw = self._penalty_rng.random()  # every step, so draws line up with dataset rows
        penalized = risky and draw < self.params.prob
        new_reward = float(penalize(reward, penalized, info.get("reward_forward", 0.0),
                                    self.params))
        info = dict(info, risky=risky, penalized=penalized, x_velocity=x_velocity,
                    angle=angle, base_reward=float(reward))
        return obs, new_reward, terminated, truncated, info


def make_risky_env(task: str, variant: str = "official", seed: int = 0,
                   params: RiskyParams | None = None, **env_kwargs: Any) -> RiskyLocomotion:
    """gym.make the task's v5 env (with its 1000-step TimeLimit) and wrap it.

    `params` overrides the preset (then `variant` is ignored); `seed` seeds the penalty
    draws only: seed the env itself with `reset(seed=...)`.
    """
    params = risky_params(task, variant) if params is None else params
    check_params(task, params)
    return RiskyLocomotion(gym.make(ENV_IDS[task], **env_kwargs), params, seed)


class VectorRiskyEnv:
    """n risky envs in lockstep with the `reset(n, rng)` / `step(actions)` interface of
    `mqncqr.evaluate` (like `PointMass`). Actions are in [-1, 1] and rescaled to the box.

    Sub-envs are made on demand and reused across resets (at most `n_max` when given). A
    finished env is not stepped again: it repeats its last observation with reward 0, done
    True and zero info. info holds [n] arrays: `risky`, `penalized`, `x_velocity`, `angle`,
    `base_reward`, `velocity` (the signed x-velocity, halfcheetah's reported number) and
    `abs_angle` (|pitch|, hopper's and walker2d's).
    """

    max_steps = MAX_STEPS

    def __init__(self, task: str, variant: str = "official", n_max: int | None = None,
                 params: RiskyParams | None = None):
        self.task = task
        self.params = risky_params(task, variant) if params is None else params
        check_params(task, self.params)
        self.variant = variant if params is None else "custom"
        self.n_max = n_max
        self.info_means = ("velocity",) if self.params.kind == "velocity" else ("abs_angle",)
        self._envs: list[RiskyLocomotion] = [make_risky_env(task, params=self.params)]
        space = self._envs[0].action_space
        self.obs_dim = int(self._envs[0].observation_space.shape[0])
        self.act_dim = int(space.shape[0])
        self._low, self._high = space.low, space.high
        self._n = 0
        self._obs = self._done = None

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n fresh episodes, each env (and its penalty draws) seeded from rng -> [n, S]."""
        if n < 1 or (self.n_max is not None and n > self.n_max):
            raise ValueError(f"VectorRiskyEnv.reset: n must be in [1, {self.n_max}], got {n}")
        while len(self._envs) < n:
            self._envs.append(make_risky_env(self.task, params=self.params))
        seeds = rng.integers(0, 2**63, size=(n, 2))  # (env reset, penalty draws) per episode
        obs = []
        for env, (env_seed, penalty_seed) in zip(self._envs[:n], seeds, strict=True):
            env.seed_penalty(int(penalty_seed))
            obs.append(env.reset(seed=int(env_seed))[0])
        self._n = n
        self._obs = np.asarray(obs, np.float64)  # [n, S]
        self._done = np.zeros(n, bool)
        return self._obs.copy()

    def step(self, actions):
        """[n, A] actions in [-1, 1] -> obs [n, S], reward [n], done [n], info of [n] arrays."""
        if self._done is None:
            raise RuntimeError("VectorRiskyEnv.step called before reset")
        n = self._n
        actions = np.clip(np.asarray(actions, np.float64).reshape(n, self.act_dim), -1.0, 1.0)
        actions = to_env_action(actions, self._low, self._high)
        reward = np.zeros(n)
        info = {k: np.zeros(n, bool) for k in ("risky", "penalized")}
        info.update({k: np.zeros(n) for k in ("x_velocity", "angle", "base_reward")})
        for i in np.flatnonzero(~self._done):
            obs, r, terminated, truncated, step_info = self._envs[i].step(actions[i])
            self._obs[i] = obs
            reward[i] = r
            self._done[i] = terminated or truncated
            for key in info:
                info[key][i] = step_info[key]
        info["velocity"] = info["x_velocity"].copy()
        info["abs_angle"] = np.abs(info["angle"])
        return self._obs.copy(), reward, self._done.copy(), info

    def close(self) -> None:
        for env in self._envs:
            env.close()
