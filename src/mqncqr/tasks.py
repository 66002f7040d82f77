"""Built-in tasks: a named dataset plus the environment its policies are evaluated on."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable

from mqncqr.data.dataset import TransitionDataset, from_transitions
from mqncqr.envs import pointmass, two_paths


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    make_dataset: Callable[[int, int], TransitionDataset]  # (size, seed) -> dataset
    make_env: Callable[[], object]  # -> vectorised env with reset(n, rng) / step(actions)
    max_steps: int
    default_size: int
    reference: tuple | None = None  # (random, expert) returns for normalized scores
    config_overrides: tuple = ()  # (field, value) defaults for this task, where the config has it
    run_overrides: tuple = ()  # (field, value) defaults of RunArgs for this task

    def configure(self, config):
        """The algorithm config with this task's defaults for the fields it has."""
        fields = {f.name for f in dataclasses.fields(config)}
        return dataclasses.replace(config, **{k: v for k, v in self.config_overrides
                                              if k in fields})


def _two_paths(length: int) -> Task:
    name = "two-paths" if length == 0 else f"two-paths-{length}"

    def make_dataset(size: int, seed: int) -> TransitionDataset:
        data = two_paths.make_dataset(size, seed, length)
        meta = dict(task=name, length=length, seed=seed, size=size, generator="two_paths")
        return from_transitions(data, source=f"built-in:{name}", metadata=meta)

    # A small, fast configuration. Every action is in the data, so there is nothing for a
    # conservative penalty to correct, and measured on this task the `cql` penalty (even at
    # w = 1 with a quickly decaying Lagrange multiplier) collapses the learned lower tail
    # (Z_low -12 -> -4.4 in 3000 updates), so the task's default is no penalty.
    # A `width` MQN is read at the resolution it was trained at (N = N' = K): at the step of
    # the risky path, reading the actor's risk with K = 16 instead of 32 moved the risky
    # path's mean from -4.7 to -5.1 and made the neutral policy choose the safe path.
    config = (("hidden", 64), ("actor_hidden", 64), ("n_quantiles", 32),
              ("n_target_quantiles", 32), ("n_risk_quantiles", 32), ("batch_size", 256),
              ("penalty", "none"), ("num_penalty_actions", 2), ("grid_size", 4),
              ("min_z_weight", 1.0), ("lagrange_lr", 1e-2), ("actor_lr", 3e-4))
    run = (("steps", 3000), ("eval_every", 1000), ("eval_episodes", 100),
           ("final_episodes", 1000))
    return Task(name, make_dataset, lambda: two_paths.TwoPaths(length), length + 1, 10_000,
                config_overrides=config, run_overrides=run)


def _pointmass() -> Task:
    def make_dataset(size: int, seed: int) -> TransitionDataset:
        env = pointmass.PointMass()
        data = pointmass.make_dataset(size, seed, env)
        meta = dict(task="pointmass", seed=seed, size=size, generator="pointmass",
                    env=dataclasses.asdict(env), hits=int(data["hits"].sum()),
                    route_rows={r: int((data["routes"] == i).sum())
                                for i, r in enumerate(pointmass.ROUTES)})
        return from_transitions(data, source="built-in:pointmass", metadata=meta)

    config = POINTMASS_CONFIG
    run = (("steps", 12_000), ("eval_every", 1000), ("eval_episodes", 50),
           ("final_episodes", 100), ("checkpoint_every", 1000))
    return Task("pointmass", make_dataset, pointmass.PointMass, 100, 20_000,
                config_overrides=config, run_overrides=run)


# Light enough for the 5-minute default on a 2-core CPU; each choice was measured
# (docs/pointmass.md, docs/results/pointmass_exploration/):
# * penalty none: the data covers every action, and every active `cql` penalty tried
#   distorted the learned tail (w = 1 with Lagrange: critic CVaR_0.1 -65 vs Monte Carlo -17;
#   a quickly decaying multiplier erased it for good; w = 0.01 fixed: -33 vs -17);
# * backup_entropy off: the soft bonus made lingering by the goal worth more than reaching
#   it (the critic read Z > 0 in the corner although every reward is <= -0.1);
# * faster critic (lr 1e-3, target rate 0.02): the tail reaches the start state in time.
POINTMASS_CONFIG = (("hidden", 64), ("actor_hidden", 64), ("n_quantiles", 16),
                    ("n_target_quantiles", 16), ("n_risk_quantiles", 16), ("batch_size", 128),
                    ("penalty", "none"), ("backup_entropy", False), ("critic_lr", 1e-3),
                    ("target_update_rate", 0.02), ("actor_lr", 3e-4),
                    ("num_penalty_actions", 2), ("grid_size", 2), ("min_z_weight", 1.0),
                    ("lagrange_lr", 1e-2))

BUILTIN = ("pointmass", "two-paths", "two-paths-L")


def get_task(name: str) -> Task:
    """Built-in task by name: `pointmass`, `two-paths`, `two-paths-L` (L >= 1 extra steps)."""
    if name == "pointmass":
        return _pointmass()
    if name == "two-paths":
        return _two_paths(0)
    match = re.fullmatch(r"two-paths-(\d+)", name)
    if match:
        return _two_paths(int(match.group(1)))
    raise ValueError(f"unknown dataset {name!r}; built-in datasets: {', '.join(BUILTIN)}")
