"""Critics and actor (docs/algorithm.md#the-critics): non-crossing, the triangular sums, reading
fractions."""

from __future__ import annotations

import functools
import itertools
import unittest.mock

import flax.linen as nn
import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ACT_DIM as ACT
from conftest import OBS_DIM as OBS
from conftest import random_params, tiny_critic
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.stats import norm

from mqncqr import networks
from mqncqr.diagnostics import crossing_ratio
from mqncqr.fast import reads
from mqncqr.fast.reads import weighted_column_sum
from mqncqr.fractions import Fractions, fixed_fractions, sample_fractions, scale_fractions
from mqncqr.networks import (
    ANCHORS,
    GAP_WEIGHTS,
    NONNEGS,
    Critic,
    TanhGaussianActor,
    mqn_offsets,
    tanh_gaussian_log_prob,
    tanh_gaussian_sample,
)

B, N = 32, 32
C = 32.0
COMBOS = list(itertools.product(ANCHORS, GAP_WEIGHTS, NONNEGS))
SEEDS = st.integers(0, 2**31 - 1)


def _critic(**kw) -> Critic:
    return tiny_critic(**{"gap_scale": C, **kw})


def _one(params):
    """The first member of a twin parameter tree, keeping the ensemble axis."""
    return jax.tree.map(lambda p: p[:1], params)


def _perturb(params, rng, scale):
    return jax.tree.map(
        lambda p: p + scale * rng.standard_normal(p.shape).astype(np.float32), params)


@jax.jit
def _read_all_combos(params, obs, act, tau):
    """Z of every MQN configuration on a full sorted set and (width) as a partial set.

    One compiled program for all eight configurations (compiling is the slow part).
    """
    out = {}
    ones = jnp.ones_like(tau)
    for combo in COMBOS:
        critic = _critic(kind="mqn", anchor=combo[0], gap_weight=combo[1], nonneg=combo[2])
        out[combo, "full"] = critic.quantiles(params, obs, act, Fractions(tau, ones, True))
        if combo[1] == "width":
            out[combo, "partial"] = critic.quantiles(params, obs, act,
                                                     Fractions(tau, ones, False))
    return out


def _draw_fractions(data, kind, seed):
    if kind == "arbitrary":
        raw = data.draw(hnp.arrays(np.float64, (B, N), elements=st.one_of(
            st.floats(0.0, 1.0), st.sampled_from([0.0, 0.5, 1e-7, 1.0 - 1e-7]))))
        return np.sort(raw.astype(np.float32), axis=-1)
    key = jax.random.key(seed, impl="unsafe_rbg")  # cheap to compile; any key will do
    return np.asarray(sample_fractions(kind, key, B, N).tau)


# ---------------------------------------------------------------------------------------------
# 1. non-crossing for every parameter value and input
# ---------------------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(
    seed=SEEDS,
    scale=st.one_of(st.sampled_from([0.0, 1.0, 10.0, 100.0]), st.floats(0.0, 50.0)),
    input_scale=st.sampled_from([0.1, 1.0, 100.0]),
    kind=st.sampled_from(["iqn", "uniform", "fixed", "arbitrary"]),
    data=st.data(),
)
def test_mqn_is_non_decreasing_for_any_params_and_inputs(mqn_params, seed, scale, input_scale,
                                                         kind, data):
    rng = np.random.default_rng(seed)
    params = _perturb(_one(mqn_params), rng, scale)
    obs = (input_scale * rng.standard_normal((B, OBS))).astype(np.float32)
    act = (input_scale * rng.standard_normal((B, ACT))).astype(np.float32)
    tau = _draw_fractions(data, kind, seed)
    readings = _read_all_combos(params, obs, act, tau)
    assert len(readings) == 12
    for name, z in readings.items():
        z = np.asarray(z)
        assert z.shape == (1, B, N)
        assert np.all(np.isfinite(z)), name
        assert np.all(z[..., 1:] >= z[..., :-1]), name  # NaN-safe: NaN fails the comparison
        assert float(crossing_ratio(z)) == 0.0


@jax.jit
def _iqn_readings(params, obs, act):
    critic = _critic(kind="iqn")
    fixed = fixed_fractions(obs.shape[0], N)
    lone = Fractions(fixed.tau[:, 3:4], fixed.widths[:, 3:4], full=False)
    return critic.quantiles(params, obs, act, fixed), critic.quantiles(params, obs, act, lone)


def test_iqn_crosses_at_random_init_but_mqn_never_does(mqn_params, iqn_params):
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((B, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (B, ACT)).astype(np.float32)
    z_iqn, z_lone = (np.asarray(z) for z in _iqn_readings(iqn_params, obs, act))
    ratio = float(crossing_ratio(z_iqn))
    # crossing_ratio is the share of adjacent decreasing pairs (NumPy reference)
    assert ratio == pytest.approx(np.mean(z_iqn[..., 1:] < z_iqn[..., :-1]), abs=1e-6)
    assert ratio > 0.0
    # an IQN quantile is a function of tau alone: a lone fraction reads the same value
    np.testing.assert_allclose(z_lone[..., 0], z_iqn[..., 3], rtol=1e-5, atol=1e-5)
    fixed = np.asarray(fixed_fractions(B, N).tau)
    for name, z in _read_all_combos(_one(mqn_params), obs, act, fixed).items():
        assert float(crossing_ratio(z)) == 0.0, name


@jax.jit
def _all_offsets(gaps, tau):
    return {(a, g): mqn_offsets(gaps, tau, a, g, C)
            for a, g in itertools.product(ANCHORS, GAP_WEIGHTS)}


@settings(max_examples=30, deadline=None)
@given(n=st.sampled_from([1, 5, 12]), data=st.data())
def test_mqn_offsets_non_decreasing_for_any_non_negative_gaps(n, data):
    tau = np.sort(data.draw(hnp.arrays(np.float32, (2, n), elements=st.one_of(
        st.floats(0.0, 1.0, width=32), st.just(np.float32(0.5))))), axis=-1)
    gaps = data.draw(hnp.arrays(np.float32, (2, n), elements=st.one_of(
        st.floats(0.0, 1e6, width=32), st.just(np.float32(0.0)))))
    for name, off in _all_offsets(gaps, tau).items():
        off = np.asarray(off)
        assert np.all(np.isfinite(off))
        assert np.all(off[..., 1:] >= off[..., :-1]), name


# ---------------------------------------------------------------------------------------------
# the fraction embedding cos(pi i tau) (eq. 14's phi)
# ---------------------------------------------------------------------------------------------

_embedding = jax.jit(networks.cosine_embedding, static_argnums=1)


@settings(max_examples=40, deadline=None)
@given(tau=hnp.arrays(np.float32, st.integers(1, 300),
                      elements=st.floats(0.0, 1.0, width=32)),
       embed_dim=st.sampled_from([1, 7, 64, 128]))
def test_cosine_embedding_is_the_cosine_within_the_rounding_of_i_tau(tau, embed_dim):
    got = np.asarray(_embedding(jnp.asarray(tau), embed_dim), np.float64)
    i = np.arange(1, embed_dim + 1)
    exact = np.cos(np.pi * i * tau.astype(np.float64)[:, None])  # [n, E]
    assert got.shape == (tau.shape[0], embed_dim)
    # float32 rounds x = i tau to half an ulp, x 2^-24 at most; pi times that, plus a few
    # ulps of the polynomial. jnp.cos(pi * i * tau) is off by about twice the first part.
    bound = np.pi * i * 2.0**-24 + 1e-6  # [E]
    assert np.all(np.abs(got - exact) <= bound), np.abs(got - exact).max()


def test_cosine_embedding_is_exact_where_the_cosine_is_plus_or_minus_one():
    i = np.arange(1, 65)
    got = np.asarray(_embedding(jnp.asarray([0.0, 1.0, 0.5], jnp.float32), 64))  # [3, 64]
    np.testing.assert_array_equal(got[0], np.ones(64))
    np.testing.assert_array_equal(got[1], (-1.0) ** i)  # x = i exactly: y = 0
    np.testing.assert_array_equal(got[2, 1::2], (-1.0) ** (i[1::2] // 2))  # i even
    np.testing.assert_allclose(got[2, 0::2], 0.0, atol=1e-6)  # cos(pi i / 2), i odd


# ---------------------------------------------------------------------------------------------
# 3. mqn_offsets against explicit loops of the formulas of docs/algorithm.md#the-critics
# ---------------------------------------------------------------------------------------------


def _offsets_reference(gaps, tau, anchor, gap_weight, scale):
    """The MQN offsets with loops, for one row of distinct sorted fractions (float64)."""
    n = len(tau)
    c = np.zeros(n)
    for j in range(n):
        if gap_weight == "count":
            c[j] = 1.0 / (10 * n)
        elif anchor == "bottom":  # first difference from the anchor 0
            c[j] = scale * (tau[j] - (tau[j - 1] if j > 0 else 0.0))
        elif tau[j] >= 0.5:  # median, above: spacing to the previous fraction, from 0.5
            c[j] = scale * (tau[j] - max(tau[j - 1] if j > 0 else 0.5, 0.5))
        else:  # median, below: spacing to the next fraction, up to 0.5
            c[j] = scale * (min(tau[j + 1] if j < n - 1 else 0.5, 0.5) - tau[j])
    out = np.zeros(n)
    for k in range(n):
        if anchor == "bottom":
            out[k] = sum(c[j] * gaps[j] for j in range(n) if j <= k)
        elif tau[k] >= 0.5:
            out[k] = sum(c[j] * gaps[j] for j in range(n) if 0.5 <= tau[j] <= tau[k])
        else:
            out[k] = -sum(c[j] * gaps[j] for j in range(n) if tau[k] <= tau[j] < 0.5)
    return out, c


@settings(max_examples=30, deadline=None)
@given(n=st.sampled_from([1, 5, 12]), data=st.data())
def test_mqn_offsets_match_loop_reference(n, data):
    lo, hi = float(np.float32(1e-4)), float(np.float32(1 - 1e-4))
    tau = np.sort(data.draw(hnp.arrays(np.float32, (2, n), elements=st.one_of(
        st.floats(lo, hi, width=32), st.just(np.float32(0.5))))), axis=-1)
    assume(all(len(np.unique(row)) == n for row in tau))  # the formulas assume distinct fractions
    gaps = data.draw(hnp.arrays(np.float32, (2, n), elements=st.floats(0.0, 100.0, width=32)))
    for (anchor, gap_weight), got in _all_offsets(gaps, tau).items():
        got = np.asarray(got)
        for b in range(2):
            ref, c = _offsets_reference(gaps[b].astype(np.float64), tau[b].astype(np.float64),
                                        anchor, gap_weight, C)
            assert np.all(c >= 0)
            tol = 1e-5 * (np.sum(c * gaps[b]) + 1.0)
            np.testing.assert_allclose(got[b], ref, atol=tol, err_msg=f"{anchor} {gap_weight}")


def test_width_offsets_are_riemann_sums_of_the_integral_from_the_anchor():
    """gaps g_j = f(tau_j): offsets -> C * integral_{anchor}^{tau} f, error <= C h TV(f)."""
    f = lambda u: 1.0 + np.sin(5.0 * u)  # noqa: E731, f >= 0
    antiderivative = lambda u: u - np.cos(5.0 * u) / 5.0  # noqa: E731
    total_variation = 5.0  # integral of |f'| over (0, 1) is below 5
    errors = {}
    for n in (12, 1024):
        tau = np.sort(np.random.default_rng(n).uniform(size=(2, n)), -1).astype(np.float32)
        h = np.max(np.diff(np.concatenate([np.zeros((2, 1)), tau, np.ones((2, 1))], -1)))
        offsets = _all_offsets(f(tau).astype(np.float32), tau)
        for anchor, start in (("bottom", 0.0), ("median", 0.5)):
            off = np.asarray(offsets[anchor, "width"])
            exact = C * (antiderivative(tau.astype(np.float64)) - antiderivative(start))
            err = np.max(np.abs(off - exact))
            assert err <= C * h * total_variation + 1e-4 * C, (anchor, n)
            errors[anchor, n] = err
    for anchor in ANCHORS:  # the quadrature converges as the set gets denser
        assert errors[anchor, 1024] < errors[anchor, 12] / 10


def test_count_offsets_depend_on_the_set_size():
    """Under count each gap weighs 1/(10N), so a quantile depends on N: it needs a full set."""
    tau = np.tile(np.linspace(0.05, 0.95, 12, dtype=np.float32), (2, 1))
    for n in (5, 12):
        off = np.asarray(_all_offsets(np.ones((2, n), np.float32), tau[:, :n])["bottom", "count"])
        np.testing.assert_allclose(off[0], np.arange(1, n + 1) / (10 * n), rtol=1e-5)


def test_unknown_options_raise():
    tau = jnp.full((1, 3), 0.5)
    with pytest.raises(ValueError):
        mqn_offsets(tau, tau, "top", "width", C)
    with pytest.raises(ValueError):
        mqn_offsets(tau, tau, "median", "area", C)
    with pytest.raises(ValueError):
        _critic(kind="foo").module  # noqa: B018
    with pytest.raises(ValueError):
        jax.eval_shape(lambda k: _critic(nonneg="abs").init(k, OBS, ACT), jax.random.PRNGKey(0))


# ---------------------------------------------------------------------------------------------
# 2. width: Z at a fraction does not depend on the set it is read in
# ---------------------------------------------------------------------------------------------

_DENSE = 2048
_IDX = np.array([10, 300, 1023, 1024, 1500, 2040])
_T = ((_IDX + 0.5) / _DENSE).astype(np.float32)
_GRIDS = (8, 64, 512)


@functools.partial(jax.jit, static_argnums=0)
def _width_readings_jit(anchor, params, obs, act, other):
    batch = obs.shape[0]
    base = _critic(anchor=anchor)
    out = {"dense": base.quantiles(params, obs, act, fixed_fractions(batch, _DENSE))[0],
           "other": base.quantiles(params, obs, act,
                                   Fractions(other, jnp.ones_like(other), True))[0]}
    lone = jnp.broadcast_to(jnp.asarray(_T)[None, :, None], (batch, len(_T), 1))
    together = jnp.broadcast_to(jnp.asarray(_T), (batch, len(_T)))
    for grid in _GRIDS:  # each fraction alone, read through the grid from the anchor
        critic = _critic(anchor=anchor, grid_size=grid)
        out[f"lone{grid}"] = critic.quantiles(
            params, obs[:, None], act[:, None], Fractions(lone, jnp.ones_like(lone), False))[0]
    # all of them together as one partial set
    out["together"] = _critic(anchor=anchor, grid_size=512).quantiles(
        params, obs, act, Fractions(together, jnp.ones_like(together), False))[0]
    return out


@functools.cache
def _width_readings(anchor):
    rng = np.random.default_rng(5)
    obs = rng.standard_normal((8, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (8, ACT)).astype(np.float32)
    params = random_params(_critic(anchor=anchor), seed=11, ensemble=1)
    # another full sorted set: random fractions plus the queries, same size as the dense set
    other = np.sort(np.concatenate([rng.uniform(size=(8, _DENSE - len(_T))).astype(np.float32),
                                    np.broadcast_to(_T, (8, len(_T)))], -1), -1)
    out = {k: np.asarray(v) for k, v in _width_readings_jit(anchor, params, obs, act,
                                                            other).items()}
    pos = np.stack([np.searchsorted(row, _T) for row in other])
    out["other"] = np.take_along_axis(out["other"], pos, -1)
    for grid in _GRIDS:
        out[f"lone{grid}"] = out[f"lone{grid}"][..., 0]
    return out


@pytest.mark.parametrize("anchor", ANCHORS)
def test_width_quantile_is_independent_of_the_fraction_set(anchor):
    r = _width_readings(anchor)
    ref = r["dense"][:, _IDX]
    spread = (r["dense"].max(-1) - r["dense"].min(-1))[:, None]  # quantile scale per input
    assert np.all(spread > 1.0)  # not vacuous: the quantiles do vary with tau
    for name in ("lone512", "together", "other"):
        err = np.abs(r[name] - ref)
        assert np.all(err <= 2e-3 * spread), (name, np.max(err / spread))


@pytest.mark.parametrize("anchor", ANCHORS)
def test_width_single_fraction_converges_with_the_grid(anchor):
    r = _width_readings(anchor)
    ref = r["dense"][:, _IDX]
    errors = [np.max(np.abs(r[f"lone{grid}"] - ref)) for grid in _GRIDS]
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < errors[0] / 20, errors


# ---------------------------------------------------------------------------------------------
# 6. count can only be read inside a full set
# ---------------------------------------------------------------------------------------------


def test_count_refuses_partial_sets(mqn_params):
    rng = np.random.default_rng(7)
    obs = rng.standard_normal((2, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (2, ACT)).astype(np.float32)
    fr = fixed_fractions(2, 8)
    part = scale_fractions(fr, 0.1)
    assert not part.full
    for anchor in ANCHORS:
        critic = _critic(anchor=anchor, gap_weight="count")
        with pytest.raises(ValueError):
            critic.quantiles(mqn_params, obs, act, part)
        with pytest.raises(ValueError):
            critic.quantiles(mqn_params, obs, act,
                             Fractions(fr.tau[:, :1], fr.widths[:, :1], False))


@jax.jit
def _ensemble_readings(params, obs, act):
    critic = _critic()
    fixed = fixed_fractions(obs.shape[0], 5)
    second = jax.tree.map(lambda p: p[1], params)
    return (critic.quantiles(params, obs, act, fixed),
            critic.evaluate_sorted(second, obs, act, fixed.tau))


def test_ensemble_axis_and_members_differ(mqn_params):
    rng = np.random.default_rng(9)
    obs = rng.standard_normal((3, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (3, ACT)).astype(np.float32)
    z, z_second = (np.asarray(v) for v in _ensemble_readings(mqn_params, obs, act))
    assert z.shape == (2, 3, 5)
    assert not np.allclose(z[0], z[1])  # twin critics start from different keys
    np.testing.assert_allclose(z_second, z[1], rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# 9. tanh-Gaussian policy
# ---------------------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(seed=SEEDS)
def test_tanh_gaussian_log_prob_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    mean = rng.uniform(-2, 2, (5, 3))
    log_std = rng.uniform(-3, 1, (5, 3))
    u = np.clip(mean + np.exp(log_std) * rng.standard_normal((5, 3)), -6, 6)
    ref = np.sum(norm.logpdf(u, mean, np.exp(log_std)) - np.log(1.0 - np.tanh(u) ** 2), -1)
    got = np.asarray(tanh_gaussian_log_prob(*(jnp.asarray(x, jnp.float32)
                                              for x in (u, mean, log_std))))
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=2e-3)


def test_tanh_gaussian_log_prob_with_eps_is_the_released_formula():
    """eps > 0: log(1 - tanh(u)^2 + eps) as written (the released code's, eps 1e-6), which
    bounds the correction where tanh saturates; eps = 0 is the exact one."""
    rng = np.random.default_rng(0)
    mean, log_std = rng.uniform(-2, 2, (6, 3)), rng.uniform(-3, 1, (6, 3))
    u = np.concatenate([mean[:3] + np.exp(log_std[:3]) * rng.standard_normal((3, 3)),
                        rng.uniform(3, 4, (3, 3))])  # the last: 1 - tanh^2 down to 1e-3
    gauss = np.sum(norm.logpdf(u, mean, np.exp(log_std)), -1)
    args = [jnp.asarray(x, jnp.float32) for x in (u, mean, log_std)]
    got = np.asarray(tanh_gaussian_log_prob(*args, eps=1e-6))
    np.testing.assert_allclose(got, gauss - np.sum(np.log(1 - np.tanh(u) ** 2 + 1e-6), -1),
                               rtol=1e-5, atol=1e-4)
    # saturated (u = 9: 1 - tanh^2 = 6e-8): the correction is at most -log(eps) per dimension
    u, zero = jnp.full((1, 3), 9.0), jnp.zeros((1, 3))
    exact, bounded = (float(tanh_gaussian_log_prob(u, zero, zero, eps=e)[0]) for e in (0, 1e-6))
    gauss = 3 * norm.logpdf(9.0)
    assert exact - gauss == pytest.approx(-3 * np.log(1 - np.tanh(9.0) ** 2), rel=1e-5)
    assert bounded - gauss <= -3 * np.log(1e-6) + 1e-3


def test_layer_norm_eps_reaches_every_layer_norm_of_a_critic(mqn_params):
    """Critic(layer_norm_eps=...) sets the epsilon of the trunk's, the base's and the penalty
    column's LayerNorms: at a large epsilon each matches a NumPy LayerNorm with it, where the
    default differs."""
    eps = 0.5
    params = jax.tree.map(lambda p: p[0], mqn_params)
    critic = _critic(kind="mqn", layer_norm_eps=eps)
    rng = np.random.default_rng(1)
    obs, act = rng.standard_normal((4, OBS)), rng.uniform(-1, 1, (4, ACT))

    def layer_norm(x, p, eps):
        mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
        return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]

    def dense(x, p):
        return x @ np.asarray(p["kernel"]) + np.asarray(p["bias"])

    p, x = jax.tree.map(np.asarray, params["params"]), np.concatenate([obs, act], -1)
    for eps_used, net in ((eps, critic), (networks.LAYER_NORM_EPSILON, _critic(kind="mqn"))):
        base = dense(np.maximum(layer_norm(dense(x, p["Dense_1"]), p["LayerNorm_0"], eps), 0),
                     p["Dense_0"])[:, 0]
        got = np.asarray(net.base_values(mqn_params, obs, act)[0])
        assert np.allclose(got, base, rtol=1e-5, atol=1e-6) == (eps_used == eps)
        psi = np.maximum(layer_norm(dense(x, p["QuantileTrunk_0"]["Dense_0"]),
                                    p["QuantileTrunk_0"]["LayerNorm_0"], eps), 0)
        got = np.asarray(net.module.apply(params, obs, act, method=lambda m, o, a: (
            m.QuantileTrunk_0.state_action_features(o, a))))
        assert np.allclose(got, psi, rtol=1e-5, atol=1e-5) == (eps_used == eps)
        trunk = p["QuantileTrunk_0"]
        y = rng.standard_normal((4, trunk["LayerNorm_2"]["scale"].shape[0])).astype(np.float32)
        raw = dense(np.maximum(layer_norm(y, trunk["LayerNorm_2"], eps), 0), trunk["Dense_3"])
        got = np.asarray(net.module.apply(params, y, method=lambda m, y: m.column(y)))
        column = np.log1p(np.exp(raw[:, 0]))  # the default critic's softplus gaps
        assert np.allclose(got, column, rtol=1e-5, atol=1e-6) == (eps_used == eps)


@pytest.mark.parametrize("num", [None, 7])
def test_tanh_gaussian_sample_shapes_and_values(num):
    key = jax.random.key(3, impl="unsafe_rbg")
    rng = np.random.default_rng(0)
    mean = rng.uniform(-1, 1, (4, 2)).astype(np.float32)
    log_std = rng.uniform(-2, 0.5, (4, 2)).astype(np.float32)
    action, logp = tanh_gaussian_sample(key, jnp.asarray(mean), jnp.asarray(log_std), num=num)
    shape = (4, 2) if num is None else (4, num, 2)
    assert action.shape == shape and logp.shape == shape[:-1]
    # reference: the same normal draws, pushed through tanh with the change of variables
    m = mean if num is None else np.broadcast_to(mean[:, None], shape)
    s = log_std if num is None else np.broadcast_to(log_std[:, None], shape)
    u = m + np.exp(s) * np.asarray(jax.random.normal(key, shape))
    np.testing.assert_allclose(np.asarray(action), np.tanh(u), atol=1e-5)
    ref = np.sum(norm.logpdf(u, m, np.exp(s)) - np.log(1.0 - np.tanh(u) ** 2), -1)
    np.testing.assert_allclose(np.asarray(logp), ref, rtol=1e-4, atol=2e-3)
    if num is not None:  # the M actions per input are different draws
        assert np.unique(np.asarray(action)[0, :, 0]).size == num


@jax.jit
def _actor_outputs(key, obs):
    actor = TanhGaussianActor(ACT, hidden=16)
    params = actor.init(key, obs[:1])
    return actor.apply(jax.tree.map(lambda p: 1e3 * p, params), obs)


def test_actor_log_std_is_clipped():
    obs = jnp.asarray(np.random.default_rng(0).standard_normal((64, OBS)) * 10, jnp.float32)
    mean, log_std = _actor_outputs(jax.random.PRNGKey(0), obs)
    assert mean.shape == log_std.shape == (64, ACT)
    ls = np.asarray(log_std)
    assert np.all((ls >= -20.0) & (ls <= 2.0))
    assert ls.min() == -20.0 or ls.max() == 2.0  # the clip is active at this scale
    assert np.all(np.isfinite(np.asarray(mean)))


@jax.jit
def _shared_tau_readings(params, obs, act, tau_c):
    critic = _critic()
    once = Fractions(jnp.full((1, 1, 1), tau_c), jnp.ones((1, 1, 1)), full=False)
    every = Fractions(jnp.full(act.shape[:2] + (1,), tau_c), jnp.ones(act.shape[:2] + (1,)),
                      full=False)
    return (critic.quantiles(params, obs[:, None, :], act, once),
            critic.quantiles(params, obs[:, None, :], act, every))


@settings(max_examples=10, deadline=None)
@given(seed=SEEDS, tau_c=st.floats(0.01, 0.99))
def test_a_shared_penalty_fraction_embedded_once_equals_one_per_input(mqn_params, seed, tau_c):
    """The penalty's single tau_c is embedded once and broadcast inside the trunk instead of
    being copied to every (state, action) pair first: same values."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((4, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (4, 6, ACT)).astype(np.float32)
    once, every = (np.asarray(v) for v in _shared_tau_readings(mqn_params, obs, act, tau_c))
    assert once.shape == every.shape == (2, 4, 6, 1)
    np.testing.assert_allclose(once, every, rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# 8. reading one index of a full set one fraction at a time (fast.reads.read_index)
# ---------------------------------------------------------------------------------------------

# the IQN, both anchors under `count` (the loop skips fractions) and under `width` (it does
# not), and both non-negativities; the other MQN combinations compose the same pieces
_KINDS = [("iqn", "bottom", "count", "relu"), ("mqn", "bottom", "count", "relu"),
          ("mqn", "median", "count", "softplus"), ("mqn", "bottom", "width", "softplus"),
          ("mqn", "median", "width", "relu")]


@functools.partial(jax.jit, static_argnums=(0,))
def _read_both_ways(kind, params, obs, act, tau, index):
    """Values and parameter gradients of Z[..., index], by the whole set and by read_index."""
    critic = _critic(kind=kind[0], anchor=kind[1], gap_weight=kind[2], nonneg=kind[3])
    whole = lambda p: critic.quantiles(p, obs, act, Fractions(tau, jnp.ones_like(tau), True))[  # noqa: E731
        ..., index]
    by_fraction = lambda p: reads.read_index(critic, p, obs, act, tau, index)  # noqa: E731
    out = []
    for read in (whole, by_fraction):
        loss = lambda p, read=read: (jnp.sum(jnp.sin(read(p))), read(p))  # noqa: E731
        (_, z), grads = jax.value_and_grad(loss, has_aux=True)(params)
        out.append((z, grads))
    return out


@pytest.mark.parametrize("kind", _KINDS)
@settings(max_examples=6, deadline=None)
@given(seed=SEEDS, index=st.integers(0, 7), shared=st.booleans())
def test_read_index_equals_the_whole_set_reading(mqn_params, iqn_params, kind, seed, index,
                                                 shared):
    """Same values and gradients, for every critic option and index; the sampled actions
    share each state's fractions, as in the penalty ([B, 1, N] against [B, M, A]), or every
    input shares one set ([1, 1, N], as tau_c's grid)."""
    params = iqn_params if kind[0] == "iqn" else mqn_params
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((4, 1, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (4, 3, ACT)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (1 if shared else 4, 1, 8)), axis=-1).astype(
        np.float32)
    (z_whole, g_whole), (z_cols, g_cols) = _read_both_ways(kind, params, obs, act, tau, index)
    assert z_cols.shape == (2, 4, 3)
    np.testing.assert_allclose(z_cols, z_whole, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_whole), jax.tree.leaves(g_cols), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("index", [0, 3, 7])
def test_read_index_never_visits_fractions_past_the_bottom_anchors_index(mqn_params, index):
    """Under the bottom anchor Z_k needs j <= k only: fractions after k are set to NaN, which
    would poison the value if the loop evaluated them."""
    rng = np.random.default_rng(index)
    obs = rng.standard_normal((4, 1, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (4, 3, ACT)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (4, 1, 8)), axis=-1).astype(np.float32)
    poisoned = tau.copy()
    poisoned[..., index + 1:] = np.nan
    kind = ("mqn", "bottom", "count", "relu")
    (z_whole, _), _ = _read_both_ways(kind, mqn_params, obs, act, tau, index)
    critic = _critic(anchor="bottom", gap_weight="count", nonneg="relu")
    z = reads.read_index(critic, mqn_params, obs, act, poisoned, index)
    np.testing.assert_allclose(z, z_whole, rtol=1e-5, atol=1e-5)


def _logsumexp_per_state(z, log_q):  # a CQL-like reduction: [b, M] -> scalar
    return jnp.sum(jax.nn.logsumexp(z - log_q, -1))


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _reduced_both_ways(kind, blocks, plain_sum, params, obs, act, tau, index, log_q):
    """Per member, the sum over states of a reduction of Z[..., index]: by the whole set and
    by read_index_reduced, with the gradients of a nonlinear function of them."""
    critic = _critic(kind=kind[0], anchor=kind[1], gap_weight=kind[2], nonneg=kind[3])
    reduce = (lambda z, _: jnp.sum(z)) if plain_sum else _logsumexp_per_state

    def whole(p):  # [E]
        z = critic.quantiles(p, obs[:, None, :], act, Fractions(tau, jnp.ones_like(tau),
                                                                True))[..., index]
        return jax.vmap(lambda ze: reduce(ze, log_q))(z)

    reduced = lambda p: reads.read_index_reduced(  # noqa: E731
        critic, p, obs, act, tau, index, reduce, log_q, blocks)
    out = []
    for read in (whole, reduced):
        loss = lambda p, read=read: (jnp.sum(jnp.sin(read(p)) * jnp.arange(1.0, 3.0)),  # noqa: E731
                                     read(p))
        (_, v), grads = jax.value_and_grad(loss, has_aux=True)(params)
        out.append((v, grads))
    return out


@pytest.mark.parametrize("kind", _KINDS)
@settings(max_examples=3, deadline=None)
@given(seed=SEEDS, index=st.integers(0, 7), shared=st.booleans(),
       blocks=st.sampled_from([1, 2, 4]))
def test_read_index_reduced_equals_reducing_the_whole_set(mqn_params, iqn_params, kind, seed,
                                                          index, shared, blocks):
    """The value and its gradient computed together, block by block, from the kept outputs:
    the same numbers as reducing the whole set's Z[..., index], for every critic option,
    fractions per state or shared, any number of blocks; a logsumexp per state (as the CQL
    gap) or a plain sum (the `paper` penalty), one per critic option (each compile counts)."""
    plain_sum = kind[2] == "width"
    params = iqn_params if kind[0] == "iqn" else mqn_params
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((4, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (4, 3, ACT)).astype(np.float32)
    log_q = rng.normal(size=(4, 3)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (1 if shared else 4, 1, 8)), axis=-1).astype(
        np.float32)
    (v_whole, g_whole), (v_red, g_red) = _reduced_both_ways(kind, blocks, plain_sum, params,
                                                            obs, act, tau, index, log_q)
    assert v_red.shape == (2,)
    np.testing.assert_allclose(v_red, v_whole, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_whole), jax.tree.leaves(g_red), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("shared", [False, True])
def test_read_index_reduced_without_a_gradient_gives_the_same_value(mqn_params, shared):
    """Not differentiated, the reduced read takes only the forward loop (no gradient, no kept
    outputs): the same value as under differentiation and as reducing the whole set."""
    kind = ("mqn", "median", "count", "softplus")
    critic = _critic(kind=kind[0], anchor=kind[1], gap_weight=kind[2], nonneg=kind[3])
    rng = np.random.default_rng(21)
    obs = rng.standard_normal((4, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (4, 3, ACT)).astype(np.float32)
    log_q = rng.normal(size=(4, 3)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (1 if shared else 4, 1, 8)), axis=-1).astype(
        np.float32)
    value = jax.jit(lambda p: reads.read_index_reduced(
        critic, p, obs, act, tau, 5, _logsumexp_per_state, log_q, 2))(mqn_params)
    (v_whole, _), (v_differentiated, _) = _reduced_both_ways(kind, 2, False, mqn_params, obs,
                                                             act, tau, 5, log_q)
    np.testing.assert_allclose(value, v_whole, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(value, v_differentiated, rtol=1e-5, atol=1e-5)


def test_read_index_reduced_under_a_vmap_equals_each_lane_alone(mqn_params):
    """Under a vmap (over seeds) every lane's loop runs over the union of the lanes' ranges
    (an unbatched loop): each lane's value and gradient are still its own, for lanes reading
    different indices of different sets with different parameters."""
    critic = _critic(anchor="bottom", gap_weight="count", nonneg="relu")
    rng = np.random.default_rng(9)
    lanes = 3
    params = jax.tree.map(lambda p: jnp.stack([p + 0.1 * i for i in range(lanes)]),
                          mqn_params)
    obs = rng.standard_normal((lanes, 4, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (lanes, 4, 3, ACT)).astype(np.float32)
    log_q = rng.normal(size=(lanes, 4, 3)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (lanes, 4, 1, 8)), axis=-1).astype(np.float32)
    index = np.array([1, 6, 3])

    def lane(p, o, a, t, k, q):  # -> ([E], gradient)
        f = lambda p: jnp.sum(jnp.sin(reads.read_index_reduced(  # noqa: E731
            critic, p, o, a, t, k, _logsumexp_per_state, q, 2)))
        return jax.value_and_grad(f)(p)

    together = jax.jit(jax.vmap(lane))(params, obs, act, tau, index, log_q)
    for i in range(lanes):
        alone = jax.jit(lane)(*jax.tree.map(lambda x, i=i: x[i],
                                            (params, obs, act, tau, index, log_q)))
        for a, b in zip(jax.tree.leaves(alone),
                        jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], together)),
                        strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(a).max()))


def test_read_index_reduced_never_visits_fractions_past_the_bottom_anchors_index(mqn_params):
    """As read_index: NaN fractions after k poison neither the value nor the gradient."""
    rng = np.random.default_rng(5)
    obs = rng.standard_normal((4, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (4, 3, ACT)).astype(np.float32)
    log_q = np.zeros((4, 3), np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (4, 1, 8)), axis=-1).astype(np.float32)
    poisoned = tau.copy()
    poisoned[..., 4:] = np.nan
    kind = ("mqn", "bottom", "count", "relu")
    (v_whole, g_whole), _ = _reduced_both_ways(kind, 2, False, mqn_params, obs, act, tau, 3,
                                               log_q)
    _, (v, g) = _reduced_both_ways(kind, 2, False, mqn_params, obs, act, poisoned, 3, log_q)
    np.testing.assert_allclose(v, v_whole, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_whole), jax.tree.leaves(g), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@functools.partial(jax.jit, static_argnums=(0,))
def _weighted_sums(kind, params, obs, act, tau, weights):
    """(value, gradients in params and actions) of a function of sum_k w_k Z_k, read from the
    whole set and through `weighted_sum`'s window."""
    critic = _critic(kind=kind[0], anchor=kind[1], gap_weight=kind[2], nonneg=kind[3])
    fractions = Fractions(tau, jnp.ones_like(tau), True)
    whole = lambda p, a: jnp.sum(critic.quantiles(p, obs, a, fractions) * weights, -1)  # noqa: E731
    window = lambda p, a: reads.weighted_sum(critic, p, obs, a, fractions, weights,  # noqa: E731
                                              window=True)
    # a linear loss with a different cotangent per value: a nonlinear one (a sine of values
    # near 50 under `width`) would turn the two float32 roundings of the value into
    # gradient differences of 1e-5 x the gradient's size
    coef = jnp.arange(1.0, 1.0 + 2 * obs.shape[0]).reshape(2, -1) / obs.shape[0]  # [E, B]
    out = []
    for read in (whole, window):
        loss = lambda p, a, read=read: (jnp.sum(read(p, a) * coef), read(p, a))  # noqa: E731
        (_, v), grads = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(params, act)
        out.append((v, grads))
    return out


@pytest.mark.parametrize("kind", _KINDS)
@settings(max_examples=4, deadline=None)
@given(seed=SEEDS, data=st.data())
def test_weighted_sum_through_a_window_equals_the_whole_set(mqn_params, iqn_params, kind, seed,
                                                            data):
    """sum_k w_k Z_k from the smallest window of 2, 4, 8 or 16 of the 16 fractions that holds
    every weighted column: the same value and gradients (parameters and actions) as the whole
    set's, for weights on any range of cells (a CVaR's low tail, a middle range, all)."""
    n = 16
    lo = data.draw(st.integers(0, n - 1))
    hi = data.draw(st.integers(lo, n - 1))
    params = iqn_params if kind[0] == "iqn" else mqn_params
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((5, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (5, ACT)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (5, n)), axis=-1).astype(np.float32)
    weights = rng.uniform(0.1, 1.0, (5, n)).astype(np.float32)
    weights[:, :lo] = 0
    weights[:, hi + 1:] = 0
    (v_whole, g_whole), (v, g) = _weighted_sums(kind, params, obs, act, tau, weights)
    assert v.shape == (2, 5)
    np.testing.assert_allclose(v, v_whole, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_whole), jax.tree.leaves(g), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("cells", [1, 3, 4, 7])
def test_weighted_sum_never_reads_fractions_past_its_window(mqn_params, cells):
    """A CVaR-like weight on the lowest `cells` cells under the bottom anchor needs the first
    `cells` columns: with the fractions past the smallest window of 2, 4, 8 or 16 that holds
    them set to NaN, the value and the gradients are still the whole set's."""
    rng = np.random.default_rng(cells)
    obs = rng.standard_normal((5, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (5, ACT)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (5, 16)), axis=-1).astype(np.float32)
    weights = np.zeros((5, 16), np.float32)
    weights[:, :cells] = 1.0 / cells
    size = next(s for s in (2, 4, 8, 16) if s >= cells)
    poisoned = tau.copy()
    poisoned[:, size:] = np.nan
    kind = ("mqn", "bottom", "count", "relu")
    (v_whole, g_whole), _ = _weighted_sums(kind, mqn_params, obs, act, tau, weights)
    _, (v, g) = _weighted_sums(kind, mqn_params, obs, act, poisoned, weights)
    np.testing.assert_allclose(v, v_whole, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_whole), jax.tree.leaves(g), strict=True):
        assert np.all(np.isfinite(b))
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


def test_weighted_sum_under_a_vmap_equals_each_lane_alone(mqn_params):
    """Under a vmap (over seeds) the window holds every lane's columns (`_loop_range`): each
    lane's value and action gradient are its own, for lanes whose weights need 2, 5 and 11
    columns."""
    critic = _critic(anchor="bottom", gap_weight="count", nonneg="relu")
    rng = np.random.default_rng(4)
    obs = rng.standard_normal((3, 5, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (3, 5, ACT)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (3, 5, 16)), axis=-1).astype(np.float32)
    weights = np.zeros((3, 5, 16), np.float32)
    for lane, cells in enumerate((2, 5, 11)):
        weights[lane, :, :cells] = 1.0 / cells

    def lane(o, a, t, w):
        f = lambda a: jnp.sum(reads.weighted_sum(  # noqa: E731
            critic, mqn_params, o, a, Fractions(t, jnp.ones_like(t), True), w, window=True)
            * jnp.arange(1.0, 1.0 + o.shape[0]))
        return jax.value_and_grad(f)(a)

    together = jax.jit(jax.vmap(lane))(obs, act, tau, weights)
    for i in range(3):
        alone = jax.jit(lane)(obs[i], act[i], tau[i], weights[i])
        for a, b in zip(jax.tree.leaves(alone),
                        jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], together)),
                        strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(a).max()))


@functools.partial(jax.jit, static_argnums=(0, 6))
def _quantiles_and_reads(kind, params, obs, act, others, tau, size, index):
    """(values, gradients in params and both actions) of a linear function of Z at tau of act
    and Z[index] of each of `others`: from `quantiles` of all 1 + M actions, and from
    `quantiles_and_read` through a window of `size`."""
    critic = _critic(kind=kind[0], anchor=kind[1], gap_weight=kind[2], nonneg=kind[3])
    c = critic.offset_weights(tau, index)
    first, _ = reads.read_window(c, [size])

    def whole(p, a, o):
        actions = jnp.concatenate([a[:, None, :], o], axis=1)  # [B, 1 + M, A]
        z = critic.quantiles(p, obs[:, None, :], actions, Fractions(
            tau[:, None, :], jnp.ones_like(tau[:, None, :]), True))  # [E, B, 1 + M, N]
        return z[:, :, 0], z[:, :, 1:, index]

    window = lambda p, a, o: reads.quantiles_and_read(  # noqa: E731
        critic, p, obs, a, o, tau, c, first, size)
    out = []
    for read in (whole, window):
        def loss(p, a, o, read=read):  # linear, a cotangent per value (see _weighted_sums)
            z, r = read(p, a, o)
            return jnp.sum(z * jnp.linspace(0.5, 2.0, z.size).reshape(z.shape)) + jnp.sum(
                r * jnp.linspace(2.0, 3.0, r.size).reshape(r.shape)), (z, r)
        (_, v), grads = jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True)(
            params, act, others)
        out.append((v, grads))
    return out


@pytest.mark.parametrize("kind", _KINDS)
@settings(max_examples=4, deadline=None)
@given(seed=SEEDS, data=st.data())
def test_quantiles_and_read_equal_the_quantiles_of_every_action(mqn_params, iqn_params, kind,
                                                               seed, data):
    """Z at the whole set for one action and Z at an index for M others, the others' rows
    evaluated through a window of the set: the same values and gradients (parameters and
    both actions) as the whole set's quantiles of all 1 + M actions, for any index and any
    window size of `read_window_sizes` that holds its non-zero column weights."""
    n, m = 16, data.draw(st.integers(1, 2))
    index = data.draw(st.integers(0, n - 1))
    params = iqn_params if kind[0] == "iqn" else mqn_params
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((5, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (5, ACT)).astype(np.float32)
    others = rng.uniform(-1, 1, (5, m, ACT)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (5, n)), axis=-1).astype(np.float32)
    critic = _critic(kind=kind[0], anchor=kind[1], gap_weight=kind[2], nonneg=kind[3])
    first, last = reads._column_range(critic.offset_weights(tau, index))
    size = data.draw(st.sampled_from([s for s in reads.read_window_sizes(n)
                                      if s >= int(last) - int(first) + 1]))
    ((z_ref, r_ref), g_ref), ((z, r), g) = _quantiles_and_reads(kind, params, obs, act, others,
                                                                tau, size, index)
    assert z.shape == (2, 5, n) and r.shape == (2, 5, m)
    np.testing.assert_allclose(z, z_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(r, r_ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


def _dot_rows(jaxpr) -> set:
    """The row counts (second-to-last axis of the left operand) of every matmul in a jaxpr."""
    rows = set()
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            rows.add(eqn.invars[0].aval.shape[-2] if eqn.invars[0].aval.ndim > 1 else 1)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            rows |= _dot_rows(sub)
    return rows


@pytest.mark.parametrize("size", [2, 8, 16])
def test_quantiles_and_read_evaluate_the_others_only_inside_their_window(mqn_params, size):
    """The third layer's matmul runs on N + M x size rows per state (here 5 states, N = 16,
    M = 2, as rows [5 (16 + 2 size), H]): the others' fractions past the window are never
    evaluated."""
    critic = _critic(anchor="bottom", gap_weight="count", nonneg="relu")
    tau = jnp.sort(jax.random.uniform(jax.random.PRNGKey(0), (5, 16)), axis=-1)
    c = critic.offset_weights(tau, 1)
    jaxpr = jax.make_jaxpr(lambda p: reads.quantiles_and_read(
        critic, p, jnp.ones((5, OBS)), jnp.zeros((5, ACT)), jnp.zeros((5, 2, ACT)), tau, c, 0,
        size))(mqn_params)
    rows = _dot_rows(jaxpr.jaxpr)
    assert 5 * (16 + 2 * size) in rows
    assert not any(r > 5 * (16 + 2 * size) for r in rows)


@settings(max_examples=10, deadline=None)
@given(data=st.data())
def test_weighted_column_sum_gradients_match_the_direct_sum(data):
    """The custom backward pass of the fraction loop against autodiff of the plain sum, with
    NaN in every fraction outside the weighted range (never read, forward or backward)."""
    n = data.draw(st.integers(1, 6))
    first = data.draw(st.integers(0, n - 1))
    last = data.draw(st.integers(first, n - 1))
    rng = np.random.default_rng(data.draw(SEEDS))
    weights = rng.uniform(0.5, 2, (3, 1, n)).astype(np.float32)
    weights[..., :first] = 0
    weights[..., last + 1:] = 0
    weights[1, ..., first] = 0  # a zero inside the range for one input is still summed
    psi = rng.standard_normal((3, 2, 4)).astype(np.float32)
    tau = rng.uniform(0, 1, (3, 1, n)).astype(np.float32)
    params = {"w": rng.standard_normal((4, 4)).astype(np.float32),
              "v": rng.standard_normal(4).astype(np.float32)}

    def column(p, s, t):  # features of the fraction t [...], as the critic's loop builds them
        phi = jnp.cos(t[..., None] * p["v"])  # [..., 4]
        y = (s * phi) @ p["w"]
        return jnp.sum(jnp.tanh(y) * y, -1)

    def direct(p, s, t):
        return sum(weights[..., j] * column(p, s, t[..., j]) for j in range(first, last + 1))

    poisoned = tau.copy()
    poisoned[..., :first] = np.nan
    poisoned[..., last + 1:] = np.nan
    cot = rng.standard_normal((3, 2)).astype(np.float32)
    loss = lambda fn, t: lambda p, s, t=t: jnp.sum(cot * fn(p, s, t))  # noqa: E731
    looped = lambda p, s, t: weighted_column_sum(column, p, s, t, weights)  # noqa: E731
    value, grads = jax.value_and_grad(loss(looped, poisoned), argnums=(0, 1))(params, psi)
    ref_value, ref_grads = jax.value_and_grad(loss(direct, tau), argnums=(0, 1))(params, psi)
    np.testing.assert_allclose(value, ref_value, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(ref_grads), jax.tree.leaves(grads), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4)


@settings(max_examples=15, deadline=None)
@given(n=st.integers(1, 12), data=st.data())
def test_offset_weights_reproduce_the_offsets(n, data):
    """Z_k = base + sum_j w_j g_j: the weights applied to any gaps give offset k."""
    anchor = data.draw(st.sampled_from(ANCHORS))
    gap_weight = data.draw(st.sampled_from(GAP_WEIGHTS))
    index = data.draw(st.integers(0, n - 1))
    tau = np.sort(data.draw(hnp.arrays(np.float64, (3, n), elements=st.floats(0.001, 0.999))),
                  axis=-1).astype(np.float32)
    gaps = data.draw(hnp.arrays(np.float64, (3, n), elements=st.floats(0, 10))).astype(np.float32)
    critic = _critic(anchor=anchor, gap_weight=gap_weight)
    weights = np.asarray(critic.offset_weights(jnp.asarray(tau), index))
    offsets = np.asarray(mqn_offsets(jnp.asarray(gaps), jnp.asarray(tau), anchor, gap_weight, C))
    np.testing.assert_allclose(np.sum(weights * gaps, -1), offsets[:, index], rtol=1e-4,
                               atol=1e-4)
    if anchor == "bottom" and gap_weight == "count":  # closed form: 1/(10N) up to the index
        np.testing.assert_allclose(weights, np.where(np.arange(n) <= index, 1 / (10 * n), 0)
                                   * np.ones((3, 1)), rtol=1e-6)


def test_an_iqn_reads_its_quantile_through_a_one_hot():
    """An IQN's quantile k is its own column: offset weights one-hot at k in every row."""
    tau = jnp.asarray(np.stack([np.linspace(0.01, 0.4, 6), np.linspace(0.6, 0.99, 6)]),
                      jnp.float32)
    iqn = _critic(kind="iqn")
    np.testing.assert_array_equal(np.asarray(iqn.offset_weights(tau, 1)),
                                  np.broadcast_to(np.eye(6)[1], (2, 6)))


# ---------------------------------------------------------------------------------------------
# 9. the critic read in blocks of the batch (fast.reads.quantiles_in_blocks)
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind, shared", [(kind, False) for kind in _KINDS]
                         + [(kind, True) for kind in _KINDS if kind[2] == "width"])
def test_quantiles_in_blocks_equal_the_whole_batch(mqn_params, iqn_params, kind, shared,
                                                   monkeypatch):
    """Values and parameter gradients of a batch read in 4 blocks (recomputed in the backward
    pass) against the whole batch: per-input sorted sets, and one set shared by every input
    (a partial set under `width`, read through its grid)."""
    monkeypatch.setattr(reads, "BLOCK_MIN_ROWS", 1)
    monkeypatch.setattr(reads, "BLOCK_MIN_ELEMENTS", 1)
    params = iqn_params if kind[0] == "iqn" else mqn_params
    rng = np.random.default_rng(5)
    obs = rng.standard_normal((8, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (8, ACT)).astype(np.float32)
    count = kind[2] == "count"
    tau = np.sort(rng.uniform(0.01, 0.99, (1 if shared else 8, 6)), axis=-1).astype(np.float32)
    fractions = Fractions(jnp.asarray(tau), jnp.ones_like(jnp.asarray(tau)),
                          full=count or not shared)
    cot = rng.standard_normal((2, 8, 6)).astype(np.float32)
    out = []
    for blocks in (1, 4):
        critic = _critic(kind=kind[0], anchor=kind[1], gap_weight=kind[2], nonneg=kind[3])
        read = lambda p, critic=critic, blocks=blocks: reads.quantiles_in_blocks(  # noqa: E731
            critic, p, obs, act, fractions, blocks)
        out.append(jax.jit(lambda p, read=read: (read(p), jax.vjp(read, p)[1](cot)[0]))(params))
    (z_whole, g_whole), (z_blocks, g_blocks) = out
    assert z_blocks.shape == (2, 8, 6)
    np.testing.assert_allclose(z_blocks, z_whole, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(g_whole), jax.tree.leaves(g_blocks), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(a).max()))


@pytest.mark.parametrize("dtype", [None, jnp.bfloat16])
def test_dense_as_rows_equals_dense_on_lead_axes(dtype):
    """`rows_dot_general` (the matmul read as rows [R, K]) gives nn.Dense's values and
    gradients on inputs with several lead axes, in fp32 (its weight gradient from a
    transposed copy of the rows, `rows_matmul`: in the program only in fp32) and with bf16
    inputs; its fp32 values equal a NumPy matmul."""
    rng = np.random.default_rng(3)
    x = rng.standard_normal((3, 4, 5, 16)).astype(np.float32)
    cotangent = rng.standard_normal((3, 4, 5, 8)).astype(np.float32)
    rows = nn.Dense(8, dot_general=functools.partial(networks.rows_dot_general, dtype=dtype))
    plain = nn.Dense(8) if dtype is None else nn.Dense(8, dot_general=networks.bf16_dot_general)
    params = plain.init(jax.random.PRNGKey(0), x)

    def value_and_grads(layer):
        out, vjp = jax.vjp(lambda p, x: layer.apply(p, x), params, jnp.asarray(x))
        return out, vjp(jnp.asarray(cotangent))

    out, grads = value_and_grads(rows)
    out_plain, grads_plain = value_and_grads(plain)
    assert out.shape == (3, 4, 5, 8) and out.dtype == jnp.float32
    jaxpr = str(jax.make_jaxpr(jax.grad(lambda p: jnp.sum(rows.apply(p, x) * cotangent)))(
        params))
    assert ("optimization_barrier" in jaxpr) == (dtype is None)
    for a, b in zip(jax.tree.leaves((out, grads)), jax.tree.leaves((out_plain, grads_plain)),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    if dtype is None:
        kernel, bias = (np.asarray(params["params"][k], np.float64) for k in ("kernel", "bias"))
        np.testing.assert_allclose(out, x.astype(np.float64) @ kernel + bias, rtol=1e-5,
                                   atol=1e-5)


def test_the_critics_third_layer_reads_rows_and_gives_a_plain_dense_s_values(mqn_params):
    """The third layer's matmul sees 2-D rows [(E,) B x N, H] in the compiled program, and
    the critic's quantiles and parameter gradients equal the same critic whose Dense layers
    all use flax's own matmul on the lead axes."""
    critic = _critic(anchor="bottom", gap_weight="count", nonneg="relu")
    rng = np.random.default_rng(4)
    obs = rng.standard_normal((6, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (6, ACT)).astype(np.float32)
    tau = np.sort(rng.uniform(0.01, 0.99, (6, 8)), axis=-1).astype(np.float32)
    fractions = Fractions(jnp.asarray(tau), jnp.ones_like(tau), True)

    def loss(p):
        return jnp.sum(jnp.sin(critic.quantiles(p, obs, act, fractions)))

    jaxpr = str(jax.make_jaxpr(jax.grad(loss))(mqn_params))
    value, grads = jax.value_and_grad(loss)(mqn_params)
    dense = networks._dense
    plain = lambda features, matmul_dtype="float32", role="other": dense(  # noqa: E731
        features, matmul_dtype)  # every layer flax's own matmul
    with unittest.mock.patch.object(networks, "_dense", plain):
        plain_jaxpr = str(jax.make_jaxpr(jax.grad(loss))(mqn_params))
        value_plain, grads_plain = jax.value_and_grad(loss)(mqn_params)
    np.testing.assert_allclose(value, value_plain, rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(grads_plain), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * max(1.0, np.abs(b).max()))
    rows = f"{6 * 8},{critic.hidden}]"  # [(E,) B x N, H]: the third layer's input as rows
    assert rows in jaxpr and rows not in plain_jaxpr


def test_scalar_q_read_as_rows_equals_a_numpy_mlp():
    """ScalarQ reads its inputs as rows [R, S+A]: on broadcast lead axes and on one
    unbatched input it gives a NumPy MLP's values on the concatenated inputs, and its
    hidden layers see [R, H] rows."""
    rng = np.random.default_rng(6)
    obs = rng.standard_normal((3, 1, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (3, 4, ACT)).astype(np.float32)
    q = networks.ScalarQ(hidden=16, layers=2)
    params = q.init(jax.random.PRNGKey(0), obs, act)
    h = np.concatenate([np.broadcast_to(obs, (3, 4, OBS)), act], -1).astype(np.float64)
    layers = params["params"]
    for name in ("Dense_0", "Dense_1"):
        h = np.maximum(h @ np.asarray(layers[name]["kernel"]) + np.asarray(layers[name]["bias"]),
                       0)
    expected = (h @ np.asarray(layers["Dense_2"]["kernel"]) + np.asarray(
        layers["Dense_2"]["bias"]))[..., 0]
    out = q.apply(params, obs, act)
    single = q.apply(params, obs[0, 0], act[0, 0])
    assert out.shape == (3, 4) and single.shape == ()
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(single, expected[0, 0], rtol=1e-5, atol=1e-5)
    loss = lambda p: jnp.sum(jnp.sin(q.apply(p, obs, act)))  # noqa: E731
    assert "f32[12,16]" in str(jax.make_jaxpr(jax.grad(loss))(params))

    def plain_loss(p):  # the same MLP on the lead axes as they are: its gradients too
        x = jnp.concatenate([jnp.broadcast_to(obs, (3, 4, OBS)), act], -1)
        for name in ("Dense_0", "Dense_1"):
            x = jax.nn.relu(x @ p["params"][name]["kernel"] + p["params"][name]["bias"])
        last = p["params"]["Dense_2"]
        return jnp.sum(jnp.sin((x @ last["kernel"] + last["bias"])[..., 0]))
    for a, b in zip(jax.tree_util.tree_leaves(jax.grad(loss)(params)),
                    jax.tree_util.tree_leaves(jax.grad(plain_loss)(params)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
