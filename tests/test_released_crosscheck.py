"""`--preset released-code` against one update of the authors' released PyTorch code.

tests/fixtures/released_update.npz is one update of `distributional/wcql.py` of
Baichenjia/MQN-offline (hopper sizes: obs 11, act 3, B 64, N 32, hidden 256; the
hopper-medium-cvar0.1 row: min_z_weight 10, Lagrange 10, actor lr 3e-5, learned temperature),
recorded by `scripts/released_crosscheck.py` from the release's own code with weights from a
fixed NumPy seed (`tests/released_weights.py`, regenerated here) and every random draw
fixed, once in float32 as the release runs and once in float64; beside it, CODAC's IQN critic
(`QuantileMlp` of JasonMa2016/CODAC) at the same inputs. Here the project's `mqn_cqr.update`,
unjitted, gets the same weights and, through `jax.random`, the same draws, and must reproduce
every recorded quantity. No PyTorch is needed.

Tolerances (`relative_error`: the largest difference over the quantity's largest size):
* float64 on both sides: TOL64 = 2e-7. The two compute the same update, so they agree to
  float64 rounding (1e-11 and below for Z and log-probabilities) but for the project's float32
  parts: log alpha and log alpha' are float32 in its state (2e-8 - 5e-8 relative) and its
  cosine embedding is a polynomial good to 7e-9. This is the strict check: the numerical
  details the preset aligns move the numbers by 2e-5 and more (and running the temperature
  step last instead of first by 3e-5 - 8e-5), far above it
  (`test_the_two_numerical_details_the_preset_aligns_are_measurable`).
* float32 on both sides (`float32_allowance`): TOL32 = 1e-5 of each quantity's size (about
  80 float32 epsilons: both sides round, with different kernels, through a few layers; most
  quantities agree to 1e-6 or better; the project's float32 Adam bias correction, 1 - 0.999 in
  float32, moves its first step of log alpha and log alpha' by 6.6e-6); GRAD_TOL32 = 3e-5 of
  the network's whole gradient for a gradient leaf (a leaf is a sum over the batch's rows,
  up to 61,440 with the penalty's actions, which XLA's CPU reductions add with float32 errors
  up to 1e-4 - 1e-3 of a small leaf, as do the release's own for some leaves); and for a
  log-probability, TANH_ULPS float32 ulps of tanh carried through log(1 - tanh^2) on top (at
  a saturated action, tanh 0.9992, one ulp of tanh moves it by 8e-5).
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from released_weights import codac_layout, release_weights, weight_checksums

from mqncqr.algos import mqn_cqr
from mqncqr.algos.common import cql_penalty_actions
from mqncqr.algos.presets import apply_presets
from mqncqr.data.dataset import Batch
from mqncqr.fractions import Fractions, iqn_fractions
from mqncqr.losses import cql_gap, cql_ood_logsumexp, quantile_huber_loss
from mqncqr.networks import TanhGaussianActor, tanh_gaussian_sample

_ROOT = pathlib.Path(__file__).resolve().parents[1]
FIXTURE = _ROOT / "tests" / "fixtures" / "released_update.npz"

TOL64 = 2e-7
TOL32 = 1e-5
GRAD_TOL32 = 3e-5
TANH_ULPS = 8
KEY = jax.random.PRNGKey(0)
# torch module of the release -> flax path in the project's critic / actor
CRITIC_PATHS = {"base_fc.0": ("QuantileTrunk_0", "Dense_0"),
                "base_fc.1": ("QuantileTrunk_0", "LayerNorm_0"),
                "tau_fc.0": ("QuantileTrunk_0", "Dense_1"),
                "tau_fc.1": ("QuantileTrunk_0", "LayerNorm_1"),
                "merge_fc.0": ("QuantileTrunk_0", "Dense_2"),
                "merge_fc.1": ("QuantileTrunk_0", "LayerNorm_2"),
                "last_fc.0": ("QuantileTrunk_0", "Dense_3"),
                "baseline_net.0": ("Dense_1",), "baseline_net.1": ("LayerNorm_0",),
                "baseline_net.3": ("Dense_0",)}
# CODAC's IQN critic (`QuantileMlp`): the same trunk, a plain output layer
CODAC_PATHS = {**{k: v for k, v in CRITIC_PATHS.items() if not k.startswith("baseline_net")},
               "last_fc": ("QuantileTrunk_0", "Dense_3")}
ACTOR_PATHS = {"linear1": ("Dense_0",), "linear2": ("Dense_1",), "mean_linear": ("Dense_2",),
               "log_std_linear": ("Dense_3",)}


def released_config(**overrides) -> mqn_cqr.MQNCQRConfig:
    """The preset and the task row the fixture was recorded with (diagnostics off: they draw
    random actions of their own)."""
    config = apply_presets(mqn_cqr.MQNCQRConfig(), ["released-code", "hopper-medium-cvar0.1"])
    return dataclasses.replace(config, batch_size=64, diagnostics_batch=0, **overrides)


def flax_leaf(torch_name: str, paths: dict) -> tuple[tuple, bool]:
    """(flax path, transposed?) of a torch parameter name: Linear weight -> kernel.T."""
    module, kind = torch_name.rsplit(".", 1)
    path = paths[module]
    if "LayerNorm" in path[-1]:
        return path + ({"weight": "scale", "bias": "bias"}[kind],), False
    return path + ({"weight": "kernel", "bias": "bias"}[kind],), kind == "weight"


def to_flax(torch_params: dict, paths: dict) -> dict:
    params = {}
    for name, value in torch_params.items():
        path, transposed = flax_leaf(name, paths)
        node = params
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = jnp.asarray(value.T if transposed else value)
    return {"params": params}


def leaf(tree, torch_name: str, paths: dict):
    path, transposed = flax_leaf(torch_name, paths)
    for part in ("params",) + path:
        tree = tree[part]
    return np.asarray(tree).T if transposed else np.asarray(tree)


def _key_id(key) -> bytes:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.asarray(key).tobytes()  # a traced key fails here: the update must run unjitted


def draw_table(fx: dict) -> dict:
    """key -> (kind, range, value): the release's draws, keyed by the project's use of its
    update key (`mqn_cqr.update`: keys[0] prediction, [1] target, [2] target policy, [3]
    penalty actions (uniform, pi(s), pi(s')), [6] penalty index, [7] actor, [8] risk)."""
    keys = jax.random.split(KEY, 10)
    uniform_key, pi_key, next_key = jax.random.split(keys[3], 3)
    unit, box = (0.0, 1.0), (-1.0, 1.0)
    table = [(keys[0], "uniform", unit, "pred_u"), (keys[1], "uniform", unit, "target_u"),
             (keys[2], "normal", None, "next_noise"),
             (uniform_key, "uniform", box, "random_actions"), (pi_key, "normal", None, "pi_noise"),
             (next_key, "normal", None, "pi_next_noise"),
             (keys[6], "randint", None, "penalty_index"), (keys[7], "normal", None, "actor_noise"),
             (keys[8], "uniform", unit, "risk_u")]
    return {_key_id(k): (kind, span, fx[f"draws/{name}"]) for k, kind, span, name in table}


def install_draws(monkeypatch, fx) -> set:
    """Patch jax.random's uniform, normal and randint to answer from the fixture's draws by
    key; any other draw fails. Returns the set of the keys drawn from, as they are."""
    table, used = draw_table(fx), set()

    def answer(kind, key, shape, span=None):
        entry = table.get(_key_id(key))
        assert entry is not None, f"a {kind} draw of shape {shape} the release does not make"
        used.add(_key_id(key))
        want_kind, want_span, value = entry
        assert (kind, tuple(shape)) == (want_kind, value.shape), (kind, shape, value.shape)
        assert span is None or span == want_span, (span, want_span)
        return jnp.asarray(value)

    monkeypatch.setattr(jax.random, "uniform", lambda key, shape=(), dtype=None, minval=0.0,
                        maxval=1.0: answer("uniform", key, shape, (minval, maxval)))
    monkeypatch.setattr(jax.random, "normal",
                        lambda key, shape=(), dtype=None: answer("normal", key, shape))
    monkeypatch.setattr(jax.random, "randint", lambda key, shape, minval, maxval, dtype=None:
                        answer("randint", key, shape).astype(jnp.int32))
    return used


@pytest.fixture(scope="module")
def fx() -> dict:
    with np.load(FIXTURE, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def project_state(config, fx, weights):
    """`mqn_cqr.init`'s state with the release's weights (fresh optimiser states)."""
    state = mqn_cqr.init(config, int(fx["meta/obs"]), int(fx["meta/act"]), KEY)
    critics = lambda nets: jax.tree.map(  # noqa: E731
        lambda *xs: jnp.stack(xs), *(to_flax(weights[n], CRITIC_PATHS) for n in nets))
    new = dict(critic_params=critics(("zf1", "zf2")),
               target_critic_params=critics(("target_zf1", "target_zf2")),
               actor_params=to_flax(weights["policy"], ACTOR_PATHS),
               target_actor_params=to_flax(weights["target_policy"], ACTOR_PATHS))
    for name, tree in new.items():
        old = getattr(state, name)
        assert jax.tree.structure(tree) == jax.tree.structure(old), name
        assert jax.tree.map(jnp.shape, tree) == jax.tree.map(jnp.shape, old), name
    return state.replace(**new)


def batch_of(fx) -> Batch:
    return Batch(*(jnp.asarray(fx[f"inputs/{k}"])
                   for k in ("obs", "actions", "rewards", "next_obs", "dones")))


def recording_optimizers(store: dict):
    """`mqn_cqr._optimizers` whose updates keep the gradients they are given."""
    optimizers = mqn_cqr._optimizers

    def wrap(tx, name):
        def update(grads, opt_state, params=None):
            store[name] = grads
            return tx.update(grads, opt_state, params)
        return optax.GradientTransformation(tx.init, update)

    return lambda config: tuple(wrap(tx, name) for tx, name in zip(
        optimizers(config), ("actor", "critic", "alpha", "lagrange"), strict=True))


def relative_error(got, want) -> float:
    """max |got - want| over the largest |want| (the quantity's size)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, (got.shape, want.shape)
    return float(np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-30))


def first_reads(config, fx, state) -> dict:
    """Z of the twin critics at the dataset actions and the log-probabilities of every sample,
    read with the project's functions (after `install_draws`)."""
    keys = jax.random.split(KEY, 10)
    b, n, m = (int(fx[f"meta/{k}"]) for k in ("batch", "n", "m"))
    eps, batch = config.tanh_log_prob_eps, batch_of(fx)
    actor = TanhGaussianActor(int(fx["meta/act"]), config.actor_hidden)
    pred = iqn_fractions(keys[0], b, n)
    _, next_logp = tanh_gaussian_sample(
        keys[2], *actor.apply(state.target_actor_params, batch.next_obs), eps=eps)
    _, ood_logq = cql_penalty_actions(keys[3], actor, state.actor_params, batch.obs,
                                      batch.next_obs, m, eps)  # [B, 3M]
    _, actor_logp = tanh_gaussian_sample(keys[7], *actor.apply(state.actor_params, batch.obs),
                                         eps=eps)
    return {"out/z_pred": config.critic_net.quantiles(state.critic_params, batch.obs,
                                                      batch.actions, pred),  # [2, B, N]
            "out/next_logp": next_logp, "out/actor_logp": actor_logp,
            "out/pi_logp": ood_logq[:, m:2 * m], "out/pi_next_logp": ood_logq[:, 2 * m:]}


def project_quantities(config, fx, weights, monkeypatch) -> dict:
    """One project update on the fixture's inputs and draws, and the quantities the fixture
    records, under its names: the update's own numbers (its metrics, new temperature and
    multiplier, the gradients its optimisers receive) and the intermediate ones read with the
    project's functions beside it."""
    state, batch = project_state(config, fx, weights), batch_of(fx)
    used = install_draws(monkeypatch, fx)
    grads = {}
    monkeypatch.setattr(mqn_cqr, "_optimizers", recording_optimizers(grads))
    new_state, metrics = mqn_cqr.update(config, state, batch, KEY)
    assert len(used) == len(draw_table(fx)), "the update skipped some of the release's draws"

    keys = jax.random.split(KEY, 10)
    b, n, m = (int(fx[f"meta/{k}"]) for k in ("batch", "n", "m"))
    critic, eps = config.critic_net, config.tanh_log_prob_eps
    actor = TanhGaussianActor(int(fx["meta/act"]), config.actor_hidden)
    out = first_reads(config, fx, state)
    pred, targ = iqn_fractions(keys[0], b, n), iqn_fractions(keys[1], b, n)
    z_pred = out["out/z_pred"]
    # the TD target (eq. 18) with the temperature this update used
    next_action, next_logp = tanh_gaussian_sample(
        keys[2], *actor.apply(state.target_actor_params, batch.next_obs), eps=eps)
    z_next = jnp.min(critic.quantiles(state.target_critic_params, batch.next_obs, next_action,
                                      targ), axis=0)
    target = batch.rewards[:, None] + config.gamma * (1 - batch.dones)[:, None] * (
        z_next - metrics["alpha"] * next_logp[:, None])
    # the penalty's sampled actions, read at the prediction's set at the drawn index
    ood_action, ood_logq = cql_penalty_actions(keys[3], actor, state.actor_params, batch.obs,
                                               batch.next_obs, m, eps)  # [B, 3M, A], [B, 3M]
    index = int(fx["draws/penalty_index"])
    z_ood = critic.quantiles(state.critic_params, batch.obs[:, None], ood_action, Fractions(
        pred.tau[:, None], pred.widths[:, None]))[..., index]  # [2, B, 3M]
    actor_action, _ = tanh_gaussian_sample(
        keys[7], *actor.apply(state.actor_params, batch.obs), eps=eps)
    z_actor = critic.quantiles(new_state.critic_params, batch.obs, actor_action,
                               iqn_fractions(keys[8], b, n))  # the updated critics
    out.update({
        "out/tau_hat": pred.tau, "out/target_weights": targ.weights, "out/z_target": target,
        "out/qr_loss": jnp.stack([quantile_huber_loss(z, pred.tau, target, targ.weights)
                                  for z in z_pred]),
        "out/z_ood": jnp.moveaxis(z_ood.reshape(2, b, 3, m), 2, 1),  # [2, 3, B, M]
        "out/logsumexp": cql_ood_logsumexp(z_ood, ood_logq),
        "gap": jnp.stack([cql_gap(z_ood[k], ood_logq, z_pred[k]) for k in range(2)]),
        "out/next_action": next_action, "out/pi_action": ood_action[:, m:2 * m],
        "out/pi_next_action": ood_action[:, 2 * m:], "out/actor_action": actor_action,
        "out/z_actor": z_actor,
        # the update's own numbers
        "update/qr_loss": metrics["qr_loss"], "update/critic_loss": metrics["critic_loss"],
        "update/cql_gap": metrics["cql_gap"], "update/actor_loss": metrics["actor_loss"],
        "out/alpha": metrics["alpha"], "out/log_alpha": new_state.log_alpha,
        "out/log_alpha_prime": new_state.log_alpha_prime,
        "grad/log_alpha": grads["alpha"], "grad/log_alpha_prime": grads["lagrange"]})
    for key in fx:
        parts = key.split("/")
        if parts[0] in ("grad", "gradnorm") and len(parts) == 3:
            net, name = parts[1], parts[2]
            if net in ("zf1", "zf2"):
                tree = jax.tree.map(lambda x, k=int(net == "zf2"): x[k], grads["critic"])
                g = leaf(tree, name, CRITIC_PATHS)
            else:
                g = leaf(grads["actor"], name, ACTOR_PATHS)
            out[key] = g if parts[0] == "grad" else np.linalg.norm(g)
    return {k: np.asarray(v) for k, v in out.items()}


def codac_quantities(fx, weights) -> dict:
    """The project's IQN critic (`--algo codac` with the preset) with the weights of CODAC's
    `QuantileMlp` at the fixture's states, actions and the release's prediction fractions:
    Z and the gradient of its mean, under the fixture's `codac/...` names ({} when the
    fixture was recorded without CODAC)."""
    if "codac/out/z" not in fx:
        return {}
    critic = released_config(critic="iqn").critic_net
    params = jax.tree.map(lambda x: x[None], to_flax(weights["codac"], CODAC_PATHS))
    batch = batch_of(fx)
    tau = jnp.asarray(fx["out/tau_hat"])

    def mean_z(params):
        z = critic.quantiles(params, batch.obs, batch.actions, Fractions(tau, jnp.ones_like(tau)))
        return jnp.mean(z), z[0]

    (loss, z), grads = jax.value_and_grad(mean_z, has_aux=True)(params)
    out = {"codac/out/z": z, "codac/out/loss": loss}
    for key in fx:
        kind, _, name = key.partition("codac/")[2].partition("/")
        if key.startswith("codac/grad"):
            g = leaf(jax.tree.map(lambda x: x[0], grads), name, CODAC_PATHS)
            out[key] = g if kind == "grad" else np.linalg.norm(g)
    return {k: np.asarray(v) for k, v in out.items()}


def release_quantities(fx, dtype: str) -> dict:
    """The release's numbers in `dtype` ("float32": as it runs; "float64": the same update in
    float64), with the update-level ones in the project's form: sums and means over the twin
    critics, and each critic's gap from its penalty term (alpha' = 1 at the start, so
    loss_k - qr_k = w gap_k - threshold)."""
    prefix = "f64/" if dtype == "float64" else ""
    got = {k[len(prefix):]: v for k, v in fx.items() if k.startswith(prefix)
           and k[len(prefix):].split("/")[0] in ("out", "grad", "gradnorm", "codac")}
    config = released_config()
    qr, loss = got["out/qr_loss"].astype(np.float64), got["out/critic_loss"].astype(np.float64)
    gap = (loss - qr + config.lagrange_threshold) / config.min_z_weight
    return {**got, "update/qr_loss": qr.mean(), "update/critic_loss": loss.sum(),
            "update/cql_gap": gap.mean(), "update/actor_loss": got["out/actor_loss"], "gap": gap}


def in_float64(fx: dict, weights: dict) -> tuple[dict, dict]:
    """The fixture's inputs and draws and the weights in float64 (the same values)."""
    wide = lambda v: v.astype(np.float64) if v.dtype == np.float32 else v  # noqa: E731
    return ({k: wide(v) for k, v in fx.items()},
            {net: {k: wide(v) for k, v in values.items()} for net, values in weights.items()})


@pytest.fixture(scope="module")
def weights(fx) -> dict:
    seed = int(fx["meta/seed"])
    return {**release_weights(seed), **release_weights(seed, layout=codac_layout())}


@pytest.fixture(scope="module")
def project64(fx, weights) -> dict:
    """The project's update in float64 (jax_enable_x64)."""
    with jax.enable_x64(True), pytest.MonkeyPatch.context() as monkeypatch:
        fx64, weights64 = in_float64(fx, weights)
        fx64["out/tau_hat"] = fx["f64/out/tau_hat"]  # CODAC's fractions in that run
        return {**project_quantities(released_config(), fx64, weights64, monkeypatch),
                **codac_quantities(fx64, weights64)}


@pytest.fixture(scope="module")
def project32(fx, weights) -> dict:
    with pytest.MonkeyPatch.context() as monkeypatch:
        return {**project_quantities(released_config(), fx, weights, monkeypatch),
                **codac_quantities(fx, weights)}


def test_the_fixture_weights_regenerate_from_the_seed(fx, weights):
    for net, sums in weight_checksums(weights).items():
        np.testing.assert_allclose(sums, fx[f"checksum/{net}"], rtol=1e-12, err_msg=net)
    # the gaps' ReLU inputs keep clear of its kink by far more than float32 rounding (else a
    # gap alive on one side and dead on the other would move its whole gradient)
    assert float(fx["meta/kink_margin"]) > 1e-6


def test_every_recorded_quantity_is_compared(fx, project32):
    recorded = set(release_quantities(fx, "float32")) | set(release_quantities(fx, "float64"))
    unchecked = recorded - set(project32) - {"out/critic_loss", "out/actor_loss",
                                             "out/alpha_loss"}  # compared as update/...
    assert not unchecked, f"recorded but not compared: {sorted(unchecked)}"


def test_in_float64_the_project_computes_the_released_update(fx, project64):
    want = release_quantities(fx, "float64")
    errors = {k: relative_error(v, want[k]) for k, v in project64.items()}
    worst = sorted(errors, key=lambda k: -errors[k])
    assert errors[worst[0]] < TOL64, "relative errors: " + ", ".join(
        f"{k} {errors[k]:.2g}" for k in worst[:12])


def tanh_rounding(action) -> np.ndarray:
    """TANH_ULPS float32 ulps of tanh(u) (2^-24 below 1) carried through log(1 - tanh(u)^2),
    whose slope in tanh is 2 tanh / (1 - tanh^2), summed over the action. [..., A] -> [...]."""
    y = np.abs(np.asarray(action, np.float64))
    return TANH_ULPS * 2.0**-24 * np.sum(2 * y / (1 - y**2), axis=-1)


def float32_allowance(name: str, want: dict) -> np.ndarray:
    """The absolute difference float32 rounding allows in quantity `name` (see the module's
    docstring): TOL32 of its size, or GRAD_TOL32 of its network's whole gradient for a
    gradient leaf;
    plus, for a log-probability, `tanh_rounding` of its action, and for the penalty's
    logsumexp over a state's actions (1-Lipschitz in each), the largest of theirs."""
    parts = name.split("/")
    network = (f"gradnorm/{parts[1]}/" if parts[0] in ("grad", "gradnorm") and len(parts) == 3
               else "codac/gradnorm/" if name.startswith("codac/grad") else None)
    if network is not None:
        norms = [v for k, v in want.items() if k.startswith(network)]
        return np.asarray(GRAD_TOL32 * np.linalg.norm(norms))
    allowed = TOL32 * np.max(np.abs(want[name]))
    if name.endswith("_logp"):
        allowed = allowed + tanh_rounding(want[name[:-len("logp")] + "action"])
    if name == "out/logsumexp":
        sampled = np.concatenate([want["out/pi_action"], want["out/pi_next_action"]], axis=1)
        allowed = allowed + np.max(tanh_rounding(sampled), axis=-1)  # [B], per state
    return np.asarray(allowed)


def test_in_float32_the_project_reproduces_the_released_update(fx, project32):
    want = release_quantities(fx, "float32")
    ratios = {k: float(np.max(np.abs(np.asarray(v, np.float64) - want[k])
                              / float32_allowance(k, want))) for k, v in project32.items()}
    worst = sorted(ratios, key=lambda k: -ratios[k])
    assert ratios[worst[0]] <= 1, "differences over float32 rounding (as a share of it): " + (
        ", ".join(f"{k} {ratios[k]:.2g}" for k in worst[:12]))


@pytest.mark.parametrize("detail, dtype", [("layer_norm_eps", "float64"),
                                           ("layer_norm_eps", "float32"),
                                           ("tanh_log_prob_eps", "float64")])
def test_the_two_numerical_details_the_preset_aligns_are_measurable(fx, weights, detail, dtype):
    """With the project's own default for either detail (LayerNorm epsilon 1e-6, the exact
    tanh correction), Z or the log-probabilities lose the agreement by far more than TOL64
    in float64; the LayerNorm epsilon by more than float32 rounding allows in float32 too
    (2.3e-5 of Z's size). (The tanh one, 1e-6 added to 1 - tanh^2, is a few float32 ulps of
    tanh at the saturated samples, which is all float32 resolves there.)"""
    config = released_config(**{detail: getattr(mqn_cqr.MQNCQRConfig(), detail)})
    wide = dtype == "float64"
    data, params = in_float64(fx, weights) if wide else (fx, weights)
    with jax.enable_x64(wide), pytest.MonkeyPatch.context() as monkeypatch:
        state = project_state(config, data, params)
        install_draws(monkeypatch, data)
        got = first_reads(config, data, state)
    want = release_quantities(fx, dtype)
    moved = ["out/z_pred"] if detail == "layer_norm_eps" else [k for k in got if "logp" in k]
    if wide:
        errors = {k: relative_error(got[k], want[k]) for k in moved}
        assert min(errors.values()) > 20 * TOL64, errors
    else:
        shares = {k: float(np.max(np.abs(np.asarray(got[k], np.float64) - want[k])
                                   / float32_allowance(k, want))) for k in moved}
        assert max(shares.values()) > 1.5, shares
