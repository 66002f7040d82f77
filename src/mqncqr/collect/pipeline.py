"""The D4RL recipe on Gymnasium v5: one SAC run, then rollouts per level
(docs/algorithm.md#making-d4rl-style-datasets).

* `expert`: the best evaluated SAC checkpoint (the final one unless training degraded near its
  end); `medium`: the evaluated checkpoint before it whose return is closest to one third of
  the expert's; `random`: a randomly initialised policy;
  `medium-replay`: SAC's replay buffer up to the medium checkpoint; `medium-expert`: medium
  followed by expert. Policies act stochastically while collecting, as D4RL's did.
* Episodes last at most the env's time limit; a step cut by it is a timeout, not a terminal,
  and so is the last step of a level's data when `size` is reached mid-episode.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from mqncqr.collect.sac import (
    SACConfig,
    check_work_dir,
    episode_seed,
    load_policy,
    make_env,
    policy_functions,
    train_sac,
)
from mqncqr.data.formats import episode_returns, save_hdf5
from mqncqr.tasks import D4RL_REFERENCE

LEVELS = ("random", "medium", "medium-replay", "expert", "medium-expert")


def rollouts(env_id: str, sample, params, size: int, seed: int, progress: bool = True) -> dict:
    """`size` transitions of the stochastic policy (D4RL keys plus next_observations)."""
    env = make_env(env_id)
    keys = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
    out = {k: [] for k in keys}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=size, unit="step", desc=f"rollouts {env_id}", dynamic_ncols=True)
    key, episode, count = jax.random.PRNGKey(seed), 0, 0
    while count < size:
        obs, _ = env.reset(seed=episode_seed(seed + 104_729, episode))
        ep_key = jax.random.fold_in(key, episode)
        for t in range(10**6):
            action = np.asarray(sample(params, obs.astype(np.float32), ep_key, t))
            next_obs, reward, term, trunc, _ = env.step(action)
            count += 1
            full = count >= size
            for k, v in zip(keys, (obs, action, reward, next_obs, float(term),
                                   float((trunc or full) and not term)), strict=True):
                out[k].append(v)
            obs = next_obs
            if term or trunc or full:
                break
        if bar is not None:
            bar.update(t + 1)
        episode += 1
    if bar is not None:
        bar.close()
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def _concat(a: dict, b: dict) -> dict:
    return {k: np.concatenate([a[k], b[k]]) for k in a}


def choose_levels(evals: list) -> dict:
    """The SAC checkpoints behind `expert` and `medium`, from [(step, mean return)].

    `expert`: the best evaluated checkpoint (the final one unless training degraded near its
    end, as SAC on Hopper can); `medium`: among the evaluations before it, the one closest to
    a third of the expert's return.
    """
    best = max(range(len(evals)), key=lambda i: (evals[i][1], -i))  # the first of equals
    expert_step, expert_score = evals[best]
    target = expert_score / 3.0
    candidates = evals[:best] or evals[:1]
    medium_step, medium_score = min(candidates, key=lambda e: abs(e[1] - target))
    return {"expert_step": int(expert_step), "expert_eval_return": float(expert_score),
            "medium_step": int(medium_step), "medium_eval_return": float(medium_score),
            "medium_target": float(target)}


def collect(env_id: str, level: str, size: int, out: str | Path, config: SACConfig,
            work: str | Path | None = None, progress: bool = True) -> dict:
    """Make one level's dataset file at `out` (never overwritten); returns its metadata."""
    if level not in LEVELS:
        raise ValueError(f"--level {level!r}: choose one of {LEVELS}")
    if size < 1:
        raise ValueError(f"--size must be positive, got {size}")
    out = Path(out)
    if out.exists():
        raise ValueError(f"{out} exists; choose another --out (nothing is overwritten)")
    check_work_dir(out, "--out")  # its folder must be (or become) a directory
    config = dataclasses.replace(config, env_id=env_id)
    if work:
        work = check_work_dir(work, "--work")
    else:
        work = out.parent / f".sac-{env_id}-seed{config.seed}-steps{config.train_steps}"
        if level != "random":  # only the SAC levels use it
            check_work_dir(work, "the SAC work directory (default of --work)")
    env = make_env(env_id)  # unknown ids, discrete actions: ValueError before any training
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor, sample, _ = policy_functions(act_dim, config.hidden)
    meta = {"env_id": env_id, "level": level, "size": size, "seed": config.seed,
            "made_by": "mqncqr collect", "sac": dataclasses.asdict(config),
            "reference": dict(zip(("random", "expert"), D4RL_REFERENCE.get(env_id, (None,
                                                                                    None)),
                                  strict=True))}
    if level == "random":
        params = actor.init(jax.random.PRNGKey(config.seed + 1), np.zeros((1, obs_dim)))
        arrays = rollouts(env_id, sample, params, size, config.seed, progress)
    else:
        record = train_sac(config, work, progress)
        evals = record["evals"]
        levels = choose_levels(evals)
        medium_step = levels["medium_step"]
        meta.update(sac_work=str(work), sac_evals=evals, **levels)
        policy = {name: load_policy(work, levels[f"{name}_step"], act_dim, obs_dim,
                                    config.hidden) for name in ("medium", "expert")}
        if level == "medium-replay":
            from mqncqr.algos import cql
            from mqncqr.collect.sac import ReplayBuffer, _restore

            template = cql.init(config.update_config, obs_dim, act_dim, jax.random.PRNGKey(0))
            buffer = ReplayBuffer(config.train_steps, obs_dim, act_dim)
            _restore(work, template, buffer)
            arrays = buffer.arrays(upto=medium_step)
            arrays["timeouts"][-1] = max(arrays["timeouts"][-1], 1.0 - arrays["terminals"][-1])
        elif level == "medium-expert":
            half = size // 2
            arrays = _concat(rollouts(env_id, sample, policy["medium"], half, config.seed,
                                      progress),
                             rollouts(env_id, sample, policy["expert"], size - half,
                                      config.seed + 1, progress))
        else:
            arrays = rollouts(env_id, sample, policy[level], size, config.seed, progress)
    returns = episode_returns(arrays)
    meta.update(rows=int(len(arrays["rewards"])), episode_returns=returns.tolist(),
                mean_return=float(returns.mean()) if len(returns) else None)
    save_hdf5(out, arrays, meta)
    return meta
