"""Policy files of `mqncqr export`, and their loader: NumPy and the standard library only.

    from mqncqr.policy_file import load_policy
    policy = load_policy("runs/tp/policy.npz")
    action = policy.act(obs)            # obs [..., S] -> [..., A] float32, the evaluation action
    action = policy.sample(obs, rng)    # with `export --stochastic`: the training policy's draw

This module imports neither JAX nor the rest of the package's networks (importing it imports
`mqncqr`, whose `__init__` is empty), so it may also be copied next to code that has NumPy
alone. A policy file is an `.npz` archive (no pickle; read with `allow_pickle=False`):

* `header`: UTF-8 JSON as uint8, with `format` ("mqncqr-policy"), `version`, `policy` (the
  kind, below), `algorithm`, `obs_dim`, `act_dim`, `stochastic`, `networks` (per network its
  layer list: `name`, `in`, `out`, `activation`), `parameters` (the kind's constants),
  `action_box` (the box the actions lie in: what `mqncqr evaluate` hands to its env, which
  maps [-1, 1] onto its own action space), `evaluation` (the action in words), `run_config`
  (the run's config.json), `mqncqr_version` and `checkpoint` (`name`, `step`, `sha256`);
* `LAYER.kernel` [in, out] and `LAYER.bias` [out], float32, for each layer: y = act(x W + b).

Kinds, computed in float32 as the JAX actors are (equal to `evaluate`'s actions up to
float32 rounding):

* `tanh-gaussian` (mqn-cqr, iqn-cqr, cql, bc): h = trunk(obs); act = tanh(mean(h)); sample
  = tanh(mean(h) + exp(clip(log_std(h), *log_std_clip)) * noise), noise =
  rng.standard_normal([..., A], float32) (the `log_std` network only with `--stochastic`).
* `vae-perturbation` (oraac): base = decoder([obs, z]); a = clip(base + perturbation_scale *
  perturbation([obs, base]), -1, 1). act: z = 0 (one candidate, no critic, no random draw);
  sample: z = clip(rng.standard_normal([..., latent_dim], float32), -latent_clip,
  latent_clip), the behaviour sample the actor is trained on.

Anything else (another format version, a truncated or damaged archive, a file that is not a
policy file) raises :class:`PolicyFileError` with one line naming the file.
"""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np

FORMAT = "mqncqr-policy"
VERSION = 1
ACTIVATIONS = {"relu": lambda x: np.maximum(x, 0), "tanh": np.tanh, "identity": lambda x: x}
# per kind: its networks, each with the width of its input (a function of the header) and
# of its output; the networks the stochastic draw alone needs; the kind's constants
KINDS = {
    "tanh-gaussian": {
        "networks": {"trunk": (lambda h: h["obs_dim"], None),
                     "mean": ("trunk", lambda h: h["act_dim"]),
                     "log_std": ("trunk", lambda h: h["act_dim"])},
        "stochastic_only": ("log_std",),
        "parameters": ("log_std_clip",),
    },
    "vae-perturbation": {
        "networks": {"decoder": (lambda h: h["obs_dim"] + h["parameters"]["latent_dim"],
                                 lambda h: h["act_dim"]),
                     "perturbation": (lambda h: h["obs_dim"] + h["act_dim"],
                                      lambda h: h["act_dim"])},
        "stochastic_only": (),
        "parameters": ("latent_dim", "latent_clip", "perturbation_scale"),
    },
}
HEADER_KEYS = ("format", "version", "policy", "algorithm", "obs_dim", "act_dim", "stochastic",
               "networks", "parameters")
ZIP_MAGIC = b"PK\x03\x04"


class PolicyFileError(ValueError):
    """A file that this loader cannot read as a policy; the message names it and why."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = path, problem


class Policy:
    """A loaded policy: `act(obs)`, and `sample(obs, rng)` where the file has the stochastic
    head. `header` is the file's JSON header."""

    def __init__(self, header: dict, arrays: dict, path="<policy>"):
        _check(header, arrays, path)
        self.header, self.path = header, path
        self.obs_dim, self.act_dim = header["obs_dim"], header["act_dim"]
        self.algorithm, self.kind = header["algorithm"], header["policy"]
        self.stochastic = header["stochastic"]
        self._networks = {name: [(arrays[f"{layer['name']}.kernel"],
                                  arrays[f"{layer['name']}.bias"],
                                  ACTIVATIONS[layer["activation"]]) for layer in layers]
                          for name, layers in header["networks"].items()
                          if name in KINDS[self.kind]["networks"]}  # those _check read

    def act(self, obs) -> np.ndarray:
        """The deterministic evaluation action: obs [..., S] -> float32 [..., A]."""
        obs = self._observations(obs)
        if self.kind == "tanh-gaussian":
            return np.tanh(self._apply("mean", self._apply("trunk", obs)))
        return self._perturbed(obs, np.zeros(obs.shape[:-1] + (self._latent_dim,), np.float32))

    def sample(self, obs, rng=None) -> np.ndarray:
        """A draw of the stochastic policy (rng: a numpy Generator or a seed) -> [..., A]."""
        if not self.stochastic:
            raise ValueError(f"{self.path} holds the deterministic action only; export the "
                             "run with --stochastic to sample")
        obs, rng = self._observations(obs), np.random.default_rng(rng)
        if self.kind == "tanh-gaussian":
            h = self._apply("trunk", obs)
            low, high = self.header["parameters"]["log_std_clip"]
            mean, log_std = self._apply("mean", h), self._apply("log_std", h)
            std = np.exp(np.clip(log_std, np.float32(low), np.float32(high)))
            return np.tanh(mean + std * rng.standard_normal(mean.shape, np.float32))
        clip = np.float32(self.header["parameters"]["latent_clip"])
        latent = rng.standard_normal(obs.shape[:-1] + (self._latent_dim,), np.float32)
        return self._perturbed(obs, np.clip(latent, -clip, clip))

    @property
    def _latent_dim(self) -> int:
        return self.header["parameters"]["latent_dim"]

    def _perturbed(self, obs, latent):
        base = self._apply("decoder", np.concatenate([obs, latent], axis=-1))
        shift = self._apply("perturbation", np.concatenate([obs, base], axis=-1))
        scale = np.float32(self.header["parameters"]["perturbation_scale"])
        return np.clip(base + scale * shift, np.float32(-1), np.float32(1))

    def _apply(self, network: str, x):
        for kernel, bias, activation in self._networks[network]:
            x = activation(x @ kernel + bias)
        return x

    def _observations(self, obs) -> np.ndarray:
        obs = np.asarray(obs, np.float32)  # as `evaluate` feeds its JAX policy
        if obs.ndim == 0 or obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observations of shape {obs.shape}: this policy reads "
                             f"[..., {self.obs_dim}]")
        return obs


def load_policy(path) -> Policy:
    """The policy in `path`; PolicyFileError (a ValueError) naming the file and the problem."""
    header, arrays = read_policy_file(path)
    return Policy(header, arrays, path)


def read_policy_file(path) -> tuple[dict, dict]:
    """(header, arrays) of a policy file, its archive checked but not its layers."""
    try:
        with open(path, "rb") as f:
            magic = f.read(len(ZIP_MAGIC))
    except OSError as err:
        raise PolicyFileError(path, f"cannot be read: {err.strerror or err}") from None
    if magic != ZIP_MAGIC:
        raise PolicyFileError(path, "not a policy file (not a NumPy .npz archive)" if magic
                              else "empty file, not a policy file")
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as err:
        raise PolicyFileError(path, f"truncated or damaged archive ({err})") from None
    raw = arrays.pop("header", None)
    if raw is None:
        raise PolicyFileError(path, "not a policy file (an .npz archive without a header)")
    try:
        header = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PolicyFileError(path, f"damaged header ({err})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise PolicyFileError(path, f"not a policy file (its header's format is not {FORMAT!r})")
    if header.get("version") != VERSION:
        raise PolicyFileError(path, f"{FORMAT} format version {header.get('version')!r}; this "
                              f"loader reads version {VERSION} (export the run again with "
                              "this mqncqr, or load it with the mqncqr that wrote it)")
    return header, arrays


def encode_policy(header: dict, networks: dict) -> bytes:
    """The bytes of a policy file (its writer: `mqncqr.export`). header: the fields of the
    module docstring but `format`, `version` and `networks`; networks: name -> [(kernel,
    bias, activation), ...]. Checked as `load_policy` checks a file."""
    header = {"format": FORMAT, "version": VERSION, **header, "networks": {}}
    arrays = {}
    for network, layers in networks.items():
        header["networks"][network] = []
        for i, (kernel, bias, activation) in enumerate(layers):
            name = f"{network}.{i}"
            arrays[f"{name}.kernel"] = np.asarray(kernel, np.float32)
            arrays[f"{name}.bias"] = np.asarray(bias, np.float32)
            header["networks"][network].append(
                {"name": name, "in": int(np.shape(kernel)[0]), "out": int(np.shape(kernel)[1]),
                 "activation": activation})
    _check(header, arrays, "<policy being written>")
    text = np.frombuffer(json.dumps(header, indent=1).encode("utf-8"), np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, header=text, **arrays)
    return buffer.getvalue()


def _check(header: dict, arrays: dict, path) -> None:
    """Raise PolicyFileError where the header and the arrays do not make a policy."""
    missing = [key for key in HEADER_KEYS if key not in header]
    if missing:
        raise PolicyFileError(path, f"damaged header: no {', '.join(missing)}")
    if not all(type(header[k]) is int and header[k] > 0 for k in ("obs_dim", "act_dim")) \
            or not isinstance(header["stochastic"], bool) \
            or not isinstance(header["networks"], dict):
        raise PolicyFileError(path, "damaged header: obs_dim, act_dim, stochastic or networks "
                              "of the wrong type")
    kind = KINDS.get(header["policy"]) if isinstance(header["policy"], str) else None
    if kind is None:
        raise PolicyFileError(path, f"policy kind {header['policy']!r} unknown to this loader "
                              f"(it reads {', '.join(KINDS)})")
    given = header["parameters"]
    if not isinstance(given, dict) or not set(kind["parameters"]) <= set(given):
        raise PolicyFileError(path, f"damaged header: {header['policy']} needs the parameters "
                              f"{', '.join(kind['parameters'])}")
    if "latent_dim" in given and not (type(given["latent_dim"]) is int
                                      and given["latent_dim"] > 0):
        raise PolicyFileError(path, f"damaged header: latent_dim {given['latent_dim']!r}")
    networks = header["networks"]
    for network, (width_in, width_out) in kind["networks"].items():
        if network not in networks:
            if network in kind["stochastic_only"] and not header["stochastic"]:
                continue
            raise PolicyFileError(path, f"damaged header: no network {network!r}")
        layers = networks[network]
        if not isinstance(layers, list) or not layers:
            raise PolicyFileError(path, f"damaged header: network {network!r} has no layers")
        width = networks[width_in][-1]["out"] if isinstance(width_in, str) else width_in(header)
        for layer in layers:
            width = _check_layer(layer, arrays, width, path)
        if width_out is not None and width != width_out(header):
            raise PolicyFileError(path, f"network {network!r} ends with width {width}, not "
                                  f"{width_out(header)}")


def _check_layer(layer, arrays: dict, width: int, path) -> int:
    """The output width of one checked layer that reads inputs of `width`."""
    if not isinstance(layer, dict) or not {"name", "in", "out", "activation"} <= set(layer):
        raise PolicyFileError(path, f"damaged header: layer {layer!r}")
    name = layer["name"]
    if layer["activation"] not in ACTIVATIONS:
        raise PolicyFileError(path, f"layer {name}: activation {layer['activation']!r} unknown "
                              f"(this loader knows {', '.join(ACTIVATIONS)})")
    kernel, bias = arrays.get(f"{name}.kernel"), arrays.get(f"{name}.bias")
    if kernel is None or bias is None:
        raise PolicyFileError(path, f"damaged: layer {name} has no kernel or bias array")
    if (kernel.dtype != np.float32 or bias.dtype != np.float32 or kernel.ndim != 2
            or kernel.shape != (width, layer["out"]) or layer["in"] != width
            or bias.shape != kernel.shape[1:]):
        raise PolicyFileError(path, f"damaged: layer {name} has a {kernel.dtype} kernel "
                              f"{kernel.shape} and a {bias.dtype} bias {bias.shape}; its header "
                              f"says [{layer['in']}, {layer['out']}] reading width {width} "
                              "(float32)")
    return kernel.shape[1]

