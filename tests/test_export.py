"""`mqncqr export`: the policy file's actions against the evaluator's JAX actions, its
stochastic draws, its header, its NumPy-only loader and its refusals.

The runs are made the way `train` leaves them (config.json and msgpack checkpoints by
`train.save_checkpoint`) from initialised states with every parameter moved off its initial
value, so that no bias is zero and `last` and `best` differ."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mqncqr.algos import ALGORITHMS, get_algorithm
from mqncqr.export import EXPORTERS, export_run
from mqncqr.io import write_json_atomic
from mqncqr.networks import VAE, TanhGaussianActor
from mqncqr.policy_file import VERSION, PolicyFileError, load_policy, read_policy_file
from mqncqr.train import RunArgs, load_run, save_checkpoint

OBS_DIM, ACT_DIM = 3, 2
CRITIC = dict(hidden=16, embed_dim=8, n_quantiles=8, n_target_quantiles=8, batch_size=32)
TINY = {"mqn-cqr": dict(CRITIC, actor_hidden=16, n_risk_quantiles=8, num_penalty_actions=2),
        "cql": dict(hidden=16, actor_hidden=16, batch_size=32, num_penalty_actions=2),
        "oraac": dict(CRITIC, vae_hidden=(16, 16), perturb_hidden=(16, 8)),
        "bc": dict(actor_hidden=16, batch_size=32)}
TINY["iqn-cqr"] = TINY["mqn-cqr"]
# float32 rounding: the NumPy and XLA matmuls and tanh round differently (measured up to
# 3e-7 on actions in [-1, 1]); a wrong layer, bias or activation is off by far more
ATOL = 1e-6


def _moved(state, seed: int):
    """`state` with N(0, 0.1^2) added to every float leaf."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: x + 0.1 * rng.standard_normal(np.shape(x)).astype(x.dtype)
                        if jnp.issubdtype(x.dtype, jnp.floating) else x, state)


def fake_run(root, name: str, best: bool = True):
    """A run directory of `name` with checkpoints/last.msgpack (and best.msgpack)."""
    algo = get_algorithm(name)
    config = dataclasses.replace(algo.default_config(), **TINY[name])
    state = algo.init(config, OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
    out = root / name
    (out / "checkpoints").mkdir(parents=True)
    write_json_atomic(out / "config.json", {
        "algo": algo.name, "run": dataclasses.asdict(RunArgs(algo=algo.name)),
        "config": dataclasses.asdict(config),
        "dataset": {"source": "test", "size": 0, "obs_dim": OBS_DIM, "act_dim": ACT_DIM}})
    loop = {"step": 40, "chunk": 1, "best_step": None, "best_score": None}
    save_checkpoint(out / "checkpoints" / "last.msgpack", _moved(state, 1), loop)
    if best:
        save_checkpoint(out / "checkpoints" / "best.msgpack", _moved(state, 2),
                        dict(loop, step=20))
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """name -> (run dir, policy file of `last`, {checkpoint: the evaluator's jitted action})."""
    root = tmp_path_factory.mktemp("runs")
    made = {}
    for name in ALGORITHMS:
        out = fake_run(root, name)
        path, _ = export_run(out)
        evaluators = {}
        for checkpoint in ("last", "best"):
            algo, config, _, state, _ = load_run(out, checkpoint)  # as `evaluate` loads it
            evaluators[checkpoint] = jax.jit(lambda obs, a=algo, c=config, s=state:
                                             a.act(c, s, obs))
        made[name] = out, path, evaluators
    return made


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_algorithm_has_an_exporter(name):
    assert get_algorithm(name).act in EXPORTERS


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
@settings(max_examples=8, deadline=None)
@given(obs=hnp.arrays(np.float32, st.sampled_from([(1, OBS_DIM), (9, OBS_DIM)]),
                      elements=st.floats(-4, 4, width=32)))
def test_exported_actions_equal_the_evaluators(runs, name, obs):
    _, path, evaluators = runs[name]
    got = load_policy(path).act(obs)
    want = np.asarray(evaluators["last"](obs))
    assert got.dtype == np.float32 and got.shape == (len(obs), ACT_DIM)
    np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_any_leading_axes_and_the_best_checkpoint(runs, name, tmp_path, capsys):
    out, path, evaluators = runs[name]
    obs = np.random.default_rng(0).normal(size=(2, 5, OBS_DIM)).astype(np.float32)
    policy = load_policy(path)
    np.testing.assert_allclose(policy.act(obs), evaluators["last"](obs), rtol=0, atol=ATOL)
    np.testing.assert_allclose(policy.act(obs[0, 0]), evaluators["last"](obs[0, 0]), atol=ATOL)
    code, printed, _ = run_cli(["export", str(out), "--checkpoint", "best", "--out",
                                str(tmp_path / "best.npz")], capsys)
    assert code == 0 and f"wrote {tmp_path / 'best.npz'}" in printed and "step 20" in printed
    best = load_policy(tmp_path / "best.npz").act(obs)
    np.testing.assert_allclose(best, evaluators["best"](obs), rtol=0, atol=ATOL)
    assert np.abs(best - policy.act(obs)).max() > 100 * ATOL  # the test tells them apart


@pytest.mark.parametrize("name", ["bc", "oraac"])
def test_stochastic_draws_are_the_training_policys(runs, name, tmp_path):
    out = runs[name][0]
    path, _ = export_run(out, tmp_path / "policy.npz", stochastic=True)
    policy = load_policy(path)
    algo, config, _, state, _ = load_run(out)
    obs = np.random.default_rng(3).normal(size=(64, OBS_DIM)).astype(np.float32)
    got = policy.sample(obs, np.random.default_rng(7))
    if name == "bc":  # tanh(mean + std * noise), noise drawn as the loader documents
        mean, log_std = TanhGaussianActor(ACT_DIM, config.actor_hidden).apply(
            state.actor_params, obs)
        noise = np.random.default_rng(7).standard_normal(mean.shape, np.float32)
        want = jnp.tanh(mean + jnp.exp(log_std) * noise)
    else:  # the decoder at a clipped N(0, 1) latent, then the perturbation actor
        vae = config.vae(ACT_DIM)
        noise = np.random.default_rng(7).standard_normal((64, vae.latent_dim), np.float32)
        latent = np.clip(noise, -config.latent_clip, config.latent_clip)
        base = vae.apply(state.vae_params, obs, latent, method=VAE.decode)
        want = config.actor(ACT_DIM).apply(state.actor_params, obs, base)
    np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)
    assert np.abs(got - policy.act(obs)).max() > 0.01  # a draw, not the mean
    with pytest.raises(ValueError, match="--stochastic"):
        load_policy(runs[name][1]).sample(obs, 0)


def test_the_header_records_the_run(runs):
    out, path, _ = runs["oraac"]
    header = load_policy(path).header
    checkpoint = (out / "checkpoints" / "last.msgpack").read_bytes()
    assert header["checkpoint"] == {"name": "last", "step": 40,
                                    "sha256": hashlib.sha256(checkpoint).hexdigest()}
    assert header["run_config"] == json.loads((out / "config.json").read_text())
    assert (header["format"], header["version"], header["algorithm"]) == (
        "mqncqr-policy", VERSION, "oraac")
    assert (header["obs_dim"], header["act_dim"], header["stochastic"]) == (OBS_DIM, ACT_DIM,
                                                                            False)
    assert header["action_box"] == {"low": [-1.0] * ACT_DIM, "high": [1.0] * ACT_DIM}
    assert header["parameters"] == {"latent_dim": 2 * ACT_DIM, "latent_clip": 0.5,
                                    "perturbation_scale": 0.25}
    assert [layer["activation"] for layer in header["networks"]["decoder"]] == [
        "relu", "relu", "tanh"]
    assert header["mqncqr_version"]
    assert not list(out.glob(".policy.npz*"))  # the temporary file was renamed


def test_the_loader_imports_no_jax(runs):
    path = runs["cql"][1]
    code = ("import sys, numpy as np; from mqncqr.policy_file import load_policy; "
            f"p = load_policy({str(path)!r}); a = p.act(np.zeros((4, {OBS_DIM}))); "
            "import mqncqr; print(a.shape, sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('jax', 'jaxlib', 'flax')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)
    assert done.stdout.strip() == f"(4, {ACT_DIM}) []"


def _rewrite(path, dest, edit):
    """`path`'s policy file with edit(header, arrays) applied, written to `dest` directly."""
    header, arrays = read_policy_file(path)
    edit(header, arrays)
    text = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(dest, header=text, **arrays)
    return dest


def test_damaged_and_foreign_files_are_refused_in_one_line(runs, tmp_path):
    good = runs["bc"][1]
    raw = good.read_bytes()
    cases = {
        "version 2": (_rewrite(good, tmp_path / "v2.npz",
                               lambda h, a: h.update(version=2)), "version 2"),
        "truncated": (tmp_path / "cut.npz", "truncated"),
        "text": (tmp_path / "notes.txt", "not a policy file"),
        "empty": (tmp_path / "empty.npz", "empty"),
        "bare npz": (tmp_path / "bare.npz", "without a header"),
        "other format": (_rewrite(good, tmp_path / "other.npz",
                                  lambda h, a: h.update(format="x")), "not a policy file"),
        "no layer": (_rewrite(good, tmp_path / "nolayer.npz",
                              lambda h, a: a.pop("trunk.1.kernel")), "trunk.1"),
        "wrong shape": (_rewrite(good, tmp_path / "shape.npz",
                                 lambda h, a: a.update({"mean.0.bias": np.zeros(5, np.float32)})),
                        "mean.0"),
        "missing": (tmp_path / "missing.npz", "cannot be read"),
    }
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "empty.npz").write_bytes(b"")
    np.savez(tmp_path / "bare.npz", x=np.zeros(3))
    for label, (path, needle) in cases.items():
        with pytest.raises(PolicyFileError) as err:
            load_policy(path)
        message = str(err.value)
        assert message.startswith(f"{path}: ") and needle in message, (label, message)
        assert "\n" not in message, label


def test_cli_errors_are_one_line_and_overwrite_nothing(runs, tmp_path, capsys):
    code, _, err = run_cli(["export", str(tmp_path / "nowhere")], capsys)
    assert_one_line_error(code, err, "not found")
    out = fake_run(tmp_path, "bc", best=False)
    code, printed, _ = run_cli(["export", str(out)], capsys)
    assert code == 0 and f"wrote {out / 'policy.npz'}: bc policy (deterministic)" in printed
    before = (out / "policy.npz").read_bytes()
    code, _, err = run_cli(["export", str(out), "--checkpoint", "best", "--out",
                            str(out / "policy.npz")], capsys)
    assert_one_line_error(code, err, "best.msgpack not found")
    code, _, err = run_cli(["export", str(out), "--out", str(tmp_path / "no" / "p.npz")],
                           capsys)
    assert_one_line_error(code, err, "does not exist")
    assert (out / "policy.npz").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == ["checkpoints", "config.json",
                                                     "policy.npz"]
