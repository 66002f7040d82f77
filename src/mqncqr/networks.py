"""Networks: the IQN and MQN critics and the tanh-Gaussian actor (eq. 12-14;
docs/algorithm.md#the-critics).

Networks are built from shapes only. Every critic evaluates a *sorted* set of fractions per
input; reading quantiles anywhere else (single fractions, sets on (0, eta)) goes through
:meth:`Critic.quantiles`, which knows what each gap weighting allows.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from mqncqr.fractions import Fractions

ANCHORS = ("bottom", "median")
MATMUL_DTYPES = ("float32", "bfloat16")


# The critics' third layer (role "mix", where the FLOP are) and ScalarQ read their input as
# rows [R, K] (R the product of the lead axes): a weight gradient then contracts one axis
# instead of several, which spares XLA's CPU backend a transposing copy of the output
# gradient per matmul (docs/performance.md#matmul-layouts-the-fraction-embedding-bf16).

# the critics' LayerNorm epsilon by default (flax's; the released PyTorch code's is 1e-5: the
# field `layer_norm_eps`)
LAYER_NORM_EPSILON = 1e-6


def dense_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None,
                      *, dtype=None, as_rows: bool = False):
    """nn.Dense's matmul: inputs cast to `dtype` with an fp32 result when one is given (bf16
    with fp32 accumulation, `--matmul-dtype bfloat16`); with `as_rows`, lhs [..., K] read as
    rows [R, K] and the result reshaped back."""
    if dtype is not None:
        lhs, rhs, preferred_element_type = lhs.astype(dtype), rhs.astype(dtype), jnp.float32
    lead = lhs.shape[:-1]
    (contracting, rhs_contracting), batch = dimension_numbers
    as_rows = as_rows and len(lead) > 1 and contracting == (lhs.ndim - 1,) and batch == ((), ())
    if as_rows:
        lhs = lhs.reshape(-1, lhs.shape[-1])  # [R, K]
        dimension_numbers = (((1,), rhs_contracting), batch)
    if (as_rows and dtype is None and precision is None
            and preferred_element_type is None and rhs_contracting == (0,) and rhs.ndim == 2):
        return rows_matmul(lhs, rhs).reshape(lead + rhs.shape[-1:])
    out = jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision,
                              preferred_element_type=preferred_element_type)
    return out.reshape(lead + out.shape[-1:]) if as_rows else out


@jax.custom_vjp
def rows_matmul(x, w):
    """x [R, K] @ w [K, F] -> [R, F], whose weight gradient x^T g reads a transposed copy of
    x: XLA's CPU backend runs a dot that contracts the rows of both operands on a slower
    kernel than YNNPACK's, so the copy (an `optimization_barrier` keeps it) pays for itself
    (docs/performance.md#matmul-layouts-the-fraction-embedding-bf16)."""
    return x @ w


def _rows_matmul_fwd(x, w):
    return x @ w, (x, w)


def _rows_matmul_bwd(residuals, g):
    x, w = residuals
    x_t = jax.lax.optimization_barrier(x.T)  # [K, R], materialised
    return jax.lax.dot_general(g, w, (((1,), (1,)), ((), ()))), x_t @ g  # [R, K], [K, F]


rows_matmul.defvjp(_rows_matmul_fwd, _rows_matmul_bwd)


bf16_dot_general = functools.partial(dense_dot_general, dtype=jnp.bfloat16)
rows_dot_general = functools.partial(dense_dot_general, as_rows=True)


def _dense(features: int, matmul_dtype: str = "float32", role: str = "other") -> nn.Dense:
    """nn.Dense with fp32 parameters; its matmul in `matmul_dtype` (fp32 out either way).
    role "mix": the critics' third layer, read as rows."""
    if matmul_dtype not in MATMUL_DTYPES:
        raise ValueError(f"matmul_dtype={matmul_dtype!r}: choose one of {MATMUL_DTYPES}")
    as_rows = role == "mix"
    dtype = jnp.bfloat16 if matmul_dtype == "bfloat16" else None
    if not as_rows and dtype is None:
        return nn.Dense(features)
    return nn.Dense(features, dot_general=functools.partial(dense_dot_general, dtype=dtype,
                                                            as_rows=as_rows))


GAP_WEIGHTS = ("count", "width")
NONNEGS = ("relu", "softplus")


# Taylor coefficients of cos(y) in z = y^2, highest first; on |y| <= pi/2 the first
# omitted term, z^7 / 14!, is below 7e-9.
_COS_TAYLOR = tuple((-1) ** k / math.factorial(2 * k) for k in range(6, -1, -1))


def cosine_embedding(tau, embed_dim: int):
    """cos(pi i tau) for i = 1..embed_dim: tau [...] -> [..., embed_dim] (IQN's embedding).

    XLA's CPU cosine reduces each argument (up to pi * embed_dim) by itself, a visible share
    of an MQN-CQR update. Reduced by multiples of pi instead, the argument needs no
    approximation: with n the integer nearest x = i tau, cos(pi x) = (-1)^n cos(pi (x - n)),
    x - n is exact in floats, and |pi (x - n)| <= pi/2 takes a short polynomial: faster
    (docs/performance.md#matmul-layouts-the-fraction-embedding-bf16), and about 3x closer to
    the exact cosine than `jnp.cos` of the rounded product pi i tau (`tests/test_networks.py`).
    """
    i = jnp.arange(1, embed_dim + 1, dtype=tau.dtype)  # [E]
    x = i * tau[..., None]  # [..., E]
    n = jnp.round(x)
    parity = n - 2.0 * jnp.floor(0.5 * n)  # 0 or 1: n is an exact integer in floats
    y = math.pi * (x - n)  # x - n is exact: |y| <= pi / 2
    z = y * y
    c = jnp.full_like(z, _COS_TAYLOR[0])
    for coef in _COS_TAYLOR[1:]:
        c = c * z + coef
    return (1.0 - 2.0 * parity) * c


class QuantileTrunk(nn.Module):
    """psi(s,a) * phi(tau) -> h -> out, the shared body of IQN and MQN (released code).

    Its three stages are methods so that a reader of one quantile can evaluate the last
    stage one fraction at a time (:meth:`fast.reads.read_index`); the layer names are those of
    the compact form (Dense_0 ... Dense_3), so parameters are unchanged.
    """

    hidden: int = 256
    embed_dim: int = 64
    matmul_dtype: str = "float32"  # of the three hidden layers, where the cost is
    layer_norm_eps: float = LAYER_NORM_EPSILON

    def setup(self):
        eps = self.layer_norm_eps
        self.Dense_0 = _dense(self.hidden, self.matmul_dtype)  # psi
        self.LayerNorm_0 = nn.LayerNorm(epsilon=eps)
        self.Dense_1 = _dense(self.hidden, self.matmul_dtype)  # phi
        self.LayerNorm_1 = nn.LayerNorm(epsilon=eps)
        self.Dense_2 = _dense(self.hidden, self.matmul_dtype, "mix")  # the product's layer
        self.LayerNorm_2 = nn.LayerNorm(epsilon=eps)
        self.Dense_3 = _dense(1)

    def state_action_features(self, obs, act):  # obs [..., S], act [..., A] -> psi [..., H]
        x = jnp.concatenate([obs, act], axis=-1)  # [..., S+A]
        return nn.relu(self.LayerNorm_0(self.Dense_0(x)))

    def fraction_features(self, tau):  # tau [..., N] -> phi [..., N, H]
        cos = cosine_embedding(tau, self.embed_dim)  # [..., N, E]
        return nn.sigmoid(self.LayerNorm_1(self.Dense_1(cos)))

    def mix(self, psi, phi):  # psi, phi broadcastable [..., H] -> [..., H]: the big matmul
        return self.Dense_2(psi * phi)

    def mix_at(self, psi, tau_j):  # psi [..., H], one fraction per input tau_j [...] -> [..., H]
        return self.mix(psi, self.fraction_features(tau_j[..., None])[..., 0, :])

    def finish(self, y):  # [..., H] -> [...]
        return self.Dense_3(nn.relu(self.LayerNorm_2(y)))[..., 0]

    def head(self, psi, phi):  # psi, phi broadcastable [..., H] -> [...]
        return self.finish(self.mix(psi, phi))

    def __call__(self, obs, act, tau):  # obs [..., S], act [..., A], tau [..., N]
        psi = self.state_action_features(obs, act)  # [..., H]
        return self.head(psi[..., None, :], self.fraction_features(tau))  # [..., N]


class IQNCritic(nn.Module):
    """Ordinary implicit quantile network: Z(s,a,tau) = out(s,a,tau); may cross."""

    hidden: int = 256
    embed_dim: int = 64
    matmul_dtype: str = "float32"
    layer_norm_eps: float = LAYER_NORM_EPSILON

    def setup(self):
        self.QuantileTrunk_0 = QuantileTrunk(self.hidden, self.embed_dim, self.matmul_dtype,
                                             self.layer_norm_eps)

    def column(self, y):  # mixed features [..., H] -> [...] (an IQN's quantile itself)
        return self.QuantileTrunk_0.finish(y)

    def __call__(self, obs, act, tau):  # -> [..., N]
        return self.QuantileTrunk_0(obs, act, tau)


def mqn_offsets(gaps, tau, anchor: str, gap_weight: str, gap_scale: float):
    """Turn non-negative gaps into offsets from the base (the triangular matrix of eq. 13).

    gaps, tau: [..., N] with tau sorted. Returns offsets [..., N], non-decreasing along N.
    `bottom`: offset_k = sum_{j<=k} c_j g_j. `median`: sums from 0.5 outwards, positive above
    and negative below. A cumulative sum is the triangular matrix product at O(N) cost.
    """
    n = tau.shape[-1]
    if gap_weight not in GAP_WEIGHTS:
        raise ValueError(f"unknown gap_weight {gap_weight!r}; choose one of {GAP_WEIGHTS}")
    if anchor == "bottom":
        if gap_weight == "count":
            c = jnp.full_like(tau, 1.0 / (10 * n))
        else:
            prev = jnp.concatenate([jnp.zeros_like(tau[..., :1]), tau[..., :-1]], axis=-1)
            c = gap_scale * (tau - prev)  # [..., N] first difference from the anchor 0
        return jnp.cumsum(c * gaps, axis=-1)
    if anchor == "median":
        up = tau >= 0.5  # [..., N]
        if gap_weight == "count":
            c_up = c_down = jnp.full_like(tau, 1.0 / (10 * n))
        else:
            prev = jnp.concatenate([jnp.full_like(tau[..., :1], 0.5), tau[..., :-1]], axis=-1)
            nxt = jnp.concatenate([tau[..., 1:], jnp.full_like(tau[..., :1], 0.5)], axis=-1)
            c_up = gap_scale * (tau - jnp.maximum(prev, 0.5))  # right Riemann sum above 0.5
            c_down = gap_scale * (jnp.minimum(nxt, 0.5) - tau)  # left Riemann sum below 0.5
        above = jnp.cumsum(jnp.where(up, c_up * gaps, 0.0), axis=-1)
        below = jnp.flip(jnp.cumsum(jnp.flip(jnp.where(up, 0.0, c_down * gaps), -1), -1), -1)
        return above - below
    raise ValueError(f"unknown anchor {anchor!r}; choose one of {ANCHORS}")


class MQNCritic(nn.Module):
    """Monotonic quantile network: Z = b(s,a) + offsets of non-negative gaps (eq. 12-13)."""

    hidden: int = 256
    embed_dim: int = 64
    anchor: str = "median"
    gap_weight: str = "width"
    gap_scale: float = 32.0
    nonneg: str = "softplus"
    matmul_dtype: str = "float32"
    layer_norm_eps: float = LAYER_NORM_EPSILON

    def setup(self):
        self.QuantileTrunk_0 = QuantileTrunk(self.hidden, self.embed_dim, self.matmul_dtype,
                                             self.layer_norm_eps)
        # the base value b(s, a); names as the compact form gave them (output layer first)
        self.Dense_0 = _dense(1)
        self.LayerNorm_0 = nn.LayerNorm(epsilon=self.layer_norm_eps)
        self.Dense_1 = _dense(self.hidden)

    def column(self, y):  # mixed features [..., H] -> [...] non-negative gaps
        raw = self.QuantileTrunk_0.finish(y)
        if self.nonneg == "relu":
            return nn.relu(raw)
        if self.nonneg == "softplus":
            return nn.softplus(raw)
        raise ValueError(f"unknown nonneg {self.nonneg!r}; choose one of {NONNEGS}")

    def base(self, obs, act):  # -> [..., 1]
        x = jnp.concatenate([obs, act], axis=-1)
        return self.Dense_0(nn.relu(self.LayerNorm_0(self.Dense_1(x))))

    def __call__(self, obs, act, tau):  # obs [..., S], act [..., A], tau [..., N] sorted
        trunk = self.QuantileTrunk_0
        psi = trunk.state_action_features(obs, act)  # [..., H]
        gaps = self.column(trunk.mix(psi[..., None, :], trunk.fraction_features(tau)))  # [.., N]
        return self.base(obs, act) + mqn_offsets(gaps, tau, self.anchor, self.gap_weight,
                                                 self.gap_scale)


def _grid_union(tau, anchor_tau: float, grid_size: int):
    """Sorted union of query fractions with grid_size - 1 points between anchor and queries.

    tau: [..., K] sorted. Returns (union [..., K + G - 1], positions of the queries [..., K]).
    """
    lo = jnp.minimum(tau[..., :1], anchor_tau)  # [..., 1]
    hi = jnp.maximum(tau[..., -1:], anchor_tau)  # [..., 1]
    m = jnp.arange(1, grid_size, dtype=tau.dtype) / grid_size  # [G-1]
    grid = lo + (hi - lo) * m  # [..., G-1]
    union = jnp.concatenate([tau, grid], axis=-1)  # [..., K+G-1]
    order = jnp.argsort(union, axis=-1, stable=True)
    rank = jnp.argsort(order, axis=-1, stable=True)  # where each element landed
    return jnp.take_along_axis(union, order, axis=-1), rank[..., : tau.shape[-1]]


@dataclasses.dataclass(frozen=True)
class Critic:
    """A critic module plus the rules for reading it; params may carry a leading ensemble axis.

    kind: `mqn` or `iqn`. `grid_size` is the number of quadrature cells used to read an MQN
    with `width` weighting at fractions that do not cover (0, 1).
    `layer_norm_eps`: the epsilon of every LayerNorm (flax's 1e-6 by default).
    """

    kind: str = "mqn"
    hidden: int = 256
    embed_dim: int = 64
    anchor: str = "median"
    gap_weight: str = "width"
    gap_scale: float = 32.0
    nonneg: str = "softplus"
    grid_size: int = 8
    matmul_dtype: str = "float32"
    layer_norm_eps: float = LAYER_NORM_EPSILON

    @property
    def module(self) -> nn.Module:
        if self.kind == "iqn":
            return IQNCritic(self.hidden, self.embed_dim, self.matmul_dtype, self.layer_norm_eps)
        if self.kind == "mqn":
            return MQNCritic(
                self.hidden, self.embed_dim, self.anchor, self.gap_weight, self.gap_scale,
                self.nonneg, self.matmul_dtype, self.layer_norm_eps,
            )
        raise ValueError(f"unknown critic kind {self.kind!r}; choose 'mqn' or 'iqn'")

    def init(self, key, obs_dim: int, act_dim: int, ensemble: int = 2):
        """Parameters stacked on a leading ensemble axis (twin critics by default)."""
        obs, act, tau = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim)), jnp.full((1, 4), 0.5)
        keys = jax.random.split(key, ensemble)
        return jax.vmap(lambda k: self.module.init(k, obs, act, tau))(keys)

    def evaluate_sorted(self, params, obs, act, tau):
        """Raw evaluation on a sorted set, for one parameter set. -> [..., N]."""
        return self.module.apply(params, obs, act, tau)

    def quantiles(self, params, obs, act, fractions: Fractions):
        """Z at `fractions` for every member of the ensemble. -> [E, ..., N].

        Under `count` the set must cover (0, 1) (a quantile depends on its index in it).
        Under `width` a partial set is read through a small grid between the anchor and it.
        """
        tau = fractions.tau
        # obs and act are broadcast together; tau is left as it is, so fractions shared by
        # many inputs (a penalty's single tau_c, the fixed diagnostic set) are embedded once.
        lead = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
        obs = jnp.broadcast_to(obs, lead + obs.shape[-1:])
        act = jnp.broadcast_to(act, lead + act.shape[-1:])
        self.check_readable(fractions)
        return self._quantiles(params, obs, act, tau, fractions.full)

    def check_readable(self, fractions: Fractions) -> None:
        """Raise ValueError if this critic cannot be read at `fractions`."""
        if self.kind == "mqn" and not fractions.full and self.gap_weight == "count":
            raise ValueError(
                "an MQN with gap_weight='count' can only be read inside a full sorted set "
                "of fractions on (0, 1); use gap_weight='width' to read partial sets"
            )

    def _quantiles(self, params, obs, act, tau, full: bool):
        """`quantiles` once obs and act share their lead shape."""
        gather = None
        if self.kind == "mqn" and not full:  # `width`: through the grid between anchor and tau
            tau, gather = self.grid_union(tau)
        z = jax.vmap(self.evaluate_sorted, in_axes=(0, None, None, None))(params, obs, act, tau)
        if gather is not None:
            z = jnp.take_along_axis(z, jnp.broadcast_to(gather, z.shape[:-1] + gather.shape[-1:]),
                                    -1)
        return z

    def base_values(self, params, obs, act):
        """An MQN's base value b(s, a) for every member of the ensemble. -> [E, ...]."""
        if self.kind != "mqn":
            raise ValueError("only an MQN critic has a base value")
        lead = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
        obs = jnp.broadcast_to(obs, lead + obs.shape[-1:])
        act = jnp.broadcast_to(act, lead + act.shape[-1:])
        module = self.module
        return jax.vmap(lambda p: module.apply(p, obs, act, method=MQNCritic.base)[..., 0])(
            params)

    def grid_union(self, tau):
        """Fractions tau [..., K] joined with the `grid_size` - 1 points between the anchor and
        them: (union [..., K + G - 1], positions of tau in it [..., K])."""
        return _grid_union(tau, 0.5 if self.anchor == "median" else 0.0, self.grid_size)

    def offset_weights(self, tau, index):
        """w with Z(tau)[..., index] = base + sum_j w_j column_j (the offsets are linear in
        the gaps). tau [..., N], index an int or an array of tau's lead shape -> [..., N]."""
        one_hot = jnp.broadcast_to(jax.nn.one_hot(index, tau.shape[-1], dtype=tau.dtype),
                                   tau.shape)
        return self.column_weights(tau, one_hot)

    def column_weights(self, tau, weights):
        """c with sum_k weights_k Z(tau)_k = sum_k weights_k base + sum_j c_j column_j: the
        transpose of the offsets' linear map applied to the weights (an IQN's columns are its
        quantiles: c = weights). tau, weights [..., N] -> [..., N]."""
        if self.kind == "iqn":
            return jnp.broadcast_to(weights, jnp.broadcast_shapes(tau.shape, weights.shape))
        offsets = lambda g: mqn_offsets(g, tau, self.anchor, self.gap_weight,  # noqa: E731
                                        self.gap_scale)
        primal = jnp.zeros(jnp.broadcast_shapes(tau.shape, weights.shape), tau.dtype)
        return jax.vjp(offsets, primal)[1](jnp.broadcast_to(weights, primal.shape))[0]

RELEASED_CRITIC = dict(anchor="bottom", gap_weight="count", nonneg="relu")


class TanhGaussianActor(nn.Module):
    """Two hidden ReLU layers, mean and log-std heads; log-std clipped to [-20, 2]."""

    act_dim: int
    hidden: int = 256

    @nn.compact
    def __call__(self, obs):  # obs [..., S]
        h = nn.relu(nn.Dense(self.hidden)(obs))
        h = nn.relu(nn.Dense(self.hidden)(h))
        mean = nn.Dense(self.act_dim)(h)  # [..., A]
        log_std = jnp.clip(nn.Dense(self.act_dim)(h), -20.0, 2.0)  # [..., A]
        return mean, log_std


def tanh_gaussian_sample(key, mean, log_std, num: int | None = None, eps: float = 0.0):
    """Reparameterised a = tanh(mean + std * noise) and log pi(a), with the tanh correction.

    mean, log_std: [..., A]. With `num`, draws that many actions per input. eps: see
    `tanh_gaussian_log_prob`. Returns action [..., (num,) A], log_prob [..., (num,)].
    """
    if num is not None:
        shape = mean.shape[:-1] + (num, mean.shape[-1])
        mean = jnp.broadcast_to(mean[..., None, :], shape)  # [..., M, A]
        log_std = jnp.broadcast_to(log_std[..., None, :], shape)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    return jnp.tanh(u), tanh_gaussian_log_prob(u, mean, log_std, eps)


def tanh_gaussian_log_prob(u, mean, log_std, eps: float = 0.0):
    """log pi(tanh(u)) = sum_A [log N(u; mean, std) - log(1 - tanh(u)^2)] for pre-tanh sample
    u [..., A] -> [...].

    eps = 0: log(1 - tanh(u)^2) exactly, written stably as 2 (log 2 - u - softplus(-2u)).
    eps > 0: log(1 - tanh(u)^2 + eps) as written, the released code's (and SAC
    implementations') form, 1e-6 there: it bounds the correction where tanh saturates.
    """
    gauss = -0.5 * ((u - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    if eps > 0:
        log_det = jnp.log(1.0 - jnp.square(jnp.tanh(u)) + eps)
    else:
        log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.sum(gauss - log_det, axis=-1)


def tanh_gaussian_log_prob_of_action(action, mean, log_std, eps: float = 1e-5):
    """log pi(a) of a given action in [-1, 1] (behaviour cloning): u = atanh(clip(a)).

    Actions on the box edge are pulled in by `eps`, where atanh is finite.
    """
    u = jnp.arctanh(jnp.clip(action, -1.0 + eps, 1.0 - eps))  # [..., A]
    return tanh_gaussian_log_prob(u, mean, log_std)


class ScalarQ(nn.Module):
    """Q(s, a): `layers` hidden ReLU layers, then one output (CQL's twin critics, 3 x 256)."""

    hidden: int = 256
    layers: int = 3

    @nn.compact
    def __call__(self, obs, act):  # obs [..., S], act [..., A] -> [...] (lead dims broadcast)
        lead = jnp.broadcast_shapes(obs.shape[:-1], act.shape[:-1])
        obs = jnp.broadcast_to(obs, lead + obs.shape[-1:])
        act = jnp.broadcast_to(act, lead + act.shape[-1:])
        h = jnp.concatenate([obs, act], axis=-1).reshape(-1, obs.shape[-1] + act.shape[-1])
        for _ in range(self.layers):
            h = nn.relu(nn.Dense(self.hidden)(h))  # [R, H]
        return nn.Dense(1)(h)[..., 0].reshape(lead)  # [...]


def ensemble_init(module: nn.Module, key, *example, ensemble: int = 2):
    """Parameters of `ensemble` independent copies of `module`, stacked on a leading axis."""
    return jax.vmap(lambda k: module.init(k, *example))(jax.random.split(key, ensemble))


def ensemble_apply(module: nn.Module, params, *inputs):
    """Every ensemble member on the same inputs. -> [E, ...]."""
    return jax.vmap(lambda p: module.apply(p, *inputs))(params)


class VAE(nn.Module):
    """BCQ-style conditional VAE of the behaviour policy (ORAAC): (s, a) -> z -> a.

    Encoder and decoder have two hidden ReLU layers; the decoder ends in tanh so decoded
    actions lie in [-1, 1]. The encoder's log-std is clipped to [-4, 15] as in BCQ.
    """

    act_dim: int
    latent_dim: int
    hidden: tuple[int, ...] = (750, 750)

    def setup(self):
        self.encoder = [nn.Dense(h) for h in self.hidden]
        self.encoder_mean = nn.Dense(self.latent_dim)
        self.encoder_log_std = nn.Dense(self.latent_dim)
        self.decoder = [nn.Dense(h) for h in self.hidden]
        self.decoder_out = nn.Dense(self.act_dim)

    def encode(self, obs, act):  # -> mean, log_std [..., L]
        h = jnp.concatenate([obs, act], axis=-1)
        for layer in self.encoder:
            h = nn.relu(layer(h))
        return self.encoder_mean(h), jnp.clip(self.encoder_log_std(h), -4.0, 15.0)

    def decode(self, obs, latent):  # -> action [..., A]
        h = jnp.concatenate([obs, latent], axis=-1)
        for layer in self.decoder:
            h = nn.relu(layer(h))
        return jnp.tanh(self.decoder_out(h))

    def __call__(self, obs, act, key):
        """Reconstruction, latent mean and log-std (the training pass)."""
        mean, log_std = self.encode(obs, act)
        latent = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return self.decode(obs, latent), mean, log_std


def vae_sample(vae: VAE, params, obs, key, clip: float = 0.5):
    """Decoded behaviour actions with the latent ~ N(0, 1) clipped to +-clip (BCQ)."""
    shape = obs.shape[:-1] + (vae.latent_dim,)
    latent = jnp.clip(jax.random.normal(key, shape), -clip, clip)  # [..., L]
    return vae.apply(params, obs, latent, method=VAE.decode)


class PerturbationActor(nn.Module):
    """ORAAC's actor: a = clip(a_vae + scale * tanh(f(s, a_vae)), -1, 1), f 400-300.

    `scale` = lambda * max_action; actions are in [-1, 1], so max_action = 1.
    """

    act_dim: int
    hidden: tuple[int, ...] = (400, 300)
    scale: float = 0.25

    @nn.compact
    def __call__(self, obs, base_action):  # [..., S], [..., A] -> [..., A]
        h = jnp.concatenate([obs, base_action], axis=-1)
        for width in self.hidden:
            h = nn.relu(nn.Dense(width)(h))
        shift = self.scale * jnp.tanh(nn.Dense(self.act_dim)(h))  # [..., A], |shift| <= scale
        return jnp.clip(base_action + shift, -1.0, 1.0)


def _symmetric_uniform(bound: float):
    """U(-bound, bound) initializer."""
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)
    return init


class ORAACCritic(nn.Module):
    """O-RAAC's own IQN critic (`DeterministicNN_IQN` in nuria95/O-RAAC,
    `oraaclib/util/neural_networks/neural_networks.py`, built by `experiments/oraac.py` from
    `json_params/ORAAC/*.json`): Z(s, a, tau) -> [..., N]; may cross.

    Read from that source:

    * state and action each through their own ReLU layers (`HIDDEN_UNITS_STATE`,
      `HIDDEN_UNITS_ACTION`: [256] in the halfcheetah and walker2d configs, [128] in the
      hopper ones), then psi = ReLU(Linear([s', a'])) of width `EMBEDDING_DIM` = 16;
    * phi(tau) = ReLU(Linear(cos(pi i tau), i = 0..15)): `TAU_EMBEDDING_DIM` = 16 cosines
      from `np.arange`, so i = 0 is a constant feature; ReLU, not the trunk's sigmoid, and no
      LayerNorm anywhere;
    * psi * phi through the extra ReLU layers `HIDDEN_UNITS_F` = [32], then a linear head;
    * initialisation (`parse_layers(..., normalized=True)` in `.../utilities.py`): every hidden
      kernel N(0, 0.1), biases PyTorch's default U(+-1/sqrt(fan_in)); the head's kernel
      U(+-3e-4), its bias 0.

    Layers are named `state_i`, `action_i`, `state_action`, `tau`, `f_i`, `head`.
    """

    state_hidden: tuple[int, ...] = (256,)
    action_hidden: tuple[int, ...] = (256,)
    embed_dim: int = 16
    cosine_features: int = 16
    f_hidden: tuple[int, ...] = (32,)

    def _layer(self, x, features: int, name: str):
        fan_in = x.shape[-1]
        return nn.relu(nn.Dense(features, kernel_init=nn.initializers.normal(0.1),
                                bias_init=_symmetric_uniform(1.0 / math.sqrt(fan_in)),
                                name=name)(x))

    @nn.compact
    def __call__(self, obs, act, tau):  # obs [..., S], act [..., A], tau [..., N] -> [..., N]
        s, a = obs, act
        for i, width in enumerate(self.state_hidden):
            s = self._layer(s, width, f"state_{i}")
        for i, width in enumerate(self.action_hidden):
            a = self._layer(a, width, f"action_{i}")
        psi = self._layer(jnp.concatenate([s, a], axis=-1), self.embed_dim, "state_action")
        # cos(pi i tau) for i = 0..C-1: the constant i = 0, then the project's cosines
        cos = jnp.concatenate([jnp.ones(tau.shape + (1,), tau.dtype),
                               cosine_embedding(tau, self.cosine_features - 1)], axis=-1)
        phi = self._layer(cos, self.embed_dim, "tau")  # [..., N, D]
        h = psi[..., None, :] * phi  # [..., N, D]
        for i, width in enumerate(self.f_hidden):
            h = self._layer(h, width, f"f_{i}")
        head = nn.Dense(1, kernel_init=_symmetric_uniform(3e-4),
                        bias_init=nn.initializers.zeros, name="head")
        return head(h)[..., 0]
