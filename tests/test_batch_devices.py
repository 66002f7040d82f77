"""`batch_devices`: each minibatch split across devices in one SPMD program gives the
single-device updates (to float rounding), compiles once, and refuses what it cannot split.
(conftest gives this process four CPU devices.)"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli
from test_workflow import TINY, TINY_FLAGS, leaves

from mqncqr import fast
from mqncqr import train as train_module
from mqncqr.algos import get_algorithm
from mqncqr.fast import cost, reads
from mqncqr.fast import cpu as fast_cpu
from mqncqr.fast.cpu import l2_cache_bytes
from mqncqr.tasks import get_task
from mqncqr.train import (
    RunArgs,
    auto_batch_devices,
    auto_split_devices,
    batch_mesh,
    make_train_chunk,
    replicated,
)

UPDATES, CALLS = 4, 2


def _train_chunks(algo_name: str, overrides: dict, devices: int, seeds: int | None = None):
    """Two compiled calls of UPDATES updates from the same start: (state, metrics, chunk, the
    compiled program's text)."""
    algo = get_algorithm(algo_name)
    task = get_task("two-paths")
    config = dataclasses.replace(task.configure(algo.default_config()), **overrides)
    dataset = task.make_dataset(500, 0)
    init = lambda k: algo.init(config, dataset.obs_dim, dataset.act_dim, k)  # noqa: E731
    if seeds:
        keys = jax.random.split(jax.random.PRNGKey(0), seeds)
        state, train_keys = jax.vmap(init)(keys), jax.random.split(jax.random.PRNGKey(1), seeds)
    else:
        state, train_keys = init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1)
    mesh = batch_mesh(devices, config.batch_size)
    state, data = replicated((state, dataset.as_batch()), mesh)
    chunk = make_train_chunk(algo, config, UPDATES, seeds, mesh)
    fold = jax.vmap(jax.random.fold_in, (0, None)) if seeds else jax.random.fold_in
    text = chunk.lower(state, data, train_keys).compile().as_text()
    for i in range(CALLS):
        state, metrics = chunk(state, data, fold(train_keys, i))
    return state, jax.device_get(metrics), chunk, text


MQN_CQL = dict(TINY, penalty="cql")
CASES = {
    # the by-fraction penalty loop, its blocks and the blocked prediction and actor
    "mqn-cqr-cql-blocked": ("mqn-cqr", MQN_CQL, None),
    # the released MQN's paper penalty read in the prediction's own blocked pass
    "mqn-cqr-paper-blocked": ("mqn-cqr", dict(TINY, penalty="paper", anchor="bottom",
                                              gap_weight="count", nonneg="relu"), None),
    "mqn-cqr-cql-two-seeds": ("mqn-cqr", MQN_CQL, 2),
    "cql": ("cql", dict(hidden=16, actor_hidden=16, batch_size=32, num_penalty_actions=2),
            None),
}


# 4 devices for the paper path (auto takes 4 or 8 on a CPU), 2 for the others; 8 (auto's
# choice at hopper sizes: 4 states of the 32 per device, blocks of one state) only in a
# process with 8 devices (test_the_split_across_eight_devices_in_a_process_of_its_own)
SPLITS = [(name, 4 if name == "mqn-cqr-paper-blocked" else 2) for name in CASES]
SPLITS += [("mqn-cqr-paper-blocked", 8)]


@pytest.mark.parametrize("name, devices", SPLITS)
def test_a_batch_split_across_devices_gives_the_one_device_updates(name, devices, monkeypatch):
    if devices > len(jax.devices()):
        pytest.skip(f"{devices} devices: run in a process of its own (the next test)")
    monkeypatch.setattr(reads, "BLOCK_MIN_ROWS", 1)  # blocks of the tiny batch: 4 of 8
    monkeypatch.setattr(reads, "BLOCK_MIN_ELEMENTS", 1)
    if name.endswith("-blocked"):  # `auto`'s plan with at most 4 blocks of the batch
        monkeypatch.setattr(fast, "CPU", dataclasses.replace(
            fast.CPU, critic_batch_blocks=4, penalty_batch_blocks=4))
    algo_name, overrides, seeds = CASES[name]
    one_state, one_metrics, _, one_text = _train_chunks(algo_name, overrides, 1, seeds)
    split_state, split_metrics, chunk, split_text = _train_chunks(
        algo_name, overrides, devices, seeds)
    assert chunk._cache_size() == 1  # the replicated state it returns is what it takes
    # partitioned: each device's gradients are summed across the devices
    assert "all-reduce(" in split_text and "all-reduce(" not in one_text
    if algo_name == "mqn-cqr":  # the blocked passes run per device, one sum at the end each
        summed_once = [line for line in split_text.splitlines()
                       if "all-reduce(" in line and "shard_map/psum" in line]
        assert summed_once, "no blocked pass ran per device"
    assert next(iter(jax.tree.leaves(split_state))).sharding.device_set == set(
        jax.devices()[:devices])
    for a, b in zip(leaves(one_state), leaves(split_state), strict=True):
        np.testing.assert_allclose(b, a, rtol=2e-4, atol=2e-5)
    assert one_metrics.keys() == split_metrics.keys()
    for key in one_metrics:
        np.testing.assert_allclose(split_metrics[key], one_metrics[key], rtol=1e-3, atol=1e-4,
                                   err_msg=key)
    assert int(np.max(np.asarray(split_state.step))) == UPDATES * CALLS


def test_the_split_across_eight_devices_in_a_process_of_its_own():
    """The 8-device case of the test above, in a pytest process whose JAX has 8 CPU devices
    (this one has conftest's 4: JAX's device count is fixed once it starts)."""
    selected = (f"{__file__}::test_a_batch_split_across_devices_gives_the_one_device_updates"
                "[mqn-cqr-paper-blocked-8]")
    env = dict(os.environ, MQNCQR_TEST_CPU_DEVICES="8")
    done = subprocess.run([sys.executable, "-m", "pytest", "-o", "addopts=", "-q", "-p",
                           "no:cacheprovider", "-rs", selected], env=env, capture_output=True,
                          text=True, timeout=600, cwd=os.path.dirname(__file__))
    assert done.returncode == 0 and "1 passed" in done.stdout, done.stdout[-3000:]


def test_batch_mesh_refuses_what_it_cannot_split():
    assert batch_mesh(1, 32) is None
    assert batch_mesh(2, 32).devices.shape == (2,)
    with pytest.raises(ValueError, match="batch_size 33 does not split across --batch-devices 2"):
        batch_mesh(2, 33)
    with pytest.raises(ValueError, match="needs 5 cpu devices but JAX has 4.*jax_num_cpu_devices"):
        batch_mesh(5, 5 * 2)
    for bad in (0, "two", 1.5, True):
        with pytest.raises(ValueError, match="--batch-devices must be a positive integer or auto"):
            RunArgs(batch_devices=bad).validate()


def test_auto_splits_the_algorithms_that_gain_from_their_size_on(monkeypatch):
    monkeypatch.setattr(train_module, "usable_cores", lambda: 2)  # conftest's 1 undone
    task = get_task("two-paths")
    mqn = get_algorithm("mqn-cqr")
    config = dataclasses.replace(task.configure(mqn.default_config()), **TINY)
    dims = (task.make_dataset(64, 0).obs_dim, task.make_dataset(64, 0).act_dim)
    gflop = cost.update_matmul_flops(mqn, config, *dims) / 1e9
    assert 0 < gflop < mqn.split_batch[0][0]  # the tiny update is not split by default
    assert auto_batch_devices(mqn, config, *dims) == 1
    at = lambda *steps: dataclasses.replace(mqn, split_batch=steps)  # noqa: E731
    assert auto_batch_devices(at((0.99 * gflop, 2)), config, *dims) == 2
    assert auto_batch_devices(at((1.01 * gflop, 2)), config, *dims) == 1
    assert auto_batch_devices(at(), config, *dims) == 1
    assert auto_batch_devices(at((0.0, 2)), dataclasses.replace(config, batch_size=33),
                              *dims) == 1
    assert auto_batch_devices(at((0.0, 2), (0.0, 4)), config, *dims) == 4  # the last reached
    assert auto_batch_devices(at((0.0, 2), (1.01 * gflop, 4)), config, *dims) == 2
    # what the CLI asks JAX for, and what a run gets where JAX has fewer (conftest's 4)
    assert auto_split_devices(at((0.0, 2), (0.0, 8)), config, *dims) == 8
    assert auto_batch_devices(at((0.0, 2), (0.0, 8)), config, *dims) == 2
    for name in ("cql", "oraac", "bc"):  # measured not to gain: no extra devices either
        assert get_algorithm(name).split_batch == ()
        other = get_algorithm(name)
        assert auto_split_devices(other, other.default_config(), *dims) == 1
    monkeypatch.setattr(train_module, "usable_cores", lambda: 1)
    assert auto_split_devices(at((0.0, 2)), config, *dims) == 1
    assert auto_batch_devices(at((0.0, 2)), config, *dims) == 1


def test_a_cpu_with_a_small_l2_cache_splits_across_two_devices_at_most(monkeypatch, tmp_path):
    """sysfs's L2 size is read from the level-2 unified cache of the first CPU; below 2 MiB
    per core auto takes at most 2 devices (measured on a 512 KiB EPYC), from 2 MiB or where
    the size is unknown the algorithm's steps as they are."""
    for name, level, kind, size in (("index0", "1", "Data", "32K"),
                                    ("index1", "1", "Instruction", "32K"),
                                    ("index2", "2", "Unified", "512K"),
                                    ("index3", "3", "Unified", "32768K")):
        (tmp_path / name).mkdir()
        for field, value in (("level", level), ("type", kind), ("size", size)):
            (tmp_path / name / field).write_text(value + "\n")
    assert l2_cache_bytes(str(tmp_path)) == 512 * 2**10  # the function (conftest patches it)
    assert l2_cache_bytes(str(tmp_path / "missing")) is None
    assert fast_cpu._cache_size_bytes("2M") == 2 * 2**20
    assert fast_cpu._cache_size_bytes("?") is None
    mqn = dataclasses.replace(get_algorithm("mqn-cqr"), split_batch=((1.0, 2), (1.0, 4),
                                                                     (20.0, 8)))
    for l2, steps in ((512 * 2**10, ((1.0, 2),)), (2 * 2**20, mqn.split_batch),
                      (None, mqn.split_batch)):
        monkeypatch.setattr(fast_cpu, "l2_cache_bytes", lambda l2=l2: l2)
        assert fast_cpu.split_steps(mqn) == steps
    monkeypatch.setattr(train_module, "usable_cores", lambda: 2)
    config = dataclasses.replace(get_task("two-paths").configure(mqn.default_config()), **TINY)
    at = dataclasses.replace(mqn, split_batch=((0.0, 2), (0.0, 4), (0.0, 8)))
    monkeypatch.setattr(fast_cpu, "l2_cache_bytes", lambda: 512 * 2**10)
    assert auto_split_devices(at, config, 2, 1) == 2
    monkeypatch.setattr(fast_cpu, "l2_cache_bytes", lambda: 2 * 2**20)
    assert auto_split_devices(at, config, 2, 1) == 8


def test_auto_split_devices_leaves_jax_unstarted():
    """The CLI asks JAX for the devices auto_split_devices names, which is only possible
    while JAX's backend has not started: counting the update must not start it."""
    code = ("import jax, mqncqr.train as train; from mqncqr.algos import get_algorithm; "
            "from mqncqr.tasks import get_task; train.usable_cores = lambda: 2; "
            "task = get_task('two-paths'); data = task.make_dataset(500, 0); "
            "algo = get_algorithm('mqn-cqr'); n = train.auto_split_devices(algo, "
            "task.configure(algo.default_config()), data.obs_dim, data.act_dim); "
            "jax.config.update('jax_num_cpu_devices', n); print(n, len(jax.devices()))")
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    wanted, have = map(int, done.stdout.split()[-2:])
    assert wanted > 1 and have == wanted  # two-paths' update is split by default


def test_cli_trains_on_two_devices_and_records_it(tmp_path, capsys):
    assert len(jax.devices()) == 4  # JAX started with conftest's four: fixed from here on
    out = tmp_path / "two"
    code, printed, err = run_cli(["train", "--dataset", "two-paths", "--dataset-size", "500",
                                  "--steps", "20", "--scan-steps", "10", "--eval-every", "0",
                                  "--final-episodes", "10", "--no-progress",
                                  "--batch-devices", "2", *TINY_FLAGS, "--out", str(out)],
                                 capsys)
    assert code == 0, err
    assert json.loads((out / "config.json").read_text())["run"]["batch_devices"] == 2
    assert json.loads((out / "config.json").read_text())["jax"]["batch_devices"] == 2
    assert json.loads((out / "summary.json").read_text())["steps"] == 20
    code, _, err = run_cli(["train", "--resume", "--out", str(out), "--steps", "30"], capsys)
    assert code == 0, err
    assert json.loads((out / "summary.json").read_text())["steps"] == 30
    code, _, err = run_cli(["train", "--steps", "10", "--batch-devices", "8", *TINY_FLAGS,
                            "--out", str(tmp_path / "eight")], capsys)
    assert_one_line_error(code, err, "--batch-devices 8 needs 8 cpu devices")
    assert not (tmp_path / "eight").exists()


def test_cli_auto_records_what_it_chose(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(train_module, "usable_cores", lambda: 2)  # conftest's 1 undone
    out = tmp_path / "auto"
    flags = ["train", "--dataset", "two-paths", "--dataset-size", "500", "--steps", "10",
             "--scan-steps", "10", "--eval-every", "0", "--final-episodes", "10",
             "--no-progress", *TINY_FLAGS]
    code, printed, err = run_cli([*flags, "--out", str(out)], capsys)  # the default: auto
    assert code == 0, err
    assert ("updates/s)" in printed or "s/update)" in printed) and "split across" not in printed
    saved = json.loads((out / "config.json").read_text())
    assert saved["run"]["batch_devices"] == "auto"
    assert saved["jax"]["batch_devices"] == 1  # the tiny update is below the size that gains
    summary = json.loads((out / "summary.json").read_text())
    assert summary["batch_devices"] == 1
    from mqncqr import algos

    # one device, no `cql` penalty (two-paths' default): YNNPACK's dots only, recorded
    assert saved["jax"]["compiler_options"] == summary["compiler_options"] == fast_cpu.YNN_DOTS_ONLY

    lowered = dataclasses.replace(algos.ALGORITHMS["mqn-cqr"], split_batch=((0.0, 2), (0.0, 4)))
    monkeypatch.setitem(algos.ALGORITHMS, "mqn-cqr", lowered)
    code, printed, err = run_cli([*flags, "--batch-devices", "auto", "--out",
                                  str(tmp_path / "two")], capsys)
    assert code == 0, err
    assert "each minibatch split across 4 devices" in printed
    split = json.loads((tmp_path / "two" / "config.json").read_text())["jax"]
    assert split["batch_devices"] == 4 and split["compiler_options"] == {}


def test_cpu_compiler_options_where_measured_and_only_what_xla_accepts(monkeypatch):
    from mqncqr import algos

    mqn = algos.get_algorithm("mqn-cqr")
    small = get_task("pointmass").configure(mqn.default_config())  # penalty none, 0.4 GFLOP
    assert small.penalty == "none"
    assert train_module.update_gflop(mqn, small, 4, 2) < fast_cpu.YNN_DOTS_ONLY_BELOW_GFLOP

    def options(config, devices=1, algo=mqn):
        return train_module.compiler_options(algo, config, devices, 4, 2)

    assert options(small) == fast_cpu.YNN_DOTS_ONLY
    assert options(dataclasses.replace(small, penalty="paper")) == fast_cpu.YNN_DOTS_ONLY
    assert options(dataclasses.replace(small, penalty="cql")) == {}  # the by-fraction loop
    assert options(small, devices=4) == {}
    hopper = dataclasses.replace(mqn.default_config(), penalty="paper")  # 20+ GFLOP
    assert train_module.update_gflop(mqn, hopper, 4, 2) > fast_cpu.YNN_DOTS_ONLY_BELOW_GFLOP
    assert options(hopper) == {}
    for name in ("iqn-cqr", "cql", "oraac", "bc"):  # not measured: XLA's defaults
        algo = algos.get_algorithm(name)
        assert options(get_task("pointmass").configure(algo.default_config()), algo=algo) == {}
    cql = algos.get_algorithm("cql")
    sac = dataclasses.replace(cql.default_config(), cql_penalty=False, q_layers=2)  # 0.6 GFLOP
    assert train_module.update_gflop(cql, sac, 11, 3) < fast_cpu.YNN_DOTS_ONLY_BELOW_GFLOP
    assert options(sac, algo=cql) == fast_cpu.YNN_DOTS_ONLY
    assert options(sac, devices=2, algo=cql) == {}
    assert options(dataclasses.replace(sac, hidden=1024), algo=cql) == {}  # 8x the FLOP
    unknown = dataclasses.replace(mqn, cpu_compiler_options=lambda c, d, g: {
        "xla_an_option_no_xla_has": True})
    assert options(small, algo=unknown) == {}  # refused: none
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert options(small) == {}


def test_the_compiler_options_reach_the_compiled_block():
    from conftest import optimised_compiles

    from mqncqr import algos
    from mqncqr.bench import random_data

    mqn = algos.get_algorithm("mqn-cqr")
    config = dataclasses.replace(mqn.default_config(), **TINY)
    state = mqn.init(config, 3, 2, jax.random.PRNGKey(0))
    data = random_data(64, 3, 2)
    texts = {}
    with optimised_compiles():
        for label, options in (("default", {}), ("dots only", fast_cpu.YNN_DOTS_ONLY)):
            chunk = train_module.make_train_chunk(mqn, config, 1, options=options)
            texts[label] = chunk.lower(state, data, jax.random.PRNGKey(1)).compile().as_text()
    # YNNPACK takes the reductions (LayerNorm statistics) into its fusions by default
    assert texts["dots only"].count("__ynn_fusion") < texts["default"].count("__ynn_fusion")
