"""One update of the authors' released PyTorch code, recorded for the `released-code` preset.

Given a checkout of github.com/Baichenjia/MQN-offline and PyTorch, this builds the release's
agent (`distributional.wcql.WCQL`, its `QuantileDueling` critics and SAC's `GaussianPolicy`)
from the release's own code, writes fixed weights into it (`tests/released_weights.py`: a
NumPy seed per parameter), feeds it fixed inputs and, in place of every random draw of
`WCQL.update_parameters`, fixed numbers (`release_draws`), runs ONE update and writes what
goes in and what comes out to a small `.npz`:

* draws: the actor's noise at s, the target policy's at s', the target's, prediction's and
  actor's quantile fractions (`ptu.rand`), the penalty's uniform actions (`Tensor.uniform_`)
  and its policy noise at s and s' (`Normal.rsample`), its quantile index
  (`np.random.randint`). The update must draw nothing else: torch's and NumPy's generator
  states are checked unchanged afterwards;
* outputs: each critic's Z at the dataset actions, the TD target, the quantile Huber loss,
  the penalty's Z of the 30 sampled actions per state and their logsumexp, the critic
  losses, the critics' gradients (the small leaves whole, every leaf's norm), the actor
  loss and gradients, the log-probabilities of every sample, the new Lagrange multiplier
  and the new temperature (and their gradients).

It runs that update twice: in float32, as the release runs, and in float64 (`f64/...`), the
exact reference against which float32 rounding is measured on both sides. It also records
the smallest |input| of the critics' gap ReLU (`meta/kink_margin`): the seed is chosen so
that no gap lies within float32 rounding of the kink, where it could be alive on one side
and dead on the other.

tests/test_released_crosscheck.py reads that file and checks that the project's update
(`--preset released-code` with the hopper-medium-cvar0.1 row: min_z_weight 10, Lagrange 10,
actor lr 3e-5, learned temperature, CVaR_0.1) reproduces every quantity, without PyTorch.
The release's code is read and run from the checkout, never copied.

    python scripts/released_crosscheck.py /tmp/mqn-offline [--codac /tmp/codac]
        [--out tests/fixtures/released_update.npz] [--seed 2]

With `--codac`, a checkout of github.com/JasonMa2016/CODAC, it also records CODAC's IQN
critic (`QuantileMlp`, the critic of the project's `iqn-cqr` / `codac`) with weights of its
own at the same states, actions and fractions: Z and the gradient of its mean.

What it patches, and why: the release hard-codes CUDA in its networks' constructors
(`.to('cuda')`, `.cuda()`), so they are built with those calls sent to the CPU; `wandb` and
`gym`, imported but unused by the update, are stubbed when missing; `ptu.set_gpu_mode(False)`
is the release's own switch to the CPU; the float64 run sets torch's default dtype and makes
`torch.FloatTensor` (its inputs, its uniform actions) a DoubleTensor.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import types
from pathlib import Path

import numpy as np

# the fixture's weights, shared with the test that reads it (NumPy only)
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from released_weights import (  # noqa: E402
    SIZES,
    codac_layout,
    release_layout,
    release_weights,
    weight_checksums,
)

# the hopper-medium row of the per-task presets with CVaR_0.1 (WCQL's constructor arguments)
SETTINGS = dict(min_z_weight=10.0, lagrange_thresh=10.0, actor_lr=3e-5, risk_type="cvar",
                risk_param=0.1, use_automatic_entropy_tuning=True)
# seeds 0-4 give kink margins of 2.7e-7, 3.1e-6, 5.4e-6, 3.5e-6, 9.9e-7 (`kink_margin`)
SEED = 2
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "released_update.npz"


def release_draws(seed: int = 0, sizes: dict = SIZES) -> dict:
    """Fixed inputs (`inputs/...`) and random draws (`draws/...`) of one update, float32."""
    rng = np.random.default_rng([seed, 1])
    b, s, a, n, m = (sizes[k] for k in ("batch", "obs", "act", "n", "m"))
    obs = rng.standard_normal((b, s))
    dones = (rng.uniform(size=b) < 0.125).astype(np.float64)
    out = {"inputs/obs": obs, "inputs/actions": rng.uniform(-0.95, 0.95, (b, a)),
           "inputs/rewards": rng.standard_normal(b),
           "inputs/next_obs": obs + 0.1 * rng.standard_normal((b, s)),
           "inputs/dones": dones,
           "draws/actor_noise": rng.standard_normal((b, a)),  # pi(.|s), the actor's sample
           "draws/next_noise": rng.standard_normal((b, a)),  # the target policy at s'
           "draws/target_u": rng.uniform(size=(b, n)),  # the TD target's fractions
           "draws/pred_u": rng.uniform(size=(b, n)),  # the prediction's
           "draws/random_actions": rng.uniform(-1.0, 1.0, (b, m, a)),  # the penalty's
           "draws/pi_noise": rng.standard_normal((b, m, a)),  # pi(.|s) for the penalty
           "draws/pi_next_noise": rng.standard_normal((b, m, a)),  # pi(.|s')
           "draws/risk_u": rng.uniform(size=(b, n))}  # the actor's risk fractions
    out = {k: v.astype(np.float32) for k, v in out.items()}
    # the penalty's index, in the upper half: its read then runs through most of the set
    out["draws/penalty_index"] = np.asarray(rng.integers(n // 2, n), np.int64)
    return out


class Refused(Exception):
    """A problem with the arguments or the environment: one line for the user."""


def _load_release(path: Path):
    """(torch, WCQL class, the release's ptu module), imported from the checkout."""
    try:
        import torch
    except ImportError:
        raise Refused("PyTorch is not installed here (pip install torch): the release's "
                      "update runs on it") from None
    if not (path / "distributional" / "wcql.py").is_file():
        raise Refused(f"{path} is not a checkout of Baichenjia/MQN-offline (no "
                      f"distributional/wcql.py there)")
    for name in ("wandb", "gym"):  # imported at the top of the release's modules, unused here
        try:
            __import__(name)
        except ImportError:
            sys.modules[name] = types.ModuleType(name)
    sys.path.insert(0, str(path))
    try:
        import distributional.rlkit_pytorch_utils as ptu
        from distributional.wcql import WCQL
    except Exception as err:  # noqa: BLE001 - whatever the checkout fails with, in one line
        raise Refused(f"importing the release from {path} failed: "
                      f"{type(err).__name__}: {err}") from None
    ptu.set_gpu_mode(False)
    return torch, WCQL, ptu


@contextlib.contextmanager
def _patched(owner, name, value):
    old = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, old)


@contextlib.contextmanager
def _cuda_to_cpu(torch):
    """The release's constructors call .to('cuda') and .cuda(): send both to the CPU."""
    to = torch.Tensor.to

    def cpu_to(self, *args, **kwargs):
        args = tuple("cpu" if isinstance(x, str) and x.startswith("cuda") else x for x in args)
        if str(kwargs.get("device", "")).startswith("cuda"):
            kwargs["device"] = "cpu"
        return to(self, *args, **kwargs)

    with _patched(torch.Tensor, "to", cpu_to), \
            _patched(torch.Tensor, "cuda", lambda self, *args, **kwargs: self):
        yield


def build_agent(torch, WCQL, weights: dict, sizes: dict = SIZES):
    """The release's agent with `weights` written into its six networks."""
    action_space = types.SimpleNamespace(shape=(sizes["act"],),
                                         high=np.ones(sizes["act"], np.float32),
                                         low=-np.ones(sizes["act"], np.float32))
    with _cuda_to_cpu(torch):
        agent = WCQL(sizes["obs"], action_space, hidden_size=sizes["hidden"],
                     num_quantiles=sizes["n"], num_random=sizes["m"], device="cpu", **SETTINGS)
    layout = release_layout(sizes)
    for net, values in weights.items():
        module = getattr(agent, net)
        found = [(k, tuple(v.shape)) for k, v in module.state_dict().items()]
        if found != list(layout[net]):
            raise Refused(f"the release's {net} has parameters {found}, not the layout this "
                          f"script knows ({layout[net]}): has the release changed?")
        module.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in values.items()})
    return agent


@contextlib.contextmanager
def _injected(torch, ptu, draws: dict, sizes: dict = SIZES):
    """Every random call of one `update_parameters`, answered from `draws` in the release's
    order; raises if it asks for a draw it should not, or leaves one unused."""
    b, a, m = sizes["batch"], sizes["act"], sizes["m"]
    queues = {
        "normal": [draws["draws/actor_noise"], draws["draws/next_noise"],
                   draws["draws/pi_noise"].reshape(b * m, a),
                   draws["draws/pi_next_noise"].reshape(b * m, a)],
        "rand": [draws["draws/target_u"], draws["draws/pred_u"], draws["draws/risk_u"]],
        "uniform": [draws["draws/random_actions"].reshape(b * m, a)],
        "randint": [int(draws["draws/penalty_index"])],
    }

    def take(kind, shape=None):
        if not queues[kind]:
            raise RuntimeError(f"the release drew more {kind} numbers than this script feeds "
                               f"it: has its update changed?")
        value = queues[kind].pop(0)
        if shape is not None and tuple(shape) != value.shape:
            raise RuntimeError(f"the release asked for a {kind} draw of shape {tuple(shape)}, "
                               f"the next one fed has {value.shape}")
        return value

    def standard_normal(shape, dtype, device):
        return torch.from_numpy(take("normal", shape).copy()).to(dtype)

    def rand(*shape, **kwargs):
        return torch.from_numpy(take("rand", shape).copy()).to(torch.get_default_dtype())

    def uniform_(self, low=0.0, high=1.0):
        value = take("uniform", self.shape)
        if (low, high) != (-1, 1):
            raise RuntimeError(f"the release draws uniform actions on ({low}, {high})")
        with torch.no_grad():
            self.copy_(torch.from_numpy(value))
        return self

    def randint(low, high=None, size=None):
        if size is not None:
            raise RuntimeError("the release draws an array of random integers")
        return take("randint")

    import torch.distributions.normal as normal_module

    torch_state, numpy_state = torch.get_rng_state(), np.random.get_state()
    with _patched(normal_module, "_standard_normal", standard_normal), \
            _patched(ptu, "rand", rand), _patched(torch.Tensor, "uniform_", uniform_), \
            _patched(np.random, "randint", randint):
        yield
    left = {kind: len(queue) for kind, queue in queues.items() if queue}
    if left:
        raise RuntimeError(f"the release left draws unused ({left}): has its update changed?")
    if not torch.equal(torch.get_rng_state(), torch_state) or any(
            not np.array_equal(x, y) for x, y in zip(np.random.get_state()[1:3],
                                                      numpy_state[1:3], strict=True)):
        raise RuntimeError("the release drew random numbers this script did not feed it")


def _recording(fn, sink: list):
    """`fn`, appending each of its outputs to `sink`."""
    def recorded(*args, **kwargs):
        out = fn(*args, **kwargs)
        sink.append(out)
        return out

    return recorded


def _grads(params) -> dict:
    return {name: p.grad.detach().numpy().copy() for name, p in params}


@contextlib.contextmanager
def _float64(torch):
    """Every tensor the release makes in float64: the default dtype, and `torch.FloatTensor`
    (its inputs and uniform actions) made a DoubleTensor."""
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        with _patched(torch, "FloatTensor", torch.DoubleTensor):
            yield
    finally:
        torch.set_default_dtype(default)


def run_update(torch, WCQL, ptu, weights: dict, draws: dict, sizes: dict = SIZES,
               dtype=np.float32) -> dict:
    """One release update on `draws`' inputs; its recorded outputs (`out/...`, `grad/...`),
    computed in `dtype`: float32, as the release runs, or float64 (the same update, the
    exact reference its float32 rounding is measured against)."""
    with _float64(torch) if dtype == np.float64 else contextlib.nullcontext():
        agent = build_agent(torch, WCQL, weights, sizes)
        return _run(torch, ptu, agent, draws, sizes, dtype)


def _run(torch, ptu, agent, draws: dict, sizes: dict, dtype) -> dict:
    rec = {"criterion": [], "logsumexp": [], "penalty": [], "policy": [], "target_policy": [],
           "zf1": [], "zf2": [], "steps": {}, "margins": []}

    criterion = agent.zf_criterion

    def recorded_criterion(z, target, tau, weight):
        loss = criterion(z, target, tau, weight)
        rec["criterion"].append((z, target, tau, weight, loss))
        return loss

    agent.zf_criterion = recorded_criterion
    agent._get_tensor_values = _recording(agent._get_tensor_values, rec["penalty"])
    for net in ("policy", "target_policy"):
        sample = getattr(agent, net).sample

        def recorded_sample(state, net=net, sample=sample):
            out = sample(state)
            rec[net].append(out)
            return out

        getattr(agent, net).sample = recorded_sample
    for net in ("zf1", "zf2"):
        getattr(agent, net).register_forward_hook(
            lambda module, args, out, net=net: rec[net].append(out))
        # the gaps' ReLU input: see `kink_margin`
        getattr(agent, net).last_fc[0].register_forward_hook(
            lambda module, args, out: rec["margins"].append(out.abs().min().item()))
    steps = dict(zf1=(agent.zf1_optimizer, agent.zf1), zf2=(agent.zf2_optimizer, agent.zf2),
                 policy=(agent.optimizer_actor, agent.policy),
                 log_alpha=(agent.alpha_optimizer, None),
                 log_alpha_prime=(agent.alpha_prime_optimizer, None))
    for name, (optimizer, module) in steps.items():
        step = optimizer.step

        def recorded_step(*args, name=name, module=module, step=step, optimizer=optimizer,
                          **kwargs):
            if module is not None:
                rec["steps"][name] = _grads(module.named_parameters())
            else:
                rec["steps"][name] = optimizer.param_groups[0]["params"][0].grad.numpy().copy()
            return step(*args, **kwargs)

        optimizer.step = recorded_step
    recorded_logsumexp = _recording(torch.logsumexp, rec["logsumexp"])
    memory = (draws["inputs/obs"], draws["inputs/actions"], draws["inputs/rewards"],
              draws["inputs/next_obs"], 1.0 - draws["inputs/dones"])
    with _injected(torch, ptu, draws, sizes), _patched(torch, "logsumexp", recorded_logsumexp), \
            contextlib.redirect_stdout(io.StringIO()):  # it prints its risk weights
        critic1, critic2, actor_loss, alpha_loss, alpha, _ = agent.update_parameters(
            memory, sizes["batch"], 1)
    return _outputs(rec, dict(critic_loss=np.asarray([critic1, critic2]), actor_loss=actor_loss,
                              alpha_loss=alpha_loss, alpha=alpha,
                              log_alpha=agent.log_alpha.item(),
                              log_alpha_prime=agent.log_alpha_prime.item()), sizes, dtype)


def _outputs(rec: dict, scalars: dict, sizes: dict, dtype) -> dict:
    """The recorded tensors, as arrays of `dtype` under the fixture's names."""
    np32 = lambda t: np.asarray(t.detach().numpy() if hasattr(t, "detach") else t,  # noqa: E731
                                dtype)
    b, n, m = sizes["batch"], sizes["n"], sizes["m"]
    (z1, target, tau, weight, qr1), (z2, target2, _, _, qr2) = rec["criterion"]
    if not np.array_equal(np32(target), np32(target2)):
        raise RuntimeError("the two critics' TD targets differ")
    # _get_tensor_values: (uniform, pi(s), pi(s')) actions, each (critic 1, critic 2) [B, M, 1]
    z_ood = np.stack([np.stack([np32(v)[..., 0] for v in pair], 0) for pair in rec["penalty"]],
                     1)  # [2, 3, B, M]
    (actor_action, actor_logp, _), (pi, pi_logp, _), (pi_next, pi_next_logp, _) = rec["policy"]
    ((next_action, next_logp, _),) = rec["target_policy"]
    out = {"out/z_pred": np.stack([np32(z1), np32(z2)]),  # [2, B, N]
           "out/tau_hat": np32(tau), "out/target_weights": np32(weight),  # [B, N]
           "out/z_target": np32(target),  # [B, N]
           "out/qr_loss": np.asarray([np32(qr1), np32(qr2)]),  # [2]
           "out/z_ood": z_ood,
           "out/logsumexp": np.stack([np32(x)[:, 0] for x in rec["logsumexp"]]),  # [2, B]
           "out/actor_action": np32(actor_action), "out/actor_logp": np32(actor_logp)[:, 0],
           "out/next_action": np32(next_action), "out/next_logp": np32(next_logp)[:, 0],
           "out/pi_action": np32(pi).reshape(b, m, -1),
           "out/pi_logp": np32(pi_logp).reshape(b, m),
           "out/pi_next_action": np32(pi_next).reshape(b, m, -1),
           "out/pi_next_logp": np32(pi_next_logp).reshape(b, m),
           # the actor's Z: the updated critics at its actions, the risk's fractions
           "out/z_actor": np.stack([np32(rec["zf1"][-1]), np32(rec["zf2"][-1])])}
    if out["out/z_actor"].shape != (2, b, n):
        raise RuntimeError(f"the actor's Z has shape {out['out/z_actor'].shape}")
    out.update({f"out/{k}": np.asarray(v, dtype) for k, v in scalars.items()})
    # the smallest |input| of the critics' gap ReLU over the update: a gap within rounding of
    # its kink may be alive on one side and dead on the other, and its whole gradient with it
    out["meta/kink_margin"] = np.asarray(min(rec["margins"]), dtype)
    for name, grads in rec["steps"].items():
        if not isinstance(grads, dict):  # log alpha, log alpha'
            out[f"grad/{name}"] = np.asarray(grads, dtype).reshape(())
            continue
        for leaf, g in grads.items():
            out[f"gradnorm/{name}/{leaf}"] = np.asarray(np.linalg.norm(g), dtype)
            if g.size <= 1024:
                out[f"grad/{name}/{leaf}"] = g.astype(dtype)
    return out


def _load_codac(path: Path):
    """CODAC's QuantileMlp, loaded from its file (CODAC's package is also `distributional`)."""
    import importlib.util

    file = path / "distributional" / "networks.py"
    if not file.is_file():
        raise Refused(f"{path} is not a checkout of JasonMa2016/CODAC (no "
                      f"distributional/networks.py there)")
    spec = importlib.util.spec_from_file_location("codac_networks", file)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
        return module.QuantileMlp
    except Exception as err:  # noqa: BLE001 - whatever the checkout fails with, in one line
        raise Refused(f"importing CODAC's networks from {path} failed: "
                      f"{type(err).__name__}: {err}") from None


def run_codac(torch, QuantileMlp, weights: dict, draws: dict, tau_hat, sizes: dict = SIZES,
              dtype=np.float32) -> dict:
    """CODAC's IQN critic with `weights` at the dataset's states and actions and the release's
    prediction fractions `tau_hat` [B, N]: Z [B, N], and the gradient of mean(Z)."""
    s, a, h = sizes["obs"], sizes["act"], sizes["hidden"]
    with _float64(torch) if dtype == np.float64 else contextlib.nullcontext():
        with _cuda_to_cpu(torch):
            net = QuantileMlp(hidden_sizes=[h, h], output_size=1, input_size=s + a,
                              embedding_size=sizes["embed"], num_quantiles=sizes["n"])
        found = [(k, tuple(v.shape)) for k, v in net.state_dict().items()]
        if found != codac_layout(sizes)["codac"]:
            raise Refused(f"CODAC's QuantileMlp has parameters {found}, not the layout this "
                          f"script knows: has it changed?")
        net.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in weights.items()})
        tensor = lambda x: torch.from_numpy(np.asarray(x, dtype))  # noqa: E731
        z = net(tensor(draws["inputs/obs"]), tensor(draws["inputs/actions"]), tensor(tau_hat))
        loss = z.mean()
        loss.backward()
    out = {"codac/out/z": z.detach().numpy().astype(dtype),
           "codac/out/loss": np.asarray(loss.item(), dtype)}
    for leaf, p in net.named_parameters():
        g = p.grad.numpy().astype(dtype)
        out[f"codac/gradnorm/{leaf}"] = np.asarray(np.linalg.norm(g), dtype)
        if g.size <= 1024:
            out[f"codac/grad/{leaf}"] = g
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("release", type=Path, help="a checkout of Baichenjia/MQN-offline")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--codac", type=Path, default=None,
                        help="a checkout of JasonMa2016/CODAC: also record its IQN critic")
    args = parser.parse_args(argv)
    try:
        torch, WCQL, ptu = _load_release(args.release.resolve())
        weights = release_weights(args.seed)
        draws = release_draws(args.seed)
        out = run_update(torch, WCQL, ptu, weights, draws)
        exact = run_update(torch, WCQL, ptu, weights, draws, dtype=np.float64)
        if args.codac is not None:
            QuantileMlp = _load_codac(args.codac.resolve())
            codac = release_weights(args.seed, layout=codac_layout())
            weights.update(codac)
            out.update(run_codac(torch, QuantileMlp, codac["codac"], draws,
                                 out["out/tau_hat"]))
            exact.update(run_codac(torch, QuantileMlp, codac["codac"], draws,
                                   exact["out/tau_hat"], dtype=np.float64))
    except (Refused, RuntimeError) as err:
        print(f"released_crosscheck: {err}", file=sys.stderr)
        return 2
    checksums = {f"checksum/{net}": np.asarray(sums)
                 for net, sums in weight_checksums(weights).items()}
    meta = {"meta/seed": np.asarray(args.seed), "meta/torch": np.asarray(torch.__version__),
            **{f"meta/{k}": np.asarray(v) for k, v in SIZES.items()}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **draws, **out, **{f"f64/{k}": v for k, v in exact.items()},
                        **checksums, **meta)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KB): one released update, "
          f"critic losses {out['out/critic_loss']}, actor loss {float(out['out/actor_loss']):.6g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
