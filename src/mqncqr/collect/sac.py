"""Online SAC on a Gymnasium environment, resumable exactly
(docs/algorithm.md#making-d4rl-style-datasets).

The update is the project's own (`algos.cql.update` without its penalty: SAC), run on
minibatches drawn on the device from a replay buffer that also lives there. The host steps
the environment one episode at a time; after each episode it runs as many updates as the
episode had steps, in fused blocks of `update_block` (the remainder carries over), the
schedule of the original TD3 code. Every episode is reset with its own seed and every random
draw is keyed by the episode or block index, and checkpoints are taken only between
episodes, so a resumed run continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from mqncqr.algos import cql, get_algorithm
from mqncqr.data.dataset import Batch
from mqncqr.io import write_bytes_atomic, write_json_atomic
from mqncqr.networks import TanhGaussianActor, tanh_gaussian_sample
from mqncqr.train import _StopOnSigint, compiler_options
from mqncqr.validation import FieldError, check_fields


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Online SAC and its schedule (defaults: the usual MuJoCo SAC)."""

    env_id: str = "Hopper-v5"
    """Gymnasium environment id."""
    seed: int = 0
    """Seed of the networks, the episodes and the minibatches."""
    train_steps: int = 1_000_000
    """Environment steps of training."""
    start_steps: int = 10_000
    """Uniformly random actions for this many first steps (no updates before)."""
    update_block: int = 50
    """Updates fused into one compiled call."""
    hidden: int = 256
    """Q networks' hidden width (two layers) and the actor's."""
    lr: float = 3e-4
    """Adam learning rate of the actor, the critics and the temperature."""
    batch_size: int = 256
    """Minibatch size."""
    eval_every: int = 10_000
    """Environment steps between evaluations (deterministic policy); each one is a
    candidate `medium` policy."""
    eval_episodes: int = 5
    """Episodes per evaluation."""
    checkpoint_every: int = 10_000
    """Environment steps between checkpoints (taken at the next episode end)."""

    def validate(self) -> None:
        check_fields(self, counts=("train_steps", "update_block", "hidden", "batch_size",
                                   "eval_every", "eval_episodes", "checkpoint_every"),
                     positive=("lr",))
        if not 0 <= self.start_steps < self.train_steps:
            raise FieldError("start_steps", self.start_steps, "must lie in [0, train_steps)")

    @property
    def update_config(self) -> cql.CQLConfig:
        return cql.CQLConfig(hidden=self.hidden, q_layers=2, actor_hidden=self.hidden,
                             critic_lr=self.lr, actor_lr=self.lr, alpha_lr=self.lr,
                             batch_size=self.batch_size, cql_penalty=False,
                             diagnostics_batch=0, alpha=1.0)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _array_text(x: np.ndarray) -> str:
    return np.array2string(np.asarray(x), max_line_width=10**9, separator=", ", threshold=8)


def make_env(env_id: str):
    """The Gymnasium env, checked: a flat Box observation and a Box action in [-1, 1].

    Unknown ids and unsupported spaces raise ValueError with a one-line message (the CLI's
    error rule, docs/algorithm.md#the-run-directory-and-the-command-line).
    """
    import difflib

    import gymnasium as gym
    from gymnasium import error as gym_error

    # gymnasium's own warnings are shown only for an env that is made (one error line else)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            env = gym.make(env_id)
        except gym_error.DeprecatedEnv as err:
            raise ValueError(f"--env {env_id!r}: deprecated environment id "
                             f"({_one_line(err)})") from None
        except gym_error.UnregisteredEnv as err:
            close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
            hint = (f"; did you mean {', '.join(close)}?" if close else
                    "; e.g. Hopper-v5, HalfCheetah-v5, Walker2d-v5")
            raise ValueError(f"--env {env_id!r}: unknown environment id ({_one_line(err)})"
                             f"{hint}") from None
        except gym_error.Error as err:
            raise ValueError(f"--env {env_id!r}: cannot make this environment: "
                             f"{_one_line(err)}") from None
    for w in caught:  # the default filter shows each of them once
        warnings.warn(w.message, w.category, stacklevel=2)
    action_space, obs_space = env.action_space, env.observation_space
    if not isinstance(action_space, gym.spaces.Box):
        env.close()
        raise ValueError(f"--env {env_id}: only continuous (Box) action spaces are supported, "
                         f"but its action space is {_one_line(action_space)}")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        env.close()
        raise ValueError(f"--env {env_id}: only flat (1-D Box) observation spaces are "
                         f"supported, but its observation space is {_one_line(obs_space)}")
    low, high = action_space.low, action_space.high
    if not (np.allclose(low, -1) and np.allclose(high, 1)):
        env.close()
        raise ValueError(f"--env {env_id}: actions must lie in [-1, 1], got low "
                         f"{_array_text(low)}, high {_array_text(high)}")
    return env


def check_work_dir(work: str | Path, name: str = "--work") -> Path:
    """`work` must be a directory or creatable as one: no part of it may be a file.

    Raises ValueError naming `name` (the option) otherwise; checked before any training.
    """
    work = Path(work)
    for path in (work, *work.parents):
        if path.exists() or path.is_symlink():
            if not path.is_dir():
                what = "is" if path == work else f"lies under {path}, which is"
                raise ValueError(f"{name} {work} {what} not a directory; choose another "
                                 "path")
            break
    return work


def episode_seed(seed: int, episode: int) -> int:
    return (seed * 1_000_003 + episode) % 2**31


class ReplayBuffer:
    """Preallocated on the device; rows are written by a jitted in-place update.

    Every write is padded to `block` rows so that one compiled write serves episodes of any
    length (the padding lies beyond `size` and is overwritten by the next episode); the
    arrays hold `block` spare rows at the end for it.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, block: int = 1000):
        self.capacity, self.size, self.block = capacity, 0, block
        rows = capacity + block
        z = lambda *shape: jnp.zeros(shape, jnp.float32)  # noqa: E731
        self.data = Batch(z(rows, obs_dim), z(rows, act_dim), z(rows), z(rows, obs_dim),
                          z(rows))
        self.timeouts = np.zeros(capacity, np.float32)
        self._write = jax.jit(lambda data, rows, at: jax.tree.map(
            lambda d, r: jax.lax.dynamic_update_slice_in_dim(d, r, at, 0), data, rows),
            donate_argnums=0)

    def add(self, rows: Batch, timeouts: np.ndarray) -> None:
        n = len(timeouts)
        if self.size + n > self.capacity:
            raise ValueError(f"replay buffer full: {self.size} + {n} > {self.capacity}")
        for start in range(0, n, self.block):
            part = jax.tree.map(lambda x, s=start: np.asarray(x[s:s + self.block]), rows)
            m = len(part.rewards)
            padded = jax.tree.map(lambda x, m=m: np.concatenate(
                [x, np.zeros((self.block - m,) + x.shape[1:], x.dtype)]), part)
            self.data = self._write(self.data, padded, self.size + start)
        self.timeouts[self.size:self.size + n] = timeouts
        self.size += n

    def arrays(self, upto: int | None = None) -> dict:
        upto = self.size if upto is None else upto
        host = jax.device_get(self.data)
        return {"observations": host.obs[:upto], "actions": host.actions[:upto],
                "rewards": host.rewards[:upto], "next_observations": host.next_obs[:upto],
                "terminals": host.dones[:upto], "timeouts": self.timeouts[:upto].copy()}

    def restore(self, arrays: dict) -> None:
        n = len(arrays["rewards"])
        self.size = 0
        self.add(Batch(arrays["observations"], arrays["actions"], arrays["rewards"],
                       arrays["next_observations"], arrays["terminals"]), arrays["timeouts"])
        assert self.size == n


def _update_block(config, n: int, options: dict):
    def block(state, data, size, key):
        def body(state, k):
            index_key, update_key = jax.random.split(k)
            index = jax.random.randint(index_key, (config.batch_size,), 0, size)
            return cql.update(config, state, jax.tree.map(lambda x: x[index], data), update_key)

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, n))
        return state, jax.tree.map(jnp.mean, metrics)

    return jax.jit(block, compiler_options=options or None)  # the offline trainer's options


def policy_functions(act_dim: int, hidden: int):
    actor = TanhGaussianActor(act_dim, hidden)
    # the step's key is folded in inside the compiled call: one dispatch per env step
    sample = jax.jit(lambda p, obs, key, t: tanh_gaussian_sample(
        jax.random.fold_in(key, t), *actor.apply(p, obs))[0])
    greedy = jax.jit(lambda p, obs: jnp.tanh(actor.apply(p, obs)[0]))
    return actor, sample, greedy


def evaluate_policy(env_id: str, greedy, params, episodes: int, seed: int) -> float:
    """Mean undiscounted return of the deterministic policy."""
    env = make_env(env_id)
    total = 0.0
    for e in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed + 7919, e))
        done = False
        while not done:
            obs, reward, term, trunc, _ = env.step(np.asarray(greedy(params, obs)))
            total += float(reward)
            done = term or trunc
    return total / episodes


def _checkpoint(work: Path, state, loop: dict, buffer: ReplayBuffer) -> None:
    """Buffer first (npz, no pickle), then the state that points at its size."""
    arrays = buffer.arrays()
    import io

    raw = io.BytesIO()
    np.savez(raw, **arrays)
    write_bytes_atomic(work / "buffer.npz", raw.getvalue())
    payload = {"state": serialization.to_state_dict(state), "loop": loop}
    write_bytes_atomic(work / "state.msgpack", serialization.msgpack_serialize(payload))


def _restore(work: Path, template, buffer: ReplayBuffer):
    raw = serialization.msgpack_restore((work / "state.msgpack").read_bytes())
    state = serialization.from_state_dict(template, raw["state"])
    loop = raw["loop"]
    with np.load(work / "buffer.npz", allow_pickle=False) as npz:
        arrays = {k: npz[k][: loop["env_steps"]] for k in npz.files}
    buffer.restore(arrays)
    loop["evals"] = [list(e) for e in loop.get("evals", [])]
    return state, loop


def train_sac(config: SACConfig, work: str | Path, progress: bool = True, stop=None) -> dict:
    """Train (or resume, or just read) the SAC run in `work`; returns its record.

    The record: evals [(env_steps, mean return)], the policy files of each evaluation, and
    the final step. Ctrl-C (or `stop.requested`) stops at the next episode end with a
    checkpoint and raises KeyboardInterrupt.
    """
    config.validate()
    work = check_work_dir(work)
    (work / "policies").mkdir(parents=True, exist_ok=True)
    record_path = work / "sac.json"
    if record_path.is_file():
        saved = json.loads(record_path.read_text())
        if saved["config"] != dataclasses.asdict(config):
            raise ValueError(f"{work} holds a SAC run with another configuration; use another "
                             "work directory")
        if saved.get("finished"):
            return saved
    write_json_atomic(record_path, {"config": dataclasses.asdict(config), "finished": False})
    env = make_env(config.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    update_config = config.update_config
    key_init, key_act, key_update = jax.random.split(jax.random.PRNGKey(config.seed), 3)
    state = cql.init(update_config, obs_dim, act_dim, key_init)
    buffer = ReplayBuffer(config.train_steps, obs_dim, act_dim)
    loop = {"env_steps": 0, "episodes": 0, "blocks": 0, "owed": 0, "evals": [],
            "next_eval": config.eval_every, "next_checkpoint": config.checkpoint_every,
            "recent_return": None}
    if (work / "state.msgpack").is_file():
        state, loop = _restore(work, state, buffer)
    _, sample, greedy = policy_functions(act_dim, config.hidden)
    block = _update_block(update_config, config.update_block, compiler_options(
        get_algorithm("cql"), update_config, 1, obs_dim, act_dim))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.train_steps, initial=loop["env_steps"], unit="step",
                   desc=f"SAC {config.env_id}", dynamic_ncols=True)
    start, first = time.perf_counter(), loop["env_steps"]
    with _StopOnSigint() as sigint:
        stop = stop or sigint
        while loop["env_steps"] < config.train_steps:
            if stop.requested:
                _checkpoint(work, state, loop, buffer)
                raise KeyboardInterrupt(f"SAC stopped at step {loop['env_steps']}; rerun the "
                                        "same command to resume")
            episode = loop["episodes"]
            rng = np.random.default_rng(episode_seed(config.seed, episode))
            obs, _ = env.reset(seed=episode_seed(config.seed, episode))
            ep_key = jax.random.fold_in(key_act, episode)
            rows, timeouts, ep_return = [], [], 0.0
            for t in range(10**6):
                if loop["env_steps"] + t < config.start_steps:
                    action = rng.uniform(-1, 1, act_dim).astype(np.float32)
                else:
                    action = np.asarray(sample(state.actor_params, obs.astype(np.float32),
                                               ep_key, t))
                next_obs, reward, term, trunc, _ = env.step(action)
                rows.append((obs, action, reward, next_obs, float(term)))
                ep_return += float(reward)
                obs = next_obs
                last = loop["env_steps"] + t + 1 >= config.train_steps
                if term or trunc or last:
                    timeouts.extend([0.0] * (len(rows) - 1) + [float(not term)])
                    break
            n = len(rows)
            obs_b, act_b, rew_b, next_b, term_b = (np.asarray(x, np.float32) for x in zip(*rows,
                                                                                     strict=True))
            buffer.add(Batch(obs_b, act_b, rew_b, next_b, term_b), np.asarray(timeouts))
            loop["env_steps"] += n
            loop["episodes"] += 1
            loop["recent_return"] = ep_return
            if loop["env_steps"] > config.start_steps:
                loop["owed"] += min(n, loop["env_steps"] - config.start_steps)
                while loop["owed"] >= config.update_block:
                    state, _ = block(state, buffer.data, buffer.size,
                                     jax.random.fold_in(key_update, loop["blocks"]))
                    loop["blocks"] += 1
                    loop["owed"] -= config.update_block
            done = loop["env_steps"] >= config.train_steps
            if loop["env_steps"] >= loop["next_eval"] or done:
                score = evaluate_policy(config.env_id, greedy, state.actor_params,
                                        config.eval_episodes, config.seed)
                step = loop["env_steps"]
                write_bytes_atomic(work / "policies" / f"step{step}.msgpack",
                                   serialization.msgpack_serialize(
                                       serialization.to_state_dict(state.actor_params)))
                loop["evals"].append([step, score])
                loop["next_eval"] += config.eval_every * (
                    1 + (loop["env_steps"] - loop["next_eval"]) // config.eval_every)
            if loop["env_steps"] >= loop["next_checkpoint"] or done:
                _checkpoint(work, state, loop, buffer)
                loop["next_checkpoint"] += config.checkpoint_every * (
                    1 + (loop["env_steps"] - loop["next_checkpoint"]) // config.checkpoint_every)
            if bar is not None:
                bar.update(n)
                post = {"return": f"{ep_return:.0f}"}
                if loop["evals"]:
                    post["eval"] = f"{loop['evals'][-1][1]:.0f}"
                bar.set_postfix(post)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - start
    record = {"config": dataclasses.asdict(config), "finished": True,
              "evals": loop["evals"], "env_steps": loop["env_steps"],
              "updates": loop["blocks"] * config.update_block,
              "seconds_this_session": seconds,
              "env_steps_per_s_this_session": (loop["env_steps"] - first) / max(seconds, 1e-9)}
    write_json_atomic(record_path, record)
    return record


def load_policy(work: str | Path, step: int, act_dim: int, obs_dim: int, hidden: int):
    """Actor parameters saved at an evaluation step."""
    actor = TanhGaussianActor(act_dim, hidden)
    template = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, obs_dim)))
    raw = serialization.msgpack_restore((Path(work) / "policies" / f"step{step}.msgpack")
                                        .read_bytes())
    return serialization.from_state_dict(template, raw)
