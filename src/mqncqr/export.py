"""`mqncqr export RUN_DIR`: a run's policy as a file that loads with NumPy alone.

The checkpoint is read by `train.load_run`, as `mqncqr evaluate` reads it, and the file holds
what the algorithm's evaluation action (`Algorithm.act`) computes; the format and its loader
are `mqncqr.policy_file`. Each evaluation action has an exporter here (`EXPORTERS`): one
that has none is refused, never approximated.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from mqncqr.algos import common, oraac
from mqncqr.io import read_json, write_bytes_atomic
from mqncqr.policy_file import encode_policy
from mqncqr.provenance import mqncqr_version

# TanhGaussianActor's log-std bounds (networks.py), which the stochastic draw applies
LOG_STD_CLIP = (-20.0, 2.0)


def _dense(params, names, activations) -> list:
    """[(kernel, bias, activation)] of the named flax Dense layers, in order."""
    layers = params["params"]
    return [(np.asarray(layers[n]["kernel"]), np.asarray(layers[n]["bias"]), activation)
            for n, activation in zip(names, activations, strict=True)]


def _by_index(params) -> list[str]:
    """Dense_0, Dense_1, ... of a compact flax module, in order."""
    return sorted(params["params"], key=lambda n: int(n.rsplit("_", 1)[1]))


def tanh_gaussian(config, state, stochastic: bool):
    """common.deterministic_action: tanh(mean) of the two-layer tanh-Gaussian actor."""
    *trunk, mean, log_std = _by_index(state.actor_params)
    networks = {"trunk": _dense(state.actor_params, trunk, ["relu"] * len(trunk)),
                "mean": _dense(state.actor_params, [mean], ["identity"])}
    if stochastic:
        networks["log_std"] = _dense(state.actor_params, [log_std], ["identity"])
    return ("tanh-gaussian", networks, {"log_std_clip": list(LOG_STD_CLIP)},
            "tanh(mean(obs)) of the tanh-Gaussian actor")


def vae_perturbation(config, state, stochastic: bool):
    """oraac.act: the VAE decoder at latent 0, then the perturbation actor; one candidate,
    no critic and no random draw (the stochastic draw: BCQ's clipped latent, oraac's
    `policy_action`)."""
    vae, actor = config.vae(state.act_dim), config.actor(state.act_dim)
    hidden = [f"decoder_{i}" for i in range(len(vae.hidden))]
    perturbation = _by_index(state.actor_params)
    networks = {
        "decoder": _dense(state.vae_params, hidden + ["decoder_out"],
                          ["relu"] * len(hidden) + ["tanh"]),
        "perturbation": _dense(state.actor_params, perturbation,
                               ["relu"] * (len(perturbation) - 1) + ["tanh"])}
    parameters = {"latent_dim": vae.latent_dim, "latent_clip": float(config.latent_clip),
                  "perturbation_scale": float(actor.scale)}
    return ("vae-perturbation", networks, parameters,
            "clip(a + perturbation_scale * perturbation(obs, a), -1, 1) with a = decoder(obs, "
            "latent 0): deterministic, one candidate, no critic")


# Algorithm.act -> its exporter: (config, state, stochastic) -> (kind, networks, parameters,
# the evaluation action in words)
EXPORTERS = {common.deterministic_action: tanh_gaussian, oraac.act: vae_perturbation}


def policy_bytes(algo, config, state, obs_dim: int, stochastic: bool = False,
                 **header) -> bytes:
    """A policy file of `algo`'s evaluation action at `state`; `header`: extra header fields."""
    exporter = EXPORTERS.get(algo.act)
    if exporter is None:
        raise ValueError(f"{algo.name}: no policy file for its evaluation action "
                         f"{algo.act.__module__}.{algo.act.__qualname__}")
    kind, networks, parameters, evaluation = exporter(config, state, stochastic)
    act_dim = state.act_dim
    return encode_policy(dict(
        policy=kind, algorithm=algo.name, obs_dim=obs_dim, act_dim=act_dim,
        stochastic=stochastic, parameters=parameters,
        action_box={"low": [-1.0] * act_dim, "high": [1.0] * act_dim}, evaluation=evaluation,
        **header), networks)


def export_run(run_dir, out=None, checkpoint: str = "last", stochastic: bool = False):
    """Write RUN_DIR's policy (its `last` or `best` checkpoint) to `out` (default
    RUN_DIR/policy.npz), atomically. Returns (path, header fields written)."""
    from mqncqr.train import load_run  # JAX: only when exporting

    run_dir = Path(run_dir)
    out = run_dir / "policy.npz" if out is None else Path(out)
    algo, config, _, state, loop = load_run(run_dir, checkpoint)
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; give the file to write")
    if not out.parent.is_dir():
        raise ValueError(f"--out {out}: its folder {out.parent} does not exist")
    source = run_dir / "checkpoints" / f"{checkpoint}.msgpack"  # what load_run read
    record = read_json(run_dir / "config.json")
    info = {"checkpoint": {"name": checkpoint, "step": loop["step"],
                           "sha256": hashlib.sha256(source.read_bytes()).hexdigest()},
            "mqncqr_version": mqncqr_version(), "run_config": record}
    write_bytes_atomic(out, policy_bytes(algo, config, state, record["dataset"]["obs_dim"],
                                         stochastic, **info))
    return out, dict(info, algorithm=algo.name, stochastic=stochastic)
