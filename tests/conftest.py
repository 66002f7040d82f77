"""Shared tiny critics for the unit tests.

Compiling is the slow part of these tests on a CPU, so parameters are made once per session:
the MQN ones from the parameter shapes (no compilation) with NumPy draws of the usual scale,
the IQN ones by the library's own initialiser (the crossing test is about that initialisation).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqncqr.cli import main
from mqncqr.networks import Critic

# Many tests compile the very same program (a tiny config trained, interrupted and resumed,
# one train() per call): a compilation cache on disk, new for every run of the suite and
# private to each worker process, compiles it once. Only compilation is skipped; the jitted
# functions' own caches, which the no-recompilation tests count, are untouched.
_JAX_CACHE = tempfile.mkdtemp(prefix="mqncqr-tests-jax-cache-")
atexit.register(shutil.rmtree, _JAX_CACHE, ignore_errors=True)
_CACHE_SETTINGS = {"jax_compilation_cache_dir": _JAX_CACHE,
                   "jax_persistent_cache_min_entry_size_bytes": -1,
                   "jax_persistent_cache_min_compile_time_secs": 0}
for _name, _value in _CACHE_SETTINGS.items():
    jax.config.update(_name, _value)
    # and for the `mqncqr` processes a test starts (Ctrl-C): what they compile, the test's
    # own process then finds in the cache
    os.environ[_name.upper()] = str(_value)

# Most of the suite's time is XLA compiling small programs that then run for milliseconds.
# So the tests compile them with XLA's optimisations off (`jax_disable_most_optimizations`:
# LLVM's passes) and with its older elementwise code generator (`xla_cpu_use_fusion_emitters`
# off, the MLIR fusion emitters being slow to compile): the same program, in machine code
# that compiles in under half the time, runs slower and may round differently
# (docs/performance.md#compiler-options). So the learning runs, whose programs run for
# minutes, compile as users' programs do (`optimised_compiles`). The processes a test starts
# inherit the first setting.
_FAST_COMPILES = "jax_disable_most_optimizations"
_TEST_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_fast_compiles = True


def _set_fast_compiles(on: bool):
    global _fast_compiles
    # neither setting is in the key of JAX's in-memory caches: what one compiled (flax's eager
    # initialisers, say) would run under the other, so a switch drops them (disk cache: keyed)
    if on != _fast_compiles:
        jax.clear_caches()
    _fast_compiles = on
    try:
        jax.config.update(_FAST_COMPILES, on)
    except AttributeError:  # a JAX without this setting: compile with the optimisations
        pass


_set_fast_compiles(True)
os.environ[_FAST_COMPILES.upper()] = "1"


@contextlib.contextmanager
def optimised_compiles():
    """Compile as outside the tests (XLA's default optimisations) within the block."""
    _set_fast_compiles(False)
    try:
        yield
    finally:
        _set_fast_compiles(True)


def _add_test_compiler_options():
    """Give every compilation `_TEST_COMPILER_OPTIONS` while `_fast_compiles` holds. JAX has
    no setting for options of every compilation, so this wraps a private function; where that
    changes, or XLA no longer knows an option, the tests compile without them."""
    try:
        from jax._src import compiler
        original = compiler.get_compile_options
    except (ImportError, AttributeError):
        return

    def get_compile_options(*args, env_options_overrides=None, **kwargs):
        if _fast_compiles:
            env_options_overrides = {**_TEST_COMPILER_OPTIONS, **(env_options_overrides or {})}
        return original(*args, env_options_overrides=env_options_overrides, **kwargs)

    compiler.get_compile_options = get_compile_options
    try:
        jax.jit(lambda x: x + 1).lower(np.float32(1)).compile()
    except Exception:  # noqa: BLE001 - any failure: compile as without the options
        compiler.get_compile_options = original


# four CPU devices, so that a minibatch split across 2 and across 4 (`batch_devices`, whose
# `auto` takes 4 or 8 on a CPU) is tested in this process; every other program runs on the
# first, as it would without them. (8 would slow the suite's 1-device programs, so the split
# across 8 is tested in a pytest process of its own, which sets MQNCQR_TEST_CPU_DEVICES.)
CPU_DEVICES = int(os.environ.get("MQNCQR_TEST_CPU_DEVICES", "4"))
jax.config.update("jax_num_cpu_devices", CPU_DEVICES)
os.environ["JAX_NUM_CPU_DEVICES"] = str(CPU_DEVICES)  # and in the processes a test starts
_add_test_compiler_options()  # after the device count: its probe starts JAX's backend


@pytest.fixture(autouse=True)
def _one_core_per_worker(monkeypatch):
    """`--batch-devices auto` sees one usable core: the suite's two workers take one core
    each, and splitting a worker's batch across both would make the workers compete. The
    tests of auto itself patch it back. (Module-scoped fixtures are built before this
    function-scoped patch, so the two-paths learning runs do split across the 4 devices,
    which with both workers busy takes them no longer than one device would.)"""
    from mqncqr import train
    from mqncqr.fast import cpu

    monkeypatch.setattr(train, "usable_cores", lambda: 1)
    # and the host's L2 cache unknown: auto's steps as the algorithms give them, whatever
    # CPU runs the suite (tests/test_batch_devices.py sets it where it matters)
    monkeypatch.setattr(cpu, "l2_cache_bytes", lambda: None)


HIDDEN, EMBED = 16, 8
OBS_DIM, ACT_DIM = 3, 2


def tiny_critic(**kw) -> Critic:
    return Critic(**{"hidden": HIDDEN, "embed_dim": EMBED, **kw})


def random_params(critic: Critic, seed: int, ensemble: int = 2):
    """A random parameter tree for `critic` without compiling its initialiser.

    Kernels ~ N(0, 1/fan_in) (LeCun scale, as flax's default), biases ~ N(0, 0.1^2),
    LayerNorm scales ~ 1 + N(0, 0.1^2).
    """
    shapes = jax.eval_shape(lambda k: critic.init(k, OBS_DIM, ACT_DIM, ensemble),
                            jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)

    def leaf(path, spec):
        name = path[-1].key
        noise = rng.standard_normal(spec.shape).astype(np.float32)
        if name == "kernel":
            return noise / np.sqrt(spec.shape[-2]).astype(np.float32)
        if name == "scale":
            return 1.0 + 0.1 * noise
        return 0.1 * noise

    return jax.tree_util.tree_map_with_path(leaf, shapes)


@pytest.fixture(scope="session")
def mqn_params():
    """Twin MQN parameters. The tree does not depend on anchor / gap_weight / nonneg."""
    return random_params(tiny_critic(), seed=0)


@pytest.fixture(scope="session")
def iqn_params():
    """Twin IQN parameters from Critic.init (a cheap-to-compile key implementation)."""
    key = jax.random.key(1, impl="unsafe_rbg")
    return jax.jit(lambda k: tiny_critic(kind="iqn").init(k, OBS_DIM, ACT_DIM))(key)


# The suite runs on 2 workers (pytest-xdist, `--dist loadscope`: a module's tests stay on one
# worker so that its fixtures are built once), and a worker takes modules in collection
# order. These take minutes each, so they start first and the rest fills the other worker.
LONGEST_FIRST = ("test_two_paths.py", "test_two_paths_cvar.py", "test_two_paths_baselines.py",
                 "test_workflow.py", "test_mqn_cqr_update.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: same order within


def run_cli(argv, capsys):
    """`mqncqr ARGV` through the entry point: (exit code, stdout, stderr)."""
    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse's and tyro's own exits
        code = exit_.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code, err, *needles):
    """The CLI's error rule: exit 2, one line on stderr, no traceback, naming what is wrong."""
    assert code == 2 and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err


def random_batch(seed: int, batch: int = 8, obs_dim: int = 3, act_dim: int = 2,
                 action_bound: float = 1.0):
    """A minibatch of Gaussian states, uniform actions in +-action_bound, Gaussian rewards and
    20% terminal transitions, from one seed."""
    from mqncqr.data.dataset import Batch

    rng = np.random.default_rng(seed)
    return Batch(obs=jnp.asarray(rng.normal(size=(batch, obs_dim)), jnp.float32),
                 actions=jnp.asarray(rng.uniform(-action_bound, action_bound, (batch, act_dim)),
                                     jnp.float32),
                 rewards=jnp.asarray(rng.normal(size=batch), jnp.float32),
                 next_obs=jnp.asarray(rng.normal(size=(batch, obs_dim)), jnp.float32),
                 dones=jnp.asarray(rng.uniform(size=batch) < 0.2, jnp.float32))
