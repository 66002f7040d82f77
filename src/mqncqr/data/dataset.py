"""The in-memory transition dataset shared by every trainer, and its validation."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import numpy as np


class Batch(NamedTuple):
    """A minibatch (or the whole dataset on the device) in the order every update expects."""

    obs: jax.Array  # [B, S]
    actions: jax.Array  # [B, A] in [-1, 1]
    rewards: jax.Array  # [B]
    next_obs: jax.Array  # [B, S]
    dones: jax.Array  # [B] 1.0 where the episode terminated (not on timeouts)


class DatasetError(ValueError):
    """A dataset that cannot be used; the message names the source, the key and the problem."""


def check_real(value: np.ndarray, key: str, source: str) -> None:
    """DatasetError unless `value` holds real numbers (bool, int or float; not complex, not
    strings or objects): a cast to float32 would drop an imaginary part silently."""
    if value.dtype.kind not in "biuf":
        raise DatasetError(f"{source}: '{key}' must hold real numbers, got dtype "
                           f"{value.dtype}")


def check_finite(value: np.ndarray, key: str, source: str) -> None:
    """DatasetError naming the rows of `value` [T, ...] that hold NaN or inf, or values that
    are finite but overflow float32 (|x| > 3.4e38), the precision every trainer uses."""
    check_real(value, key, source)
    if value.size == 0:
        return
    flat = value.reshape(len(value), -1)
    bad = ~np.isfinite(flat.astype(np.float64)).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise DatasetError(f"{source}: '{key}' has NaN or inf in {len(rows)} rows "
                           f"(first: {rows[:5].tolist()})")
    if value.dtype.kind != "f" or value.dtype.itemsize <= 4:
        return  # float32 and narrower, bools and ints (|int64| < 1e19) all fit in float32
    big = (np.abs(flat) > np.finfo(np.float32).max).any(axis=1)
    if big.any():
        rows = np.flatnonzero(big)
        raise DatasetError(f"{source}: '{key}' has values beyond the float32 range (|x| > "
                           f"{np.finfo(np.float32).max:.3g}; largest "
                           f"{np.abs(flat.astype(np.float64)).max():.3g}) in {len(rows)} rows "
                           f"(first: {rows[:5].tolist()}); they become inf in training")


def check_action_box(actions: np.ndarray, source: str) -> None:
    """DatasetError naming the rows of `actions` [T, A] outside [-1, 1]."""
    actions = np.asarray(actions, np.float64)
    outside = (np.abs(actions) > 1.0 + 1e-6).any(axis=1)
    if outside.any():
        rows = np.flatnonzero(outside)
        raise DatasetError(f"{source}: 'actions' lie outside the action box [-1, 1] in "
                           f"{len(rows)} rows (first: {rows[:5].tolist()}; largest "
                           f"|a| {np.abs(actions).max():.3g})")


@dataclasses.dataclass
class TransitionDataset:
    """(s, a, r, s', done) rows as float32 numpy arrays; actions scaled to [-1, 1]."""

    observations: np.ndarray  # [T, S]
    actions: np.ndarray  # [T, A]
    rewards: np.ndarray  # [T]
    next_observations: np.ndarray  # [T, S]
    dones: np.ndarray  # [T] 1.0 on terminal transitions (timeouts are not terminals)
    source: str = "<memory>"
    metadata: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.validate()

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    def validate(self) -> None:
        """Ranks, equal lengths, finite values, actions inside [-1, 1], done flags in {0, 1}."""
        ranks = dict(observations=2, actions=2, rewards=1, next_observations=2, dones=1)
        n = None
        for key, rank in ranks.items():
            value = np.asarray(getattr(self, key))
            if value.ndim != rank:
                raise DatasetError(f"{self.source}: '{key}' must have rank {rank}, "
                                   f"got shape {value.shape}")
            if n is None:
                n = len(value)
            elif len(value) != n:
                raise DatasetError(f"{self.source}: '{key}' has {len(value)} rows, "
                                   f"expected {n} like 'observations'")
            check_finite(value, key, self.source)
            setattr(self, key, value.astype(np.float32, copy=False))
        if n == 0:
            raise DatasetError(f"{self.source}: the dataset is empty")
        if self.next_observations.shape[1] != self.observations.shape[1]:
            raise DatasetError(f"{self.source}: 'next_observations' has width "
                               f"{self.next_observations.shape[1]}, 'observations' "
                               f"{self.observations.shape[1]}")
        check_action_box(self.actions, self.source)
        if not np.isin(self.dones, (0.0, 1.0)).all():
            raise DatasetError(f"{self.source}: 'dones' must be 0 or 1")

    def as_batch(self) -> Batch:
        """The whole dataset as one Batch of numpy arrays (move it to the device once)."""
        return Batch(self.observations, self.actions, self.rewards, self.next_observations,
                     self.dones)


def from_transitions(data: dict, source: str, metadata: dict | None = None) -> TransitionDataset:
    """Build from a dict with next_observations and terminals (D4RL keys, already paired)."""
    missing = [k for k in ("observations", "actions", "rewards", "next_observations",
                           "terminals") if k not in data]
    if missing:
        raise DatasetError(f"{source}: missing key(s) {missing}")
    return TransitionDataset(
        observations=data["observations"], actions=data["actions"], rewards=data["rewards"],
        next_observations=data["next_observations"], dones=data["terminals"], source=source,
        metadata=dict(metadata or {}),
    )
