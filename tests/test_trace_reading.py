"""mqncqr.trace_reading: the HLO and trace reading behind scripts/trace_update.py's profile."""

from __future__ import annotations

import collections
import re

import jax
import jax.numpy as jnp
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mqncqr import trace_reading
from mqncqr.algos import mqn_cqr


@pytest.mark.parametrize("m, k, n", [(8, 16, 4), (32, 3, 64)])
def test_dot_flops_of_a_compiled_matmul_is_two_m_k_n(m, k, n):
    x, w = jnp.ones((m, k)), jnp.ones((k, n))
    hlo = jax.jit(lambda x, w: x @ w).lower(x, w).compile().as_text()
    assert trace_reading.dot_flops(hlo, trace_reading.f32_shapes(hlo)) == 2 * m * k * n


def test_each_op_reads_the_computation_it_calls():
    """An op that calls a computation (a fusion) gets its body, where its fused matmuls are:
    over the entry computation's ops, the matmul of tanh(x @ w) * 2 counts once."""
    m, k, n = 8, 16, 4
    hlo = jax.jit(lambda x, w: jnp.tanh(x @ w) * 2).lower(
        jnp.ones((m, k)), jnp.ones((k, n))).compile().as_text()
    ops, shapes = trace_reading.instructions(hlo), trace_reading.f32_shapes(hlo)
    assert any(body for _, body in ops.values())  # the matmul's fusion at least
    for line, body in ops.values():
        assert bool(body) == ("calls=" in line), line
    entry = re.findall(r"^\s*(?:ROOT )?%([\w.\-]+) = ", hlo[hlo.index("\nENTRY"):], re.M)
    assert sum(trace_reading.dot_flops(body or line, shapes)
               for line, body in (ops[name] for name in entry)) == 2 * m * k * n


@pytest.mark.parametrize("op_name, expected", [
    ("while/body/closed_call/td_target/vmap(MQNCritic)/Dense_2/dot_general",
     ("td_target", "forward")),
    ("while/body/transpose(jvp(penalty))/while/body/mul", ("penalty", "backward")),
    ("while/body/jvp(prediction)/vmap(MQNCritic)/add", ("prediction", "forward")),
    ("while/body/adam/mul", ("other", "forward")),
])
def test_pass_of_reads_the_named_scope_and_the_direction(op_name, expected):
    assert trace_reading.pass_of(op_name) == expected


def test_every_pass_of_the_update_carries_its_named_scope():
    """The scopes the trace groups by are in the compiled update's op names."""
    config = mqn_cqr.MQNCQRConfig(hidden=16, embed_dim=8, actor_hidden=16, n_quantiles=4,
                                  n_target_quantiles=4, n_risk_quantiles=4, batch_size=8,
                                  num_penalty_actions=2, diagnostics_batch=4)
    state = jax.eval_shape(lambda k: mqn_cqr.init(config, 3, 2, k), jax.random.PRNGKey(0))
    batch = mqn_cqr.Batch(jnp.ones((8, 3)), jnp.zeros((8, 2)), jnp.zeros(8), jnp.ones((8, 3)),
                          jnp.zeros(8))
    hlo = jax.jit(lambda s, b, k: mqn_cqr.update(config, s, b, k)).lower(
        state, batch, jax.random.PRNGKey(1)).as_text(debug_info=True)  # op names kept
    for scope in trace_reading.PASSES:
        assert f"{scope}/" in hlo or f"({scope})" in hlo, scope


@given(st.lists(st.tuples(st.integers(0, 40), st.integers(1, 10)), min_size=1, max_size=8))
def test_concurrency_is_the_share_of_time_with_n_ops_running(starts_and_lengths):
    """Against counting the running ops at every unit of time (integer spans)."""
    spans = [(start, start + length) for start, length in starts_and_lengths]
    first, last = min(s for s, _ in spans), max(e for _, e in spans)
    counts = collections.Counter(sum(s <= t < e for s, e in spans) for t in range(first, last))
    expected = {str(n): c / (last - first) for n, c in counts.items()}
    got = trace_reading.concurrency(spans)
    assert set(got) == set(expected) and abs(sum(got.values()) - 1) < 1e-12
    for n, share in expected.items():
        assert got[n] == pytest.approx(share)


@pytest.mark.parametrize("name, work", [
    ("while.1558", False), ("conditional.3", False), ("Rendezvous", False),
    ("Wait: pending_threads=1/2", False), ("all-reduce.222", False),
    ("collective-permute.176", False), ("ynn_fusion.29", True), ("dot.521", True),
    ("cosine_bitcast_fusion.1", True), ("while_fusion", True)])
def test_not_work_leaves_out_containers_and_waits(name, work):
    assert (trace_reading.NOT_WORK.search(name) is None) == work
