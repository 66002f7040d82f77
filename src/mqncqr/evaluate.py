"""Evaluation of a policy on a (risky) environment
(docs/algorithm.md#evaluation-metrics-and-diagnostics)."""

from __future__ import annotations

import numpy as np

EVAL_KEYS = ("mean_return", "std_return", "worst_0.1_return", "normalized_mean",
             "normalized_worst_0.1", "violation_ratio", "mean_velocity", "mean_abs_angle",
             "episodes")


def worst_fraction_mean(returns, fraction: float = 0.1) -> float:
    """Mean of the worst `fraction` of episode returns (at least one episode)."""
    returns = np.sort(np.asarray(returns, np.float64))
    k = max(1, int(np.ceil(fraction * len(returns))))
    return float(returns[:k].mean())


def normalize(value: float, reference: tuple | None):
    """100 (R - R_random) / (R_expert - R_random), or None without references."""
    if reference is None:
        return None
    low, high = reference
    return float(100.0 * (value - low) / (high - low))


def run_episodes(env, policy, episodes: int, seed: int, max_steps: int, gamma: float = 1.0):
    """Run `episodes` copies of a vectorised env in lockstep with a deterministic policy.

    policy: numpy obs [n, S] -> numpy action [n, A]. Returns per-episode returns (discounted
    by `gamma`, 1: the plain sum), risky-step counts and lengths, plus per-episode means of
    any numeric `info` fields listed in env.info_means (e.g. velocity or |angle|).
    """
    rng = np.random.default_rng(seed)
    obs = env.reset(episodes, rng)
    alive = np.ones(episodes, bool)
    returns = np.zeros(episodes)
    risky = np.zeros(episodes)
    lengths = np.zeros(episodes)
    sums = {k: np.zeros(episodes) for k in getattr(env, "info_means", ())}
    for t in range(max_steps):
        obs, reward, done, info = env.step(policy(obs))
        returns += np.where(alive, reward, 0.0) * gamma**t
        risky += np.where(alive, info.get("risky", np.zeros(episodes, bool)), 0)
        for k in sums:
            sums[k] += np.where(alive, info[k], 0.0)
        lengths += alive
        alive &= ~np.asarray(done, bool)
        if not alive.any():
            break
    return returns, risky, lengths, {k: v / np.maximum(lengths, 1) for k, v in sums.items()}


def evaluate(env, policy, episodes: int = 100, seed: int = 0, max_steps: int = 1000,
             reference: tuple | None = None, with_returns: bool = False) -> dict:
    """The EVAL_KEYS; normalized scores (eq. 22) only where `reference` = (random, expert) is known.
    With `with_returns`, also the per-episode returns under `returns`."""
    returns, risky, lengths, means = run_episodes(env, policy, episodes, seed, max_steps)
    mean, worst = float(returns.mean()), worst_fraction_mean(returns, 0.1)
    result = {
        "mean_return": mean,
        "std_return": float(returns.std()),
        "worst_0.1_return": worst,
        "normalized_mean": normalize(mean, reference),
        "normalized_worst_0.1": normalize(worst, reference),
        "violation_ratio": float(risky.sum() / max(lengths.sum(), 1)),
        "mean_velocity": float(means["velocity"].mean()) if "velocity" in means else None,
        "mean_abs_angle": float(means["abs_angle"].mean()) if "abs_angle" in means else None,
        "episodes": int(episodes),
    }
    if with_returns:
        result["returns"] = returns.tolist()
    return result
