"""`mqncqr bench`: throughput of the training step after compilation (docs/performance.md).

Each case runs `scan_steps` updates per compiled call on random data living on the device
(hopper-sized, or of a built-in task's sizes with that task's config), exactly as the
trainer does; the figure is updates/s over `repeats` calls after
one warm-up call, and each call's own rate is kept too (`call_updates_per_s`: on a shared
machine their spread is the noise of the figure). GFLOP per update comes from XLA's cost
analysis of *one* update, lowered but not yet optimised: the cost analysis of a compiled
`lax.scan` counts its body once, not once per iteration, and on the CPU backend it misses
matmuls fused into library calls.
A case with several seeds runs them vmapped in one program; its updates/s counts updates of
every seed (seed-updates per second).

The by-fraction penalty of an MQN (`penalty_by_fraction`) is a `while_loop` whose trip count
is drawn every update; XLA counts its body once. Such a case is counted on the equivalent
full-set program (`gflop_full_set`) and `gflop_per_update` adds the expected difference of
the loop's third-layer matmuls (`cost.by_fraction_flops`): the work actually run, on average.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from mqncqr.algos import get_algorithm
from mqncqr.data.dataset import Batch
from mqncqr.fast.cost import expected_update_flops
from mqncqr.provenance import this_source
from mqncqr.tasks import get_task
from mqncqr.train import batch_mesh, compiler_options, make_train_chunk, replicated

HOPPER = dict(obs_dim=11, act_dim=3)
RELEASED_MQN = dict(anchor="bottom", gap_weight="count", nonneg="relu")


@dataclasses.dataclass(frozen=True)
class Case:
    algo: str
    overrides: tuple = ()  # (field, value) pairs on top of the algorithm's defaults
    seeds: int = 1  # > 1: vmapped over seeds in one program
    # updates per timed call: enough that the call's fixed costs (dispatch, and the runtime
    # faulting in its temporary buffers) are amortised as in training at K = 250
    # (docs/performance.md#fixed-costs-of-a-call)
    scan_steps: int = 16
    # > 1: each minibatch split across this many devices (`--batch-devices`)
    batch_devices: int = 1
    # a built-in task (`mqncqr.tasks`): its config defaults under `overrides` and its
    # observation and action sizes instead of hopper's
    task: str | None = None

    @property
    def matmul_dtype(self) -> str:
        return "bfloat16" if dict(self.overrides).get("execution") == "cpu-bf16" else "float32"


CASES = {
    # the released code's settings: hopper sizes, batch 256, N = N' = 32, hidden 256,
    # 30 penalty actions, twin critics, Lagrange on, released MQN (bottom, count, ReLU)
    # (the penalty read one fraction at a time, the default)
    "mqn-cqr-cql": Case("mqn-cqr", tuple(dict(RELEASED_MQN, penalty="cql").items()),
                        scan_steps=8),
    # the same update executed plainly, every quantile set read whole (the reference)
    "mqn-cqr-cql-plain": Case("mqn-cqr", tuple(dict(RELEASED_MQN, penalty="cql",
                                                    execution="plain").items()),
                              scan_steps=4),  # seconds per update
    "mqn-cqr-cql-bf16": Case("mqn-cqr", tuple(dict(RELEASED_MQN, penalty="cql",
                                                   execution="cpu-bf16").items()),
                             scan_steps=8),
    # the documented faster configuration (the bench's mqn-cqr-cql-fast): the project's default
    # MQN (median, width, softplus), whose penalty reads its single tau_c through a small grid
    # of 8 cells instead of the full sorted set of 32 fractions (the `cpu` plan, named so
    # that the case does not follow a change of `auto`)
    "mqn-cqr-cql-fast": Case("mqn-cqr", (("penalty", "cql"), ("execution", "cpu")),
                             scan_steps=8),
    "mqn-cqr-paper": Case("mqn-cqr", tuple(dict(RELEASED_MQN, penalty="paper").items())),
    "mqn-cqr-paper-default": Case("mqn-cqr", (("penalty", "paper"),)),
    # the paper's risk-averse actor (CVaR_0.1) on the released MQN: its full set's weights
    # need only the columns below 0.1 (`fast.reads.weighted_sum`)
    "mqn-cqr-paper-cvar": Case("mqn-cqr", tuple(dict(RELEASED_MQN, penalty="paper",
                                                     risk="cvar:0.1").items())),
    # the same with bf16 matmuls (fp32 accumulation): does reduced precision pay here?
    "mqn-cqr-cql-fast-bf16": Case("mqn-cqr", (("penalty", "cql"), ("execution", "cpu-bf16")),
                                  scan_steps=8),
    "mqn-cqr-paper-bf16": Case("mqn-cqr", tuple(dict(RELEASED_MQN, penalty="paper",
                                                     execution="cpu-bf16").items())),
    # SAC as `mqncqr collect` trains it: twin Q networks 2 x 256, no penalty
    "sac": Case("cql", (("cql_penalty", False), ("q_layers", 2)), scan_steps=200),
    "cql": Case("cql", scan_steps=20),
    # five seeds in one vmapped program (on a GPU, also try mqn-cqr-cql-5seeds)
    "mqn-cqr-paper-5seeds": Case("mqn-cqr", tuple(dict(RELEASED_MQN, penalty="paper").items()),
                                 seeds=5, scan_steps=4),
    "mqn-cqr-cql-5seeds": Case("mqn-cqr", tuple(dict(RELEASED_MQN, penalty="cql").items()),
                               seeds=5, scan_steps=8),
    # for a GPU, where a loop of small kernels may lose to one large pass: -fast and the
    # released code's update executed plainly, the latter vmapped over 5 seeds (about 28 GB)
    "mqn-cqr-cql-fast-plain": Case("mqn-cqr", (("penalty", "cql"), ("execution", "plain")),
                                   scan_steps=8),
    "mqn-cqr-cql-plain-5seeds": Case("mqn-cqr", tuple(dict(
        RELEASED_MQN, penalty="cql", execution="plain").items()), seeds=5, scan_steps=4),
    # what `mqncqr train` runs with no arguments (Risky PointMass), and the two-paths task:
    # small updates, one device, K = 250 as in training
    "mqn-cqr-pointmass": Case("mqn-cqr", task="pointmass", scan_steps=250),
    "mqn-cqr-two-paths": Case("mqn-cqr", task="two-paths", scan_steps=250),
}
# the same split across 2, 4 and 8 CPU devices (`--batch-devices`; what `auto` takes for
# each depends on the CPU: `fast.cpu.split_steps`), whose programs run side by side on the cores
for _name in ("mqn-cqr-cql", "mqn-cqr-cql-fast", "mqn-cqr-paper", "mqn-cqr-paper-5seeds",
              "mqn-cqr-paper-cvar", "mqn-cqr-two-paths", "mqn-cqr-pointmass"):
    for _devices in (2, 4, 8):
        CASES[f"{_name}-{_devices}dev"] = dataclasses.replace(CASES[_name],
                                                              batch_devices=_devices)
# and the bf16 variants split: does a faster bf16 matmul still pay where the elementwise work
# is most of the update? (docs/performance.md#matmul-layouts-the-fraction-embedding-bf16)
for _name in ("mqn-cqr-cql-bf16", "mqn-cqr-cql-fast-bf16", "mqn-cqr-paper-bf16"):
    for _devices in (2, 8):
        CASES[f"{_name}-{_devices}dev"] = dataclasses.replace(CASES[_name],
                                                              batch_devices=_devices)
# what `mqncqr bench --all` runs: everything that fits a 24 GiB, 2-core machine, except the
# -8dev cases: naming one makes JAX create 8 CPU devices for the whole bench, which slow its
# 1-device cases (docs/performance.md#the-default---batch-devices-auto), so they are run on
# their own
TOO_LARGE_FOR_CPU = ("mqn-cqr-cql-5seeds", "mqn-cqr-cql-plain-5seeds")
RUN_ALONE = tuple(n for n in CASES if n.endswith("-8dev"))
ALL_CASES = tuple(n for n in CASES if n not in TOO_LARGE_FOR_CPU + RUN_ALONE)
# what `mqncqr bench` runs without --cases, in a few minutes: the released code's update,
# the default MQN-CQR's, the paper's penalty, and SAC
HEADLINE_CASES = ("mqn-cqr-cql", "mqn-cqr-cql-fast", "mqn-cqr-paper", "sac")


def matmul_ceiling(size: int = 2048, repeats: int = 5, rounds: int = 3,
                   dtype: str = "float32") -> float:
    """GFLOP/s of a large matmul on this machine (the roofline for dense work): the best
    of `rounds` rounds of `repeats` products, since a VM's slow moments would otherwise lower
    the roofline and raise every fraction of it.
    `dtype` "bfloat16": bf16 inputs with an fp32 result, as `--matmul-dtype bfloat16` runs
    the critic's matmuls."""
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float32).astype(dtype)
    f = jax.jit(lambda x: jnp.matmul(x, x, preferred_element_type=jnp.float32))
    f(a).block_until_ready()
    best = 0.0
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeats):
            out = f(a)
        out.block_until_ready()
        best = max(best, 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9)
    return best


def memory_bandwidth(megabytes: float, passes: int = 32) -> float:
    """GB/s read plus written by `passes` in-place passes of v * c over an fp32 array of
    `megabytes` (the roofline for elementwise work): a few MB stay in cache, a few hundred go
    to main memory. In a loop, so that the output is faulted in once, not on every pass."""
    x = jnp.ones(int(megabytes * 2**20) // 4, jnp.float32)
    sweep = lambda v: jax.lax.fori_loop(0, passes, lambda i, u: u * 1.0001, v)  # noqa: E731
    ms = compiled_ms(sweep, (x,), repeats=3, rounds=3)
    return 2 * x.nbytes * passes / 1e9 / (ms / 1e3)


def compiled_ms(fn, args, repeats: int = 8, rounds: int = 1) -> float:
    """Milliseconds per call of jit(fn) on args after a warm-up call: the mean over `repeats`
    calls, the best of `rounds` such means (for the probe scripts)."""
    compiled = jax.jit(fn).lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeats):
            out = compiled(*args)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - start) / repeats * 1e3)
    return best


def _minor_page_faults() -> int:
    try:
        import resource
    except ImportError:  # not on Windows
        return 0
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def paired_ms(programs: dict, calls: int = 10) -> dict:
    """Milliseconds per call of each compiled program, timed in alternation (A, B, A, B, ...)
    so that the machine's slow and fast moments fall on every program alike: the median, every
    call, and the minor page faults per call (fresh memory touched: the CPU runtime maps its
    large buffers anew on every call). `programs` maps a label to (callable, args); each is
    warmed up first."""
    for fn, args in programs.values():
        jax.block_until_ready(fn(*args))
    times = {label: [] for label in programs}
    faults = dict.fromkeys(programs, 0)
    for _ in range(calls):
        for label, (fn, args) in programs.items():
            before = _minor_page_faults()
            start = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[label].append((time.perf_counter() - start) * 1e3)
            faults[label] += _minor_page_faults() - before
    return {label: {"median_ms": float(np.median(t)), "calls_ms": t,
                    "minor_page_faults_per_call": faults[label] / calls}
            for label, t in times.items()}


def random_data(size: int, s: int = HOPPER["obs_dim"], a: int = HOPPER["act_dim"]) -> Batch:
    """Random transitions on the device, hopper-sized by default (speed does not depend on
    their values)."""
    rng = np.random.default_rng(0)
    return jax.device_put(Batch(
        rng.normal(size=(size, s)).astype(np.float32),
        rng.uniform(-1, 1, (size, a)).astype(np.float32),
        rng.normal(size=size).astype(np.float32),
        rng.normal(size=(size, s)).astype(np.float32),
        (rng.random(size) < 0.01).astype(np.float32)))


def setup(case: Case, data_size: int = 100_000):
    """A case's algorithm, config, initial state (vmapped over its seeds when it has several)
    and random data on the device, hopper-sized unless the case names a task."""
    algo = get_algorithm(case.algo)
    config, s, a = algo.default_config(), HOPPER["obs_dim"], HOPPER["act_dim"]
    if case.task is not None:
        task = get_task(case.task)
        env = task.make_env()
        config, s, a = task.configure(config), env.obs_dim, env.act_dim
    config = dataclasses.replace(config, **dict(case.overrides))
    keys = jax.random.split(jax.random.PRNGKey(0), case.seeds)
    state = jax.vmap(lambda k: algo.init(config, s, a, k))(keys) if case.seeds > 1 else (
        algo.init(config, s, a, keys[0]))
    return algo, config, state, random_data(data_size, s, a)


def bench_case(name: str, case: Case, scan_steps: int | None = None, repeats: int = 3,
               data_size: int = 100_000) -> dict:
    """updates/s after compilation, FLOP per update, peak memory; `scan_steps` overrides the
    case's own number of updates per timed call."""
    scan_steps = scan_steps or case.scan_steps
    algo, config, state, data = setup(case, data_size)
    seeds = case.seeds if case.seeds > 1 else None
    head = jax.tree.map(lambda x: x[: config.batch_size], data)
    one = jax.tree.map(lambda x: x[0], state) if seeds else state
    full_set, flops = expected_update_flops(algo, config, one, head, case.batch_devices)
    mesh = batch_mesh(case.batch_devices, config.batch_size)
    state, data = replicated((state, data), mesh)
    options = compiler_options(algo, config, case.batch_devices, data.obs.shape[-1],
                               data.actions.shape[-1])  # as training compiles it
    chunk = make_train_chunk(algo, config, scan_steps, seeds, mesh, options)
    key = jax.random.split(jax.random.PRNGKey(1), case.seeds) if seeds else jax.random.PRNGKey(1)
    compiled = chunk.lower(state, data, key).compile()
    state, metrics = chunk(state, data, key)  # warm-up
    jax.block_until_ready(metrics)
    call_seconds = []  # each call timed alone: the spread shows how steady the machine was
    for i in range(repeats):
        start = time.perf_counter()
        state, metrics = chunk(state, data, jax.random.fold_in(key, i) if not seeds else
                               jax.vmap(jax.random.fold_in, (0, None))(key, i))
        jax.block_until_ready(metrics)
        call_seconds.append(time.perf_counter() - start)
    updates_per_call = scan_steps * case.seeds  # seed-updates
    ups = updates_per_call * repeats / sum(call_seconds)
    gflop = None if flops is None else flops / 1e9
    memory = compiled.memory_analysis()
    peak_mb = None
    if memory is not None:
        peak_mb = (memory.argument_size_in_bytes + memory.output_size_in_bytes
                   + memory.temp_size_in_bytes) / 2**20
    return {"name": name, "algo": algo.name, "seeds": case.seeds,
            "batch_devices": case.batch_devices, "compiler_options": options,
            "updates_per_s": ups,
            "gflop_per_update": gflop,
            "gflop_full_set": None if full_set is None else full_set / 1e9,
            "achieved_gflops": None if gflop is None else gflop * ups,
            "peak_memory_mb": peak_mb, "config": dataclasses.asdict(config),
            "scan_steps": scan_steps, "repeats": repeats,
            "call_updates_per_s": [updates_per_call / t for t in call_seconds]}


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name (Linux's /proc/cpuinfo; else what `platform` knows, maybe ""): a
    VM can move to another host between runs, and its figures with it."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    return value.strip()
    except OSError:
        pass
    return platform.processor()


def machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor(),
            "cpu_model": cpu_model(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
            "backend": jax.default_backend(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "devices": [str(d) for d in jax.devices()], "source": this_source()}
