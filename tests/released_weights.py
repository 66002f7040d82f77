"""The fixed weights of tests/fixtures/released_update.npz, regenerated from its seed.

NumPy only: `scripts/released_crosscheck.py` writes these weights into the authors' released
PyTorch networks to record the fixture, and tests/test_released_crosscheck.py writes the same
ones into the project's networks to compare (and checks them against the fixture's
`checksum/...`).
"""

from __future__ import annotations

import zlib

import numpy as np

# hopper sizes, the release's widths: obs 11, act 3, batch B 64, N = N' = 32 fractions,
# hidden 256 (the release's baseline net is 256 wide whatever the hidden size), embedding 64,
# M 10 actions per source for the penalty
SIZES = dict(obs=11, act=3, batch=64, n=32, hidden=256, embed=64, m=10)
CRITICS = ("zf1", "zf2", "target_zf1", "target_zf2")
POLICIES = ("policy", "target_policy")
LAYER_NORMS = ("base_fc.1", "tau_fc.1", "merge_fc.1", "baseline_net.1")


def release_layout(sizes: dict = SIZES) -> dict:
    """The release's parameters: network -> [(torch name, torch shape)], Linear weights as
    [out, in]. scripts/released_crosscheck.py checks it against the release's modules."""
    s, a, h, e = sizes["obs"], sizes["act"], sizes["hidden"], sizes["embed"]
    critic = [("base_fc.0.weight", (h, s + a)), ("base_fc.0.bias", (h,)),
              ("base_fc.1.weight", (h,)), ("base_fc.1.bias", (h,)),
              ("tau_fc.0.weight", (h, e)), ("tau_fc.0.bias", (h,)),
              ("tau_fc.1.weight", (h,)), ("tau_fc.1.bias", (h,)),
              ("merge_fc.0.weight", (h, h)), ("merge_fc.0.bias", (h,)),
              ("merge_fc.1.weight", (h,)), ("merge_fc.1.bias", (h,)),
              ("last_fc.0.weight", (1, h)), ("last_fc.0.bias", (1,)),
              ("baseline_net.0.weight", (256, s + a)), ("baseline_net.0.bias", (256,)),
              ("baseline_net.1.weight", (256,)), ("baseline_net.1.bias", (256,)),
              ("baseline_net.3.weight", (1, 256)), ("baseline_net.3.bias", (1,))]
    policy = [("linear1.weight", (h, s)), ("linear1.bias", (h,)),
              ("linear2.weight", (h, h)), ("linear2.bias", (h,)),
              ("mean_linear.weight", (a, h)), ("mean_linear.bias", (a,)),
              ("log_std_linear.weight", (a, h)), ("log_std_linear.bias", (a,))]
    return {**{net: critic for net in CRITICS}, **{net: policy for net in POLICIES}}


def codac_layout(sizes: dict = SIZES) -> dict:
    """CODAC's IQN critic (`distributional.networks.QuantileMlp` of JasonMa2016/CODAC), the
    same trunk as the release's critic with a plain output layer."""
    trunk = [(name, shape) for name, shape in release_layout(sizes)["zf1"]
             if name.split(".")[0] in ("base_fc", "tau_fc", "merge_fc")]
    return {"codac": trunk + [("last_fc.weight", (1, sizes["hidden"])), ("last_fc.bias", (1,))]}


def release_weights(seed: int = 0, sizes: dict = SIZES, layout: dict | None = None) -> dict:
    """Fixed float32 weights: network -> {torch name: array of its torch shape}, for the
    networks of `layout` (`release_layout` by default).

    Each parameter has its own generator, seeded by (seed, crc32 of "network.name"), so the
    values do not depend on the order they are made in. Linear weights and biases ~
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (PyTorch's default scale); LayerNorm scales 1 + 0.2 N(0,1)
    and shifts 0.2 N(0,1), so that both are exercised. Every network, target ones included,
    gets weights of its own.
    """
    weights = {}
    for net, params in (release_layout(sizes) if layout is None else layout).items():
        shapes = dict(params)
        weights[net] = {}
        for name, shape in params:
            rng = np.random.default_rng([seed, zlib.crc32(f"{net}.{name}".encode())])
            module, kind = name.rsplit(".", 1)
            if module in LAYER_NORMS:
                value = (1.0 if kind == "weight" else 0.0) + 0.2 * rng.standard_normal(shape)
            else:
                bound = 1.0 / np.sqrt(shapes[f"{module}.weight"][1])
                value = rng.uniform(-bound, bound, shape)
            weights[net][name] = value.astype(np.float32)
    return weights


def weight_checksums(weights: dict) -> dict:
    """network -> [sum, sum of squares] of all its weights, in float64."""
    return {net: [sum(float(np.sum(v, dtype=np.float64)) for v in values.values()),
                  sum(float(np.sum(np.square(v, dtype=np.float64))) for v in values.values())]
            for net, values in weights.items()}
