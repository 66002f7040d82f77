"""`mqncqr bench`: the FLOP count of one update and the JSON row of a case (no timings
asserted: speed is measured by the benchmark, not by tests)."""

from __future__ import annotations

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mqncqr import bench
from mqncqr.algos import get_algorithm
from mqncqr.fast import CPU, PLAIN, cost, reads
from mqncqr.fast import mqn_cqr as fast_mqn_cqr


def test_update_flops_counts_one_update_exactly():
    """A fake update doing one [B, K] x [K, M] matmul: 2 B K M FLOP, whatever the scan does."""
    b, k, m = 64, 48, 32
    algo = types.SimpleNamespace(update=lambda config, state, batch, key: (
        state, {"out": jnp.sum(batch @ state)}))
    flops = cost.update_flops(algo, None, jnp.ones((k, m)), jnp.ones((b, k)),
                               jax.random.PRNGKey(0))
    assert 2 * b * k * m <= flops <= 2 * b * k * m + 2 * b * m  # plus the sum


def test_bench_case_row_has_the_spec7_keys_and_counts_seed_updates():
    case = bench.Case("bc", (("actor_hidden", 16), ("batch_size", 32)), seeds=2)
    row = bench.bench_case("tiny-bc-2seeds", case, scan_steps=2, repeats=3, data_size=500)
    assert {"name", "updates_per_s", "gflop_per_update", "achieved_gflops", "peak_memory_mb",
            "config"} <= set(row)
    assert row["seeds"] == 2 and row["updates_per_s"] > 0
    # every timed call is reported; the overall rate (all updates over all the calls' time)
    # lies between the slowest and the fastest call's
    calls = row["call_updates_per_s"]
    assert len(calls) == 3
    assert min(calls) * (1 - 1e-9) <= row["updates_per_s"] <= max(calls) * (1 + 1e-9)
    # two dense layers of 16 and the heads on 32 rows: forward + backward is tens of kFLOP
    assert 1e-6 < row["gflop_per_update"] < 1e-3
    assert row["config"]["actor_hidden"] == 16


def test_every_case_builds_a_valid_config():
    from mqncqr.algos import get_algorithm

    assert set(bench.ALL_CASES) | set(bench.TOO_LARGE_FOR_CPU) | set(
        bench.RUN_ALONE) == set(bench.CASES)
    assert all(bench.CASES[name].batch_devices == 8 for name in bench.RUN_ALONE)
    assert max(bench.CASES[name].batch_devices for name in bench.ALL_CASES) <= 4
    # the headline cases (`mqncqr bench` alone): one device each, from --all's list
    assert set(bench.HEADLINE_CASES) <= set(bench.ALL_CASES)
    assert all(bench.CASES[name].batch_devices == 1 for name in bench.HEADLINE_CASES)
    for name in bench.CASES:
        case = bench.CASES[name]
        config = get_algorithm(case.algo).default_config()
        dataclasses.replace(config, **dict(case.overrides)).validate()
    assert {"mqn-cqr-cql", "mqn-cqr-cql-fast", "mqn-cqr-paper", "sac"} <= set(bench.CASES)


def test_a_task_case_runs_the_task_s_config_on_data_of_its_sizes():
    from mqncqr.algos import get_algorithm
    from mqncqr.tasks import get_task

    task = get_task("pointmass")
    case = dataclasses.replace(bench.CASES["mqn-cqr-pointmass"], overrides=(("hidden", 8),))
    algo, config, state, data = bench.setup(case, data_size=50)
    expected = dataclasses.replace(task.configure(get_algorithm("mqn-cqr").default_config()),
                                   hidden=8)  # the case's overrides on top of the task's
    assert config == expected and config.n_quantiles != get_algorithm(
        "mqn-cqr").default_config().n_quantiles
    env = task.make_env()
    assert data.obs.shape == (50, env.obs_dim) and data.actions.shape == (50, env.act_dim)
    assert data.next_obs.shape == data.obs.shape
    hopper = bench.setup(bench.CASES["sac"], data_size=50)[3]
    assert hopper.obs.shape == (50, bench.HOPPER["obs_dim"])


def test_by_fraction_flops_matches_the_third_layer_of_the_full_set_program():
    """The loop's correction is built from one fraction's third-layer matmul; XLA's count of
    the full-set penalty (forward + backward) must be about 3 N of them (the third layer
    dominates at this width), and the correction follows 3 V - 3 N."""
    from mqncqr.algos import mqn_cqr
    from mqncqr.fractions import sample_fractions

    config = mqn_cqr.MQNCQRConfig(**dict(bench.RELEASED_MQN), hidden=128, embed_dim=8,
                                  n_quantiles=8, batch_size=8, num_penalty_actions=2)
    critic = config.critic_net
    params = critic.init(jax.random.PRNGKey(0), 3, 2)
    obs, ood = jnp.ones((8, 3)), jnp.zeros((8, 6, 2))
    pred = sample_fractions("iqn", jax.random.PRNGKey(1), 8, 8)
    fractions, index = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(2), pred, (8, 6))
    grad = jax.grad(lambda p: jnp.sum(critic.quantiles(
        p, obs[:, None, :], ood, fractions)[..., index]))
    analysis = jax.jit(grad).lower(params).cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
    column = 2 * 2 * 8 * 6 * 128**2  # what by_fraction_flops charges per fraction
    assert 3 * 8 * column <= analysis["flops"] <= 1.5 * 3 * 8 * column
    assert cost.by_fraction_flops(config, PLAIN) == 0.0
    assert cost.by_fraction_flops(config) == column * 3 * (4.5 - 8)  # `auto` counts as `cpu`
    width = dataclasses.replace(config, anchor="median", gap_weight="width", grid_size=8)
    assert cost.by_fraction_flops(width) == 0.0
    assert cost.by_fraction_flops(dataclasses.replace(config, anchor="median")) is None
    # the `paper` penalty under `count` is read in the prediction's pass: no loop to count
    paper = dataclasses.replace(config, penalty="paper")
    assert cost.by_fraction_flops(paper) == 0.0
    looped = dataclasses.replace(CPU, penalty_in_prediction=False)
    assert cost.by_fraction_flops(paper, looped) == column / 6 * 3 * (4.5 - 8)  # 1 action


@pytest.mark.parametrize("devices,group", [(1, 32), (8, 4)])
def test_window_flops_follow_the_binomial_law_of_the_cells_below_eta(devices, group):
    """The actor's low-tail window: with sorted uniform fractions the cells below eta in one
    state are Binomial(K, eta), and a block of g states needs the first max(1, max count)
    columns (the bottom anchor), rounded up to a size of K/8, K/4, K/2 or K. The estimate
    must match that closed form, for blocks of 32 states (one device) and of 4 (8 devices);
    nothing is charged where the window is not used."""
    from scipy.stats import binom

    from mqncqr.algos import mqn_cqr

    k, eta = 32, 0.1
    config = mqn_cqr.MQNCQRConfig(**dict(bench.RELEASED_MQN), risk="cvar:0.1",
                                  fraction_scheme="uniform", n_risk_quantiles=k)
    cdf = binom.cdf(range(k + 1), k, eta) ** group  # P(max count <= m)
    p_max = cdf - np.concatenate([[0.0], cdf[:-1]])  # P(max count = m)
    sizes = (4, 8, 16, 32)
    mean_size = sum(p * next(s for s in sizes if s >= max(1, m)) for m, p in enumerate(p_max))
    per_fraction = 2.0 * 2 * 256 * (2 * 256**2 + 64 * 256)
    estimate = cost.window_flops(config, devices, draws=4096)
    assert estimate == pytest.approx(per_fraction * (mean_size - k), rel=0.02)
    for spec in ("neutral", "cvar:0.5"):
        assert cost.window_flops(dataclasses.replace(config, risk=spec), devices) == 0.0
    assert cost.window_flops(config, devices, plan=PLAIN) == 0.0


def test_window_flops_charge_what_xla_counts_per_fraction_of_the_actor_s_pass():
    """Per fraction of the whole set, the actor's pass (forward and the actions' gradient)
    costs about what `window_flops` charges for each skipped one (XLA's count, width 256)."""
    from mqncqr.algos import mqn_cqr
    from mqncqr.fractions import sample_fractions

    config = mqn_cqr.MQNCQRConfig(**dict(bench.RELEASED_MQN), n_risk_quantiles=8, batch_size=8)
    critic = config.critic_net
    params = critic.init(jax.random.PRNGKey(0), 3, 2)
    fractions = sample_fractions("iqn", jax.random.PRNGKey(1), 8, 8)
    grad = jax.grad(lambda a: jnp.sum(critic.quantiles(params, jnp.ones((8, 3)), a, fractions)
                                      * fractions.weights))
    analysis = jax.jit(grad).lower(jnp.zeros((8, 2))).cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
    per_fraction = 2.0 * 2 * 8 * (2 * 256**2 + 64 * 256)
    assert 8 * per_fraction <= analysis["flops"] <= 1.3 * 8 * per_fraction


def test_penalty_window_flops_follow_the_uniform_index():
    """The `paper` penalty's window under the bottom anchor: index k, uniform on 0..N-1, needs
    the first k + 1 fractions, rounded up to a multiple of N/8; the estimate must match that
    mean (18 of 32), and charge nothing where the window is not used. Under the median anchor
    the window is at most the set and at least N/8 of it."""
    from mqncqr.algos import mqn_cqr

    n = 32
    config = mqn_cqr.MQNCQRConfig(**dict(bench.RELEASED_MQN), penalty="paper", n_quantiles=n)
    mean_size = np.mean([-(-(k + 1) // 4) * 4 for k in range(n)])
    assert mean_size == 18.0
    per_fraction = 3 * 2 * 2 * 256 * (256**2 + 256)
    assert cost.penalty_window_fraction_flops(config) == per_fraction
    estimate = cost.penalty_window_flops(config, draws=4096)
    assert estimate == pytest.approx(per_fraction * (mean_size - n), rel=0.03)
    for off in (dict(penalty="cql"), dict(gap_weight="width")):
        assert cost.penalty_window_flops(dataclasses.replace(config, **off)) == 0.0
    for off in (dict(penalty_window=False), dict(penalty_in_prediction=False)):
        plan = dataclasses.replace(CPU, **off)
        assert cost.penalty_window_flops(config, plan=plan) == 0.0
    median = cost.penalty_window_flops(dataclasses.replace(config, anchor="median"), draws=256)
    assert per_fraction * (4 - n) <= median < 0


def test_penalty_window_flops_charge_what_xla_counts_per_fraction_of_the_window():
    """Per fraction of the window, the penalty action's rows in the prediction's pass, with
    their parameter gradients, cost what `penalty_window_flops` charges for each skipped
    one: XLA's count of two window sizes, 8 fractions apart (width 512, where the matmuls
    dominate)."""
    from mqncqr.algos import mqn_cqr
    from mqncqr.fractions import sample_fractions

    config = mqn_cqr.MQNCQRConfig(**dict(bench.RELEASED_MQN), penalty="paper", hidden=512,
                                  embed_dim=8, n_quantiles=16, batch_size=8)
    critic = config.critic_net
    params = critic.init(jax.random.PRNGKey(0), 3, 2)
    obs, act, others = jnp.ones((8, 3)), jnp.zeros((8, 2)), jnp.zeros((8, 1, 2))
    tau = sample_fractions("iqn", jax.random.PRNGKey(1), 8, 16).tau
    c = critic.offset_weights(tau, 3)

    def flops(size):
        grad = jax.grad(lambda p: sum(jnp.sum(z) for z in reads.quantiles_and_read(
            critic, p, obs, act, others, tau, c, 0, size)))
        analysis = jax.jit(grad).lower(params).cost_analysis()
        return (analysis[0] if isinstance(analysis, list | tuple) else analysis)["flops"]

    charged = cost.penalty_window_fraction_flops(config)
    assert 8 * charged <= flops(16) - flops(8) <= 1.1 * 8 * charged


def test_the_by_fraction_gaps_run_three_third_layer_passes_per_fraction():
    """XLA's count of the compiled by-fraction gaps, whose loop bodies it counts once: the
    forward loop's third-layer matmul and the backward loop's two (the forward's outputs are
    kept, so the backward's recomputed forward is dead code): 3 of one fraction's matmuls and
    a little more, where recomputing would make it 4. At width 512 the matmuls dominate."""
    from mqncqr.algos import mqn_cqr
    from mqncqr.fractions import sample_fractions

    config = mqn_cqr.MQNCQRConfig(**dict(bench.RELEASED_MQN), hidden=512, embed_dim=8,
                                  n_quantiles=4, batch_size=8, num_penalty_actions=2)
    critic = config.critic_net
    params = critic.init(jax.random.PRNGKey(0), 3, 2)
    obs, ood, log_q = jnp.ones((8, 3)), jnp.zeros((8, 6, 2)), jnp.zeros((8, 6))
    pred = sample_fractions("iqn", jax.random.PRNGKey(1), 8, 4)
    fractions, index = mqn_cqr.penalty_fraction(config, jax.random.PRNGKey(2), pred, (8, 6))
    grad = jax.grad(lambda p: jnp.sum(fast_mqn_cqr.penalty_ood_terms(
        config, CPU, critic, p, obs, ood, log_q, fractions, index)))
    analysis = jax.jit(grad).lower(params).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
    column = 2 * 2 * 8 * 6 * 512**2
    assert 3 * column <= analysis["flops"] <= 3.5 * column


def test_compiled_ms_runs_one_warm_up_then_repeats_times_rounds_calls():
    calls = []

    def fn(x):
        jax.debug.callback(lambda: calls.append(1))
        return x + 1

    ms = bench.compiled_ms(fn, (jnp.ones(3),), repeats=3, rounds=2)
    jax.effects_barrier()
    assert len(calls) == 1 + 3 * 2
    assert ms > 0


def test_paired_ms_alternates_the_programs_after_warming_each_up():
    order = []

    def program(label):
        def fn(x):
            jax.debug.callback(lambda: order.append(label))
            return x + 1
        return jax.jit(fn), (jnp.ones(3),)

    timings = bench.paired_ms({"a": program("a"), "b": program("b")}, calls=3)
    jax.effects_barrier()
    assert order == ["a", "b"] + ["a", "b"] * 3  # one warm-up each, then alternation
    for timing in timings.values():
        assert len(timing["calls_ms"]) == 3
        assert timing["median_ms"] == sorted(timing["calls_ms"])[1]


def test_memory_bandwidth_counts_the_bytes_read_and_written(monkeypatch):
    seen = {}

    def fake_ms(fn, args, repeats, rounds):
        seen["out"] = fn(*args)
        return 2.0

    monkeypatch.setattr(bench, "compiled_ms", fake_ms)
    # 4 passes over 8 MB, each reading and writing 8 MB, in 2 ms
    assert bench.memory_bandwidth(8, passes=4) == pytest.approx(4 * 2 * 8 * 2**20 / 1e9 / 2e-3)
    assert float(seen["out"][0]) == pytest.approx(1.0001**4)  # the passes did run


def test_machine_records_the_cpu_model(tmp_path):
    """The model name from a cpuinfo file (the first processor's), and what `platform`
    knows when there is none; `machine()` carries it."""
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Example CPU 9000 @ 3.0GHz\nflags\t: avx\n"
                    "processor\t: 1\nmodel name\t: Other\n")
    assert bench.cpu_model(str(info)) == "Example CPU 9000 @ 3.0GHz"
    assert bench.cpu_model(str(tmp_path / "missing")) == bench.platform.processor()
    assert bench.machine()["cpu_model"] == bench.cpu_model()


def test_machine_records_the_xla_flags_a_run_was_made_with(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_example=1")
    assert bench.machine()["xla_flags"] == "--xla_cpu_example=1"
    monkeypatch.delenv("XLA_FLAGS")
    assert bench.machine()["xla_flags"] == ""


def test_matmul_flops_counts_every_dot_of_a_jaxpr():
    b, k, m, length = 3, 5, 7, 4
    x, w = jnp.ones((b, k)), jnp.ones((k, m))
    count = lambda f, *a: cost.matmul_flops(jax.make_jaxpr(f)(*a).jaxpr)  # noqa: E731
    assert count(lambda x, w: x @ w, x, w) == 2 * b * k * m
    assert count(lambda x: jnp.einsum("bij,bjk->bik", x, x), jnp.ones((2, 3, 3))) == 2 * 2 * 27
    scanned = lambda x, w: jax.lax.scan(lambda c, _: (c @ w[:, :k], None), x, None,  # noqa: E731
                                        length=length)[0]
    assert count(scanned, x, jnp.ones((k, k))) == length * 2 * b * k * k
    branches = lambda p, x, w: jax.lax.cond(p, lambda: (x @ w) @ w.T, lambda: x @ jnp.eye(k))  # noqa: E731
    assert count(branches, True, x, w) == 2 * b * k * m + 2 * b * m * k  # the larger branch
    # a gradient: the forward product (kept in the jaxpr) and the weight gradient's
    assert count(lambda x, w: jax.grad(lambda w: jnp.sum(x @ w))(w), x, w) == 2 * 2 * b * k * m


def test_update_matmul_flops_is_most_of_xla_s_count():
    algo = get_algorithm("mqn-cqr")
    config = dataclasses.replace(algo.default_config(), hidden=32, embed_dim=8,
                                 actor_hidden=32, n_quantiles=8, n_target_quantiles=8,
                                 n_risk_quantiles=8, batch_size=16, num_penalty_actions=2)
    state = algo.init(config, 3, 2, jax.random.PRNGKey(0))
    batch = jax.tree.map(lambda x: x[:16], bench.random_data(64, 3, 2))
    xla = cost.expected_update_flops(algo, config, state, batch)[1]
    matmuls = cost.update_matmul_flops(algo, config, 3, 2)
    assert 0.5 * xla <= matmuls <= xla  # the matmuls, without the elementwise ops
