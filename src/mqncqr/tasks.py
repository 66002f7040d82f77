"""Built-in tasks: a named dataset plus the environment its policies are evaluated on."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from pathlib import Path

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
    # (field, value) defaults for this task, where the config has the field; a third element
    # (field, value) keeps the default to configs that already hold that value
    config_overrides: tuple = ()
    run_overrides: tuple = ()  # (field, value) defaults of RunArgs for this task

    def configure(self, config, critic: str | None = None):
        """The algorithm config with this task's defaults for the fields it has; `critic`:
        the run's own choice of critic, set first, since a default may depend on it."""
        fields = {f.name for f in dataclasses.fields(config)}
        if critic is not None and "critic" in fields:
            config = dataclasses.replace(config, critic=critic)
        chosen = {}
        for name, value, *condition in self.config_overrides:
            if name in fields and all(getattr(config, k, None) == v for k, v in condition):
                chosen[name] = value
        return dataclasses.replace(config, **chosen)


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
    # O-RAAC on the project's critic body (`critic_body = "shared"`): with its authors' own
    # critic (product layer 16, head 32) its CVaR actor still took the risky path after 3000
    # updates here (tests/test_two_paths_baselines.py).
    config = (("hidden", 64), ("actor_hidden", 64), ("n_quantiles", 32),
              ("n_target_quantiles", 32), ("n_risk_quantiles", 32), ("batch_size", 256),
              ("penalty", "none"), ("num_penalty_actions", 2), ("grid_size", 4),
              ("min_z_weight", 1.0), ("lagrange_lr", 1e-2), ("actor_lr", 3e-4),
              ("critic_body", "shared"))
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
# * faster critic (lr 1e-3, target rate 0.02): the tail reaches the start state in time;
# * O-RAAC on the project's critic body (`critic_body = "shared"`), the one its PointMass
#   results (docs/results/compare_pointmass.md) were measured with;
# * the actor's learning rate held for 8000 updates, then cosine-decayed to 0 at the last:
#   with it constant, evaluations still swung at 12,000 updates (seed 0 ended at worst-0.1
#   -20.0 after -9.7 at 9000); decayed over the whole run, the policies settled early on
#   slower detours (worst-0.1 -11.4 to -14.2 over 5 seeds, against -9.6 to -11.4).
POINTMASS_CONFIG = (("hidden", 64), ("actor_hidden", 64), ("n_quantiles", 16),
                    ("n_target_quantiles", 16), ("n_risk_quantiles", 16), ("batch_size", 128),
                    ("penalty", "none"), ("backup_entropy", False), ("critic_lr", 1e-3),
                    ("target_update_rate", 0.02), ("actor_lr", 3e-4),
                    ("actor_lr_decay_start", 8000), ("actor_lr_decay_steps", 4000),
                    ("num_penalty_actions", 2), ("grid_size", 2), ("min_z_weight", 1.0),
                    ("lagrange_lr", 1e-2), ("critic_body", "shared"))

BUILTIN = ("pointmass", "two-paths", "two-paths-L")


# D4RL reference returns (random, expert) of eq. 22
D4RL_REFERENCE = {"Hopper-v5": (-20.272305, 3234.3), "HalfCheetah-v5": (-280.178953, 12135.0),
                  "Walker2d-v5": (1.629008, 4592.3)}
RISKY_TASKS = {"Hopper-v5": "hopper", "HalfCheetah-v5": "halfcheetah", "Walker2d-v5": "walker2d"}
STOCHASTIC = ("official", "paper", "none")


def _file_task(spec: str, env_id: str | None, stochastic: str | None,
               recorded: dict | None = None) -> Task:
    """A dataset file (`PATH` or `minari:ID`) and the environment its policies are evaluated on.

    The env and its risky wrapper come from the flags, else from the file's metadata
    (project files and relabelled files record both), else from a D4RL-style file name.
    `recorded`: the dataset's record in a run's config.json (its metadata, widths and size),
    read instead of the file: evaluating a run needs only its env, not the data.
    """
    from mqncqr.data.formats import load_dataset_file

    if recorded is None:
        dataset = load_dataset_file(spec)
        meta, widths, size = dataset.metadata, (dataset.obs_dim, dataset.act_dim), len(dataset)
    else:
        dataset, meta = None, recorded.get("metadata") or {}
        widths, size = (recorded["obs_dim"], recorded["act_dim"]), recorded["size"]
    origin = "--env" if env_id else f"{spec}: its metadata's env_id"  # who named the env
    env_id = env_id or meta.get("env_id")
    if env_id is None:
        raise ValueError(f"{spec}: cannot tell which environment the data comes from; "
                         "give --env ENV_ID (e.g. Hopper-v5)")
    relabel = meta.get("stochastic") or {}
    variant = stochastic or relabel.get("variant") or "none"
    if variant not in STOCHASTIC:
        where = "--stochastic" if stochastic else f"{spec}: its metadata's variant"
        raise ValueError(f"{where} {variant!r}: choose one of {STOCHASTIC}")
    if env_id not in RISKY_TASKS:
        raise ValueError(f"{origin} {env_id!r}: evaluation environments are "
                         f"{sorted(RISKY_TASKS)}" + ("" if origin == "--env" else
                                                     "; give --env to override it"))
    risky_task = relabel.get("task") or RISKY_TASKS[env_id]
    from mqncqr.envs.stochastic import ENV_IDS

    if ENV_IDS.get(risky_task) != env_id:  # found now, not after training, in the evaluation
        raise ValueError(f"{spec}: its metadata's stochastic.task {risky_task!r} is not a "
                         f"risky task of {env_id} (those of {env_id}: "
                         f"{sorted(t for t, e in ENV_IDS.items() if e == env_id)})")
    if variant != "none" and risky_task == "halfcheetah" and "expert" in Path(spec).name \
            and "medium" not in Path(spec).name:
        risky_task = "halfcheetah-expert"  # its own velocity threshold (Section V-B)
    from mqncqr.data.relabel import ACT_DIMS, OBS_DIMS

    dims = OBS_DIMS[RISKY_TASKS[env_id]], ACT_DIMS[RISKY_TASKS[env_id]]
    if widths != dims:
        raise ValueError(f"{spec}: observations of width {widths[0]} and actions of "
                         f"width {widths[1]} do not match {env_id} {dims}")

    def make_dataset(size, seed):
        del size, seed  # a file is what it is
        if dataset is None:
            raise ValueError(f"{spec}: this task was made from a run's record of the file, "
                             "for evaluation only; it has no data")
        return dataset

    def make_env():
        from mqncqr.envs.stochastic import VectorRiskyEnv, risky_params

        if variant == "none":  # the plain env; risky states are still counted, never charged
            params = dataclasses.replace(risky_params(risky_task, "official"), prob=0.0)
            return VectorRiskyEnv(risky_task, params=params)
        return VectorRiskyEnv(risky_task, variant)

    # 50 episodes per evaluation during training: the best checkpoint is chosen on a worst-0.1
    # that is a mean of 5 episodes, not the single worst of 10
    return Task(spec, make_dataset, make_env, 1000, size, reference=D4RL_REFERENCE.get(env_id),
                config_overrides=FILE_CONFIG, run_overrides=(("eval_episodes", 50),))


# An MQN critic on a dataset file takes the `location` penalty under a fixed weight: on
# stochastic hopper-medium it was the best MQN-CQR measured, where the released `cql` gap
# spread the quantiles and under the Lagrange rule the policies left the data
# (docs/stochastic_mujoco.md#the-conservative-penalty)
FILE_CONFIG = (("penalty", "location", ("critic", "mqn")),
               ("lagrange_threshold", -1.0, ("critic", "mqn")))


def is_builtin(name: str) -> bool:
    return name in ("pointmass", "two-paths") or re.fullmatch(r"two-paths-(\d+)", name) is not None


def get_task(name: str, env: str | None = None, stochastic: str | None = None,
             recorded: dict | None = None) -> Task:
    """Built-in task by name (`pointmass`, `two-paths`, `two-paths-L`), or a dataset file
    (`PATH`, `minari:ID`) evaluated on `env` with the risky wrapper `stochastic` (from a
    run's `recorded` dataset, without the file, where given)."""
    if not is_builtin(name) and (name.startswith("minari:") or Path(name).suffix in (
            ".hdf5", ".h5") or Path(name).exists() or recorded is not None):
        return _file_task(name, env, stochastic, recorded)
    if env is not None or stochastic is not None:
        raise ValueError(f"--env and --stochastic apply to dataset files, not to the built-in "
                         f"dataset {name!r}")
    if name == "pointmass":
        return _pointmass()
    if name == "two-paths":
        return _two_paths(0)
    match = re.fullmatch(r"two-paths-(\d+)", name)
    if match:
        length = int(match.group(1))
        canonical = "two-paths" if length == 0 else f"two-paths-{length}"
        if name != canonical:  # a run records the name it was given: one name per task
            raise ValueError(f"dataset {name!r}: write it {canonical!r}")
        return _two_paths(length)
    raise ValueError(f"unknown dataset {name!r}; built-in datasets: {', '.join(BUILTIN)} "
                     "(two-paths-L: L more steps before the payoff, L = 1, 2, ...), or a "
                     "dataset file")
