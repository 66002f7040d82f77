"""`mqncqr compare --backend ray`: the study's trials as Ray tasks.

A trial (`compare.Trial`: the seeds of one dataset and entry) is one task that declares its
CPUs (`cpus_per_trial`, default: all of a node's, so one trial runs per node at a time) and
runs `compare.train_trial` in a worker, the function the local backend calls, writing the
same run directories (on a cluster, the study folder and the dataset files must be on a
filesystem every node shares, and every node needs the same mqncqr installed). The worker
first takes this process's JAX settings (`jax.config` and the JAX_* / XLA_* variables,
XLA_FLAGS among them), so that the same seeds give bitwise the same runs as locally.
A trial that fails is reported as a `TrialFailure`; the others go on.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
import warnings
from collections.abc import Callable

from mqncqr.compare import Trial, TrialFailure, train_trial
from mqncqr.train import TrainingInterrupted

MISSING = "ray is not installed: pip install 'mqncqr[ray]'"


class RayMissing(ValueError):
    """`--backend ray` without Ray: one line saying what to install."""


def import_ray():
    try:
        import ray
    except ImportError:
        raise RayMissing(MISSING) from None
    return ray


def jax_settings() -> tuple[dict, dict]:
    """(jax.config values, environment variables) a worker needs to compile as this process
    does: every JAX setting (those the CLI sets before JAX starts, such as the CPU device
    count, included) and the JAX_* and XLA_* variables (XLA_FLAGS: read when XLA starts)."""
    import jax

    env = {k: v for k, v in os.environ.items() if k.startswith(("JAX_", "XLA_"))}
    env.setdefault("XLA_FLAGS", "")  # none here: none there either
    if jax.config.jax_num_cpu_devices > 0:
        env["JAX_NUM_CPU_DEVICES"] = str(jax.config.jax_num_cpu_devices)
    return dict(jax.config.values), env


def apply_jax_settings(values: dict) -> None:
    """In a worker, before its first computation: the driver's jax.config values where they
    differ (a setting this JAX does not know, or can no longer change, is left as it is)."""
    import jax

    changed = False
    for name, value in values.items():
        if jax.config.values.get(name, value) != value:
            try:
                jax.config.update(name, value)
                changed = True
            except (AttributeError, RuntimeError, ValueError, TypeError):
                pass
    # a reused worker: not every setting (jax_disable_most_optimizations) is in the key of
    # JAX's in-memory caches, so what it compiled under other settings must not run here
    if changed:
        jax.clear_caches()


def _train_in_worker(trial: Trial, values: dict) -> tuple[list[str], str | None]:
    """A Ray task: (the lines it logged, None or "ExceptionType: message")."""
    apply_jax_settings(values)
    lines = []
    try:
        train_trial(trial, log=lines.append)
    except Exception as err:  # noqa: BLE001 - reported in the driver; the others go on
        return lines, f"{type(err).__name__}: {' '.join(str(err).split())}"  # one line
    return lines, None


def _for_worker(trial: Trial) -> Trial:
    """The trial without its task (the worker makes it again from the dataset spec) and
    without progress bars (many workers' bars would interleave in the driver's log)."""
    return dataclasses.replace(trial, members=tuple(
        dataclasses.replace(p, task=None, run=dataclasses.replace(p.run, progress=False))
        for p in trial.members))


def _last_line(err: BaseException) -> str:
    """A Ray error's message without the remote traceback above it."""
    text = str(err).strip().splitlines()
    return text[-1] if text else ""


class RayBackend:
    """`run_study`'s backend on Ray: on the cluster at `address`, or (None) on a Ray
    instance started here with this machine's CPUs (quiet, no dashboard) and stopped after;
    a Ray already started in this process is used as it is."""

    def __init__(self, address: str | None = None, cpus_per_trial: float | None = None):
        self.ray = import_ray()
        if cpus_per_trial is not None and not cpus_per_trial > 0:
            raise ValueError(f"--cpus-per-trial must be positive, got {cpus_per_trial}")
        self.address, self.cpus_per_trial = address, cpus_per_trial

    def _node_cpus(self) -> float:
        """The most CPUs one live node of the cluster has."""
        return max([n.get("Resources", {}).get("CPU", 0.0) for n in self.ray.nodes()
                    if n.get("Alive")] or [0.0])

    def __call__(self, trials: list[Trial], log: Callable[[str], None]) -> list[TrialFailure]:
        if not trials:
            return []
        ray = self.ray
        started = not ray.is_initialized()
        if started:
            with warnings.catch_warnings():  # JAX's warning on fork: Ray's processes exec
                warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
                ray.init(address=self.address or "local",  # local: even with RAY_ADDRESS
                         num_cpus=os.cpu_count() if self.address is None else None,
                         include_dashboard=False, logging_level=logging.WARNING,
                         configure_logging=True)
        try:
            return self._train(trials, log)
        finally:
            if started:
                ray.shutdown()

    def _train(self, trials: list[Trial], log: Callable[[str], None]) -> list[TrialFailure]:
        ray = self.ray
        most = self._node_cpus()
        cpus = self.cpus_per_trial or most
        if cpus > most:
            raise ValueError(f"--cpus-per-trial {cpus:g}: no node of the Ray cluster has that "
                             f"many CPUs (the most: {most:g})")
        values, env = jax_settings()
        task = ray.remote(_train_in_worker).options(
            num_cpus=cpus, max_retries=0, runtime_env={"env_vars": env})
        pending, started = {}, time.perf_counter()
        for trial in trials:
            for line in trial.announce:
                log(line)
            pending[task.remote(_for_worker(trial), values)] = trial
        log(f"ray: {len(trials)} trial{'s' * (len(trials) > 1)} submitted, {cpus:g} CPUs "
            f"each, {ray.cluster_resources().get('CPU', 0):g} CPUs in the cluster")
        failures = []
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                trial = pending.pop(ready[0])
                try:
                    lines, error = ray.get(ready[0])
                except ray.exceptions.RayError as err:  # the worker died, the node left...
                    lines, error = [], f"{type(err).__name__}: {_last_line(err)}"
                for line in lines:
                    log(line)
                elapsed = time.perf_counter() - started
                if error is None:
                    log(f"{trial.name}: trained ({elapsed:.0f} s since the start)")
                else:
                    failures.append(TrialFailure(trial, error))
                    log(f"{trial.name}: failed: {error}")
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref)
            raise TrainingInterrupted(
                f"interrupted with {len(pending)} trial(s) unfinished; run the same `mqncqr "
                "compare` command again to continue (finished runs are skipped, interrupted "
                "ones resume from their last checkpoint)") from None
        return failures
