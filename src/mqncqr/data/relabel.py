"""Offline relabelling of a D4RL-style dataset with the paper's risky event
(Section V-B, docs/algorithm.md#stochastic-mujoco).

Consistent with the live wrapper `mqncqr.envs.stochastic.RiskyLocomotion`:

* hopper / walker2d: the event is read from the *next* observation. With v5's default
  `exclude_current_positions_from_observation`, obs = qpos[1:] ++ clip(qvel, -10, 10), so
  z = obs[0] and the pitch qpos[2] = obs[1]; "healthy" is Gymnasium v5's `is_healthy`
  evaluated on that observation (see `healthy_from_obs`). The next observation is
  `next_observations` when present, else the next row of the same episode (an episode ends
  at a terminal or timeout row); rows without a known next observation are not risky and
  keep their reward. `pitch="current"` is the released code's and O-RAAC's rule instead:
  the pitch of the row's own observation, with no health check (every row is known).
* halfcheetah: every transition is re-simulated from its observation with HalfCheetah-v5
  (`set_state(qpos=[0, obs[:8]], qvel=obs[8:17])`, then `step(action)`), which gives the
  finite-difference x-velocity and the forward reward exactly (the dynamics do not depend
  on the x position). Actions convention: dataset actions are in [-1, 1] (as D4RL's and this
  project's) and are mapped to the env's box, which for HalfCheetah is [-1, 1] (identity).
  The penalty applies to the file's own reward (`halfcheetah_reward="file"`), or, as the
  release writes every row, to the re-simulated reward (`"resimulated"`).

Penalty draws: one uniform per row, in row order, from `np.random.default_rng(seed)`; the
penalty fires on a risky row whose draw is < prob. The input is never modified.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from mqncqr.data.dataset import DatasetError, check_action_box, check_finite
from mqncqr.envs.stochastic import (
    ENV_IDS,
    TASKS,
    VARIANTS,
    RiskyParams,
    angle_risky,
    check_params,
    penalize,
    risky_params,
    to_env_action,
    velocity_risky,
)

OBS_DIMS = {"halfcheetah": 17, "halfcheetah-expert": 17, "hopper": 11, "walker2d": 17}
ACT_DIMS = {"halfcheetah": 6, "halfcheetah-expert": 6, "hopper": 3, "walker2d": 6}
REQUIRED = ("observations", "actions", "rewards", "terminals", "timeouts")
# the choices of `relabel` (and `mqncqr relabel --pitch / --halfcheetah-reward`); first: default
PITCH_RULES = ("next", "current")  # hopper / walker2d: whose pitch is read (module docstring)
HALFCHEETAH_REWARDS = ("file", "resimulated")  # halfcheetah: the reward the penalty applies to

# Gymnasium v5's default health rules (hopper_v5.py / walker2d_v5.py); all bounds are strict.
HEALTH = {
    "hopper": dict(z=(0.7, float("inf")), angle=(-0.2, 0.2), state=(-100.0, 100.0)),
    "walker2d": dict(z=(0.8, 2.0), angle=(-1.0, 1.0), state=None),
}


@dataclasses.dataclass(frozen=True)
class RelabelResult:
    """The relabelled dataset (same keys and rows; new `rewards`), the [T] bool `risky` and
    `penalized` flags, and a JSON-ready metadata record (task, variant, parameters, seed,
    counts)."""

    data: dict
    risky: np.ndarray
    penalized: np.ndarray
    metadata: dict


def _inside(value: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    low, high = bounds
    return (low < value) & (value < high)


def healthy_from_obs(task: str, obs) -> np.ndarray:
    """[T, S] v5 observations -> [T] bool, Gymnasium v5's `is_healthy` of that state.

    hopper: z and pitch in range and every entry of state_vector()[2:] = qpos[2:] ++ qvel in
    (-100, 100). The observation holds qvel clipped to +-10, so a velocity beyond +-100 (a
    simulation blow-up) cannot be seen; everything else is exact.
    """
    rules = HEALTH[task]
    obs = np.asarray(obs)
    healthy = _inside(obs[:, 0], rules["z"]) & _inside(obs[:, 1], rules["angle"])
    if rules["state"] is not None:
        healthy &= _inside(obs[:, 1:], rules["state"]).all(axis=1)
    return healthy


def next_observations(data: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """-> ([T, S] next observations, [T] bool known). From `next_observations` when present,
    else the following row unless this row ends its episode (terminal or timeout)."""
    obs = np.asarray(data["observations"])
    if "next_observations" in data:
        return np.asarray(data["next_observations"]), np.ones(len(obs), bool)
    ends = (np.asarray(data["terminals"]) != 0) | (np.asarray(data["timeouts"]) != 0)
    known = np.zeros(len(obs), bool)
    known[:-1] = ~ends[:-1]
    following = np.concatenate([obs[1:], obs[-1:]])  # [T, S]; the last row is never known
    return following, known


def replay_halfcheetah(observations, actions) -> dict[str, np.ndarray]:
    """Re-simulate each (obs, action) with HalfCheetah-v5 -> [T] arrays `x_velocity`,
    `reward_forward` and `reward` (the env's reward). Actions in [-1, 1]."""
    import gymnasium as gym  # only needed here and by the envs module

    env = gym.make(ENV_IDS["halfcheetah"]).unwrapped  # bare env: no TimeLimit/checker
    env.reset(seed=0)
    obs = np.asarray(observations, np.float64)
    acts = to_env_action(actions, env.action_space.low, env.action_space.high)
    out = {k: np.zeros(len(obs)) for k in ("x_velocity", "reward_forward", "reward")}
    for i in range(len(obs)):
        env.set_state(np.concatenate([[0.0], obs[i, :8]]), obs[i, 8:17])
        _, reward, _, _, info = env.step(acts[i])
        out["x_velocity"][i] = info["x_velocity"]
        out["reward_forward"][i] = info["reward_forward"]
        out["reward"][i] = reward
    env.close()
    return out


def _resolve(task: str, variant: str, params: RiskyParams | None,
             source: str) -> tuple[RiskyParams, str]:
    """-> (the parameters, the variant name to record: 'custom' for non-preset params)."""
    if task not in TASKS:
        raise DatasetError(f"{source}: unknown task {task!r}; choose one of {TASKS}")
    try:
        preset = risky_params(task, variant) if params is None or variant in VARIANTS else None
        params = preset if params is None else params
        check_params(task, params)
    except ValueError as err:
        raise DatasetError(f"{source}: {err}") from None
    return params, variant if params == preset else "custom"


def validate(data: Mapping, task: str, source: str = "<memory>") -> int:
    """Required keys, ranks, equal lengths, widths for the task, finite numbers -> rows T."""
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise DatasetError(f"{source}: missing key '{missing[0]}' (required: {REQUIRED})")
    widths = {"observations": OBS_DIMS[task], "next_observations": OBS_DIMS[task],
              "actions": ACT_DIMS[task]}
    n = None
    for key in (*REQUIRED, "next_observations"):  # 'observations' first: it sets n
        if key not in data:
            continue
        value = np.asarray(data[key])
        rank = 2 if key in widths else 1
        if value.ndim != rank:
            raise DatasetError(f"{source}: '{key}' must have rank {rank}, got shape "
                               f"{value.shape}")
        n = len(value) if n is None else n
        if n == 0:
            raise DatasetError(f"{source}: 'observations' is empty")
        if len(value) != n:
            raise DatasetError(f"{source}: '{key}' has {len(value)} rows, expected {n} like "
                               "'observations'")
        if rank == 2 and value.shape[1] != widths[key]:
            raise DatasetError(f"{source}: '{key}' has width {value.shape[1]}, expected "
                               f"{widths[key]} for {task}")
        if value.dtype.kind not in "biuf":
            raise DatasetError(f"{source}: '{key}' must be numeric, got dtype {value.dtype}")
        check_finite(value, key, source)
    check_action_box(data["actions"], source)
    return n


def risky_events(data: Mapping, task: str, params: RiskyParams,
                 pitch: str = "next") -> dict[str, np.ndarray]:
    """-> [T] arrays: `risky` (bool), `forward` (the forward reward the penalty removes, or
    zeros), `known` (bool, the row's outcome could be evaluated) for validated data; and
    `replayed_reward` for halfcheetah. `pitch`: one of PITCH_RULES (angle events)."""
    n = len(data["rewards"])
    if params.kind == "velocity":
        sim = replay_halfcheetah(data["observations"], data["actions"])
        return {"risky": velocity_risky(sim["x_velocity"], params.threshold),
                "forward": sim["reward_forward"], "known": np.ones(n, bool),
                "replayed_reward": sim["reward"]}
    if pitch == "current":  # the release's and O-RAAC's rule: this row's pitch, no health check
        angle = np.asarray(data["observations"], np.float64)[:, 1]
        return {"risky": angle_risky(angle, params.threshold), "forward": np.zeros(n),
                "known": np.ones(n, bool)}
    nxt, known = next_observations(data)
    nxt = np.asarray(nxt, np.float64)
    risky = known & angle_risky(nxt[:, 1], params.threshold) & healthy_from_obs(task, nxt)
    return {"risky": risky, "forward": np.zeros(n), "known": known}


RELABEL_KEYS = ("stochastic", "relabelled_from")  # what `mqncqr relabel` adds to the metadata


def check_not_relabelled(metadata: Mapping, source: str) -> None:
    """DatasetError when `metadata` (a file's project metadata) records a relabelling: a
    second relabel would stack its penalties on the first one's and replace its record."""
    if not any(metadata.get(k) for k in RELABEL_KEYS):
        return
    record = metadata.get("stochastic")
    record = record if isinstance(record, Mapping) else {}
    what = ", ".join(f"{k} {record[k]}" for k in ("task", "variant", "seed") if k in record)
    origin = metadata.get("relabelled_from")
    raise DatasetError(f"{source}: already relabelled ({what or 'stochastic rewards'}"
                       f"{f', from {origin}' if origin else ''}); relabelling it again would "
                       "stack the penalties, so relabel the original file instead")


def _choice(name: str, value: str | None, choices: tuple[str, ...], applies: bool,
            task: str, source: str) -> str:
    """`value` checked against `choices` (None: the default, choices[0]); a value other than
    the default for a task it does not apply to is refused rather than ignored."""
    if value is None:
        return choices[0]
    if value not in choices:
        raise DatasetError(f"{source}: {name} {value!r}: choose one of {choices}")
    if not applies and value != choices[0]:
        raise DatasetError(f"{source}: {name} {value!r} does not apply to task {task!r}")
    return value


def relabel(data: Mapping, task: str, variant: str = "official", seed: int = 0,
            params: RiskyParams | None = None, source: str = "<memory>",
            metadata: Mapping | None = None, pitch: str | None = None,
            halfcheetah_reward: str | None = None) -> RelabelResult:
    """Relabel `rewards` with the risky event of (task, variant), or of `params` when given.

    `pitch` (hopper, walker2d; PITCH_RULES, default "next") and `halfcheetah_reward`
    (halfcheetah; HALFCHEETAH_REWARDS, default "file") select the rules of the module
    docstring; the metadata records the one that applies.

    Returns a new dict with every input key (arrays copied; only `rewards` differ, same
    dtype), the risky/penalized flags, and metadata. Raises DatasetError on bad input, and
    when `metadata` (the input file's project metadata) records a relabelling already.
    """
    check_not_relabelled(metadata or {}, source)
    params, label = _resolve(task, variant, params, source)
    angle = params.kind == "angle"
    pitch = _choice("pitch", pitch, PITCH_RULES, angle, task, source)
    halfcheetah_reward = _choice("halfcheetah_reward", halfcheetah_reward,
                                 HALFCHEETAH_REWARDS, not angle, task, source)
    n = validate(data, task, source)
    events = risky_events(data, task, params, pitch)
    draws = np.random.default_rng(seed).random(n)  # one per row, in row order
    penalized = events["risky"] & (draws < params.prob)
    rewards = np.asarray(data["rewards"])
    base = events["replayed_reward"] if halfcheetah_reward == "resimulated" else rewards
    new_rewards = penalize(base, penalized, events["forward"], params)
    out = {k: np.array(v, copy=True) for k, v in data.items()}
    out["rewards"] = new_rewards.astype(rewards.dtype if rewards.dtype.kind == "f"
                                        else np.float64)
    metadata = dict(task=task, variant=label, env_id=ENV_IDS[task],
                    **dataclasses.asdict(params), seed=int(seed),
                    rows=int(n), risky_rows=int(events["risky"].sum()),
                    penalized_rows=int(penalized.sum()),
                    unknown_next_rows=int((~events["known"]).sum()),
                    action_convention="dataset actions in [-1, 1], mapped to the env box",
                    **({"pitch": pitch} if angle else {"halfcheetah_reward": halfcheetah_reward}))
    if "replayed_reward" in events:
        # how well the re-simulation matches the file (large for data from another simulator)
        gap = np.abs(events["replayed_reward"] - np.asarray(rewards, np.float64))
        metadata["replay_reward_max_abs_error"] = float(gap.max())
    return RelabelResult(out, events["risky"], penalized, metadata)
