"""Risk measures and their estimators (docs/algorithm.md#the-actor-and-its-risk-measures)
against closed forms and dense references."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ACT_DIM, OBS_DIM, random_params, tiny_critic
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.special import ndtri

from mqncqr.fractions import fixed_fractions, sample_fractions
from mqncqr.risk import CPW_MIN_ETA, RiskMeasure, estimate_risk, full_set_weights

SEEDS = st.integers(0, 2**31 - 1)
OBS = np.zeros((4, OBS_DIM), np.float32)
ACT = np.zeros((4, ACT_DIM), np.float32)


def _key(seed):
    return jax.random.key(seed, impl="unsafe_rbg")  # cheap to compile; any key will do


class FakeCritic:
    """A 'critic' whose quantile function is a known f(tau); records what it was asked."""

    def __init__(self, f, kind, gap_weight="count"):
        self.f, self.kind, self.gap_weight = f, kind, gap_weight
        self.seen = []

    def quantiles(self, params, obs, act, fractions):
        self.seen.append(fractions)
        return self.f(fractions.tau)[None]  # [1, B, K]


def _square(tau):
    return tau**2


def _two_paths(tau):  # the risky path of the paper's Fig. 1: lower 10% at -20, else -3
    return jnp.where(tau < 0.1, -20.0, -3.0)


# ---------------------------------------------------------------------------------------------
# 7. the estimators on quantile functions with closed-form risk
# ---------------------------------------------------------------------------------------------

CLOSED_FORMS = [
    # (quantile function, risk, closed form, quadrature tolerance, jump of f or 0)
    (_square, "cvar:0.1", 0.1**2 / 3, 1e-4, 0.0),
    (_square, "cvar:0.5", 0.5**2 / 3, 1e-4, 0.0),
    (_square, "neutral", 1.0 / 3, 1e-4, 0.0),
    (_two_paths, "cvar:0.1", -20.0, 1e-4, 17.0),
    (_two_paths, "cvar:0.5", (-20 * 0.1 - 3 * 0.4) / 0.5, 1e-4, 17.0),
    (_two_paths, "cvar:1", -20 * 0.1 - 3 * 0.9, 1e-4, 17.0),
    (_two_paths, "neutral", -20 * 0.1 - 3 * 0.9, 1e-4, 17.0),
    # Wang on a standard normal shifts its mean by beta: E_u[Phi^-1(Phi(Phi^-1(u) + b))] = b
    (jax.scipy.special.ndtri, "wang:0.75", 0.75, 0.02, 0.0),
    (jax.scipy.special.ndtri, "wang:-0.5", -0.5, 0.02, 0.0),
    # pow on Z = tau: E[u^(1/(1+p))] = (1+p)/(2+p); negative p mirrors it
    (lambda t: t, "pow:2", 3.0 / 4.0, 1e-3, 0.0),
    (lambda t: t, "pow:-2", 1.0 - 3.0 / 4.0, 1e-3, 0.0),
]
K = 1000


@pytest.mark.parametrize("f,spec,expected,tol,jump", CLOSED_FORMS)
@pytest.mark.parametrize("scheme", ["iqn", "uniform", "fixed"])
def test_sampled_fraction_path(f, spec, expected, tol, jump, scheme):
    """IQN critics: fractions tau = g(u) with the u-cell weights."""
    risk = RiskMeasure.parse(spec)
    critic = FakeCritic(f, kind="iqn")
    value = np.asarray(estimate_risk(critic, None, OBS, ACT, risk, _key(1), K, scheme))
    assert value.shape == (1, 4)
    (fractions,) = critic.seen
    # a jump of f sits inside one u-cell: at most that cell's weight is read on the wrong side
    max_weight = float(np.max(np.asarray(fractions.weights)))
    np.testing.assert_allclose(value, expected, atol=tol + jump * max_weight)
    if risk.kind == "cvar":
        assert np.all(np.asarray(fractions.tau) < risk.param)  # sampled on (0, eta)
        assert fractions.full == (risk.param >= 1)


def test_iid_fractions_give_an_unbiased_cvar_at_oraacs_k_of_8():
    """ORAAC averages K = 8 draws of U(0, eta) with equal weights: unbiased for any quantile
    function. Weighting each draw by its midpoint cell (`uniform`) is not, at this K."""
    rows = 20_000
    obs, act = np.zeros((rows, OBS_DIM), np.float32), np.zeros((rows, ACT_DIM), np.float32)
    tail = lambda t: jnp.where(t < 0.01, -20.0, -3.0)  # noqa: E731  (CVaR_0.1 = -4.7)
    risk = RiskMeasure.parse("cvar:0.1")

    def estimate(scheme):
        critic = FakeCritic(tail, kind="iqn")
        value = np.asarray(estimate_risk(critic, None, obs, act, risk, _key(7), 8, scheme))
        (fractions,) = critic.seen
        return value.mean(), fractions

    iid, fractions = estimate("iid")
    np.testing.assert_allclose(np.asarray(fractions.weights), 1 / 8, rtol=1e-6)
    assert np.all(np.diff(np.asarray(fractions.tau), axis=-1) >= 0)  # still a sorted set
    # one row's estimate has a standard deviation of 17 * sqrt(0.09 / 8) = 1.8: 5 SE here
    assert abs(iid - (-4.7)) < 5 * 1.8 / np.sqrt(rows)
    midpoint, _ = estimate("uniform")
    assert midpoint - (-4.7) > 0.25  # reads the 1% tail as about 0.79%


@pytest.mark.parametrize("f,spec,expected,tol,jump", CLOSED_FORMS)
@pytest.mark.parametrize("scheme", ["iqn", "uniform", "fixed"])
def test_full_set_path(f, spec, expected, tol, jump, scheme):
    """MQN with count weighting: one full sorted set on (0, 1), each cell weighted."""
    risk = RiskMeasure.parse(spec)
    critic = FakeCritic(f, kind="mqn", gap_weight="count")
    value = np.asarray(estimate_risk(critic, None, OBS, ACT, risk, _key(2), K, scheme))
    (fractions,) = critic.seen
    assert fractions.full  # read inside a full set, never on (0, eta) alone
    np.testing.assert_allclose(np.asarray(fractions.widths).sum(-1), 1.0, atol=1e-4)
    # CVaR keeps whole cells with tau < eta: the cell at eta (and the one at a jump) can be
    # misplaced, each moving at most width / eta of the mass across a range of f
    max_width = float(np.max(np.asarray(fractions.widths)))
    eta = risk.param if risk.kind == "cvar" else 1.0
    f_range = float(np.ptp(np.asarray(f(jnp.linspace(1e-3, 1 - 1e-3, 999)))))
    edge = (f_range * max_width / eta) if risk.kind == "cvar" else 0.0
    np.testing.assert_allclose(value, expected, atol=tol + edge + jump * max_width / eta)


def test_cpw_against_numerical_integral():
    """cpw has no closed-form inverse: compare both paths with quad of g(u) (Z = tau)."""
    eta = 0.71
    g = lambda u: u**eta / (u**eta + (1 - u) ** eta) ** (1 / eta)  # noqa: E731
    expected = quad(g, 0.0, 1.0)[0]
    risk = RiskMeasure.parse(f"cpw:{eta}")
    for kind in ("iqn", "mqn"):
        value = estimate_risk(FakeCritic(lambda t: t, kind), None, OBS, ACT, risk, _key(3), K,
                              "fixed")
        np.testing.assert_allclose(np.asarray(value), expected, atol=2e-3)


def test_released_clip_optimises_half_the_cvar():
    risk = RiskMeasure.parse("cvar:0.1")
    fr = fixed_fractions(2, 1000)
    w = np.asarray(full_set_weights(risk, fr, released_clip=True))
    # width * min(1{tau<0.1}/0.1, 5): 5 per unit of mass below 0.1, i.e. about 0.5 in total
    ref = np.asarray(fr.widths) * np.minimum((np.asarray(fr.tau) < 0.1) / 0.1, 5.0)
    np.testing.assert_allclose(w, ref, rtol=1e-6)
    np.testing.assert_allclose(w.sum(-1), 0.5, atol=1e-3)
    # hence the released estimator reads half of CVaR_0.1 = -20
    for kind in ("iqn", "mqn"):
        value = estimate_risk(FakeCritic(_two_paths, kind), None, OBS, ACT, risk, _key(4), K,
                              "fixed", released_clip=True)
        np.testing.assert_allclose(np.asarray(value), -10.0, atol=0.05)


@settings(max_examples=20, deadline=None)
@given(seed=SEEDS, eta=st.floats(0.02, 1.0), scheme=st.sampled_from(["iqn", "uniform"]))
def test_cvar_full_set_weights_renormalised(seed, eta, scheme):
    fr = sample_fractions(scheme, _key(seed), 3, 64)
    w = np.asarray(full_set_weights(RiskMeasure("cvar", eta), fr))
    tau, widths = np.asarray(fr.tau), np.asarray(fr.widths)
    for b in range(3):
        below = tau[b] < eta
        if below.any():
            ref = np.where(below, widths[b], 0.0) / widths[b][below].sum()
        else:  # no fraction below eta: the lowest cell stands for the tail
            ref = np.eye(64)[0]
        np.testing.assert_allclose(w[b], ref, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)


# cpw's inverse is a bisection loop that compiles on every eager call: it gets fixed values
CPW = [RiskMeasure("cpw", CPW_MIN_ETA), RiskMeasure("cpw", 0.5), RiskMeasure("cpw", 0.71),
       RiskMeasure("cpw", 1.3)]
DISTORTIONS = st.one_of(
    st.builds(lambda b: RiskMeasure("wang", b), st.floats(-2.0, 2.0)),
    st.builds(lambda p: RiskMeasure("pow", p), st.floats(-3.0, 3.0)),
    st.builds(lambda e: RiskMeasure("cvar", e), st.floats(0.01, 1.0)),
    st.just(RiskMeasure("neutral")),
)
_U = np.linspace(1e-3, 1 - 1e-3, 999, dtype=np.float32)


def _check_full_set_weights_sum_to_one(risk, seed, scheme):
    fr = sample_fractions(scheme, _key(seed), 2, 32)
    w = np.asarray(full_set_weights(risk, fr))
    assert np.all(w >= -1e-6)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)
    if risk.kind == "cvar":  # whole cells below eta, renormalised: checked separately
        return
    # each weight is the mass h(right) - h(left) of its cell (NumPy cell edges)
    edges = np.concatenate([np.zeros((2, 1)), np.cumsum(np.asarray(fr.weights, np.float64), -1)],
                           -1)
    edges[:, -1] = 1.0
    h = np.asarray(risk.cumulative_weight(jnp.asarray(edges, jnp.float32)))
    np.testing.assert_allclose(w, np.diff(h, axis=-1), atol=1e-5)


def _check_distortion(risk):
    g = np.asarray(risk.distort(jnp.asarray(_U)))
    assert np.all(np.isfinite(g))
    assert np.all((g >= 0) & (g <= 1))
    assert np.all(np.diff(g) >= 0)  # increasing (ties only where float32 runs out)
    assert g[-1] > g[0]
    u = _U[(_U > 0.01) & (_U < 0.99)]
    back = np.asarray(risk.cumulative_weight(risk.distort(jnp.asarray(u))))
    np.testing.assert_allclose(back, u, atol=2e-3)  # h = g^-1


def test_cpw_below_its_bound_is_not_a_distortion():
    """Why parse refuses cpw:eta < CPW_MIN_ETA: the weighting function then decreases
    somewhere on (0, 1) (direct NumPy on a fine grid), so it maps no fraction set in order."""
    u = np.linspace(1e-6, 1 - 1e-6, 200_001)
    g = lambda e: u**e / (u**e + (1 - u) ** e) ** (1 / e)  # noqa: E731
    assert np.any(np.diff(g(0.27)) < 0)
    assert np.all(np.diff(g(CPW_MIN_ETA)) >= 0)


@settings(max_examples=20, deadline=None)
@given(risk=DISTORTIONS, seed=SEEDS)
def test_released_clip_leaves_every_measure_but_cvar_as_it_is(risk, seed):
    """The released code's clip is a CVaR weight: it must not turn wang or pow into neutral."""
    fr = sample_fractions("iqn", _key(seed), 2, 32)
    clipped = np.asarray(full_set_weights(risk, fr, released_clip=True))
    plain = np.asarray(full_set_weights(risk, fr))
    if risk.kind == "cvar":
        ref = np.asarray(fr.widths) * np.minimum((np.asarray(fr.tau) < risk.param)
                                                 / risk.param, 5.0)
        np.testing.assert_allclose(clipped, ref, rtol=1e-5, atol=1e-7)
    else:
        np.testing.assert_array_equal(clipped, plain)
        for kind, gap_weight in (("mqn", "count"), ("mqn", "width"), ("iqn", "count")):
            critic = FakeCritic(_square, kind, gap_weight)
            args = (None, OBS, ACT, risk, _key(seed), 64, "iqn")
            np.testing.assert_array_equal(
                np.asarray(estimate_risk(critic, *args, released_clip=True)),
                np.asarray(estimate_risk(FakeCritic(_square, kind, gap_weight), *args)))


@settings(max_examples=20, deadline=None)
@given(risk=DISTORTIONS, seed=SEEDS, scheme=st.sampled_from(["iqn", "uniform", "fixed"]))
def test_full_set_weights_sum_to_one(risk, seed, scheme):
    _check_full_set_weights_sum_to_one(risk, seed, scheme)


@settings(max_examples=20, deadline=None)
@given(risk=DISTORTIONS)
def test_distortion_is_increasing_and_inverted_by_cumulative_weight(risk):
    _check_distortion(risk)


@pytest.mark.parametrize("risk", CPW, ids=str)
def test_cpw_distortion(risk):
    _check_distortion(risk)
    _check_full_set_weights_sum_to_one(risk, 0, "iqn")


def test_distortion_closed_forms():
    u = np.linspace(0.05, 0.95, 19)
    np.testing.assert_allclose(np.asarray(RiskMeasure("cvar", 0.3).distort(u)), 0.3 * u,
                               rtol=1e-6)
    wang = np.asarray(RiskMeasure("wang", -0.7).distort(jnp.asarray(u, jnp.float32)))
    from scipy.stats import norm

    np.testing.assert_allclose(wang, norm.cdf(ndtri(u) - 0.7), atol=1e-5)
    # risk-averse wang (beta < 0) reads lower fractions than u
    assert np.all(wang < u)
    # cvar puts all mass below eta
    h = np.asarray(RiskMeasure("cvar", 0.3).cumulative_weight(jnp.asarray([0.15, 0.3, 0.6])))
    np.testing.assert_allclose(h, [0.5, 1.0, 1.0], rtol=1e-6)


@pytest.mark.parametrize("spec", ["cvar:0", "cvar:1.5", "foo", "cvar:abc", "neutral:1",
                                  "cvar:-0.1", "cvar:nan", "cpw:0", "cpw:0.2", "cpw:0.27",
                                  "wang:inf", "cvar:"])
def test_parse_errors(spec):
    with pytest.raises(ValueError):
        RiskMeasure.parse(spec)


@pytest.mark.parametrize("spec,kind,param", [
    ("cvar:1", "cvar", 1.0), ("cvar:0.1", "cvar", 0.1), ("neutral", "neutral", 1.0),
    ("wang:-0.75", "wang", -0.75), ("cpw:0.71", "cpw", 0.71), ("pow:-2", "pow", -2.0),
    (f"cpw:{CPW_MIN_ETA}", "cpw", CPW_MIN_ETA),
    (" CVaR:0.25 ", "cvar", 0.25),
])
def test_parse_ok(spec, kind, param):
    risk = RiskMeasure.parse(spec)
    assert (risk.kind, risk.param) == (kind, pytest.approx(param))
    assert RiskMeasure.parse(str(risk)) == risk


# ---------------------------------------------------------------------------------------------
# 6. width: CVaR from K fractions on (0, eta) agrees with the dense full-set average
# ---------------------------------------------------------------------------------------------

_ETAS = (0.1, 0.25, 0.6)


@functools.partial(jax.jit, static_argnums=0)
def _cvar_readings(anchor, params, obs, act, key):
    critic = tiny_critic(anchor=anchor, gap_weight="width", grid_size=64)
    dense = critic.quantiles(params, obs, act, fixed_fractions(obs.shape[0], 2048))
    est = {str(eta): estimate_risk(critic, params, obs, act, RiskMeasure("cvar", eta), key, 64,
                                   "iqn") for eta in _ETAS}
    return dense, est


@pytest.mark.parametrize("anchor", ["bottom", "median"])
def test_width_cvar_from_partial_set_matches_dense_average(anchor):
    params = random_params(tiny_critic(anchor=anchor), seed=21)
    rng = np.random.default_rng(3)
    obs = rng.standard_normal((8, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1, 1, (8, ACT_DIM)).astype(np.float32)
    dense, est = _cvar_readings(anchor, params, obs, act, _key(5))
    dense = np.asarray(dense)  # [2, 8, 2048]
    tau = (np.arange(2048) + 0.5) / 2048
    spread = dense.max(-1) - dense.min(-1)  # the quantile scale of each critic and input
    assert np.all(spread > 1.0)
    for eta in _ETAS:
        reference = dense[..., tau < eta].mean(-1)  # [2, 8]
        value = np.asarray(est[str(eta)])
        assert value.shape == reference.shape
        assert np.all(np.abs(value - reference) <= 5e-3 * spread), eta


def test_only_a_low_tail_cvar_lets_a_reader_skip_cells():
    """`low_tail` (a reader of a full set may skip the cells the weights leave at zero) holds
    for CVaR_eta with eta <= 0.25, whose full-set weights are zero above eta, and for no
    measure that weights every cell."""
    assert RiskMeasure.parse("cvar:0.1").low_tail and RiskMeasure.parse("cvar:0.25").low_tail
    for spec in ("cvar:0.5", "cvar:1", "neutral", "wang:-0.75", "cpw:0.71", "pow:-2"):
        assert not RiskMeasure.parse(spec).low_tail, spec
    fractions = sample_fractions("iqn", _key(3), 4, 64)
    weights = np.asarray(full_set_weights(RiskMeasure.parse("cvar:0.1"), fractions))
    assert np.all(weights[np.asarray(fractions.tau) >= 0.1] == 0)

