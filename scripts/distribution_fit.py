"""Fit the Two-paths return distribution by quantile regression with each critic variant.

Two-paths (Fig. 1 of the paper, one step, length 0) has known return distributions: the safe path
(action < 0) pays -5 for sure, the risky path (action >= 0) pays -20 with probability 0.1 and
-3 otherwise, so its CVaR_0.1 is -20. Every transition is terminal, so the regression target
of Z(s, a, tau) is the transition's own reward. This script trains, per critic configuration
and seed, one critic on the whole offline dataset (both paths jointly) with the quantile Huber
loss, then compares the learned quantiles with the closed-form ones (the design probe of
docs/algorithm.md#the-critics).

Configurations: the IQN critic and the MQN for every anchor x gap_weight x nonneg (8), with
gap_scale C = 32 for `width`. `released` is bottom + count + relu (the authors' code), `default`
is the project's default, median + width + softplus.

Run from the repository root:

    python scripts/distribution_fit.py                      # 3 seeds, 4000 steps
    python scripts/distribution_fit.py --seeds 0 --steps 500 --configs iqn mqn-median-width-softplus

Writes <out>.json (config and all per-seed numbers) and <out>.md (tables), updated atomically
after every fit so that an interrupted run leaves its finished fits behind.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mqncqr.diagnostics import crossing_ratio, tail_means
from mqncqr.envs.two_paths import make_dataset, true_cvar, true_quantile
from mqncqr.fractions import fixed_fractions, sample_fractions
from mqncqr.losses import quantile_huber_loss
from mqncqr.networks import ANCHORS, GAP_WEIGHTS, NONNEGS, Critic
from mqncqr.risk import RiskMeasure, estimate_risk

ETA = 0.1
START_OBS = np.array([1.0, 0.0, 0.0, 0.0], np.float32)  # the start state, where the path is chosen
RISKY_ACTION, SAFE_ACTION = 0.5, -0.5
RISKY_ACTIONS = (0.1, 0.3, 0.5, 0.7, 0.9)
SAFE_ACTIONS = (-0.9, -0.7, -0.5, -0.3, -0.1)
LABELS = {"mqn-bottom-count-relu": "released", "mqn-median-width-softplus": "default"}
# the design probe (docs/algorithm.md#the-critics): lowest learned quantiles (path 2 only,
# seeds 0-2, hidden 64, 4000 steps)
SPEC_PROBE = {
    "iqn": "about -19.6",
    "mqn-bottom-count-relu": "flat at -3.1",
    "mqn-bottom-width-softplus": "about -5",
    "mqn-median-width-softplus": "-19 to -20 (MAE 0.5-0.6)",
}


def critic_configs(hidden: int, gap_scale: float) -> dict[str, Critic]:
    configs = {"iqn": Critic(kind="iqn", hidden=hidden)}
    for anchor, gap_weight, nonneg in itertools.product(ANCHORS, GAP_WEIGHTS, NONNEGS):
        configs[f"mqn-{anchor}-{gap_weight}-{nonneg}"] = Critic(
            kind="mqn", hidden=hidden, anchor=anchor, gap_weight=gap_weight,
            gap_scale=gap_scale, nonneg=nonneg,
        )
    return configs


def make_train(critic: Critic, steps: int, batch: int, n_quantiles: int, lr: float,
               log_every: int):
    """A jitted function (key, obs, act, rew) -> (params, loss curve): one lax.scan of Adam."""
    optimizer = optax.adam(lr)

    def loss_fn(params, obs, act, rew, key):
        fractions = sample_fractions("iqn", key, obs.shape[0], n_quantiles)  # [B, N]
        z = critic.quantiles(params, obs, act, fractions)[0]  # [B, N] (ensemble of one)
        return quantile_huber_loss(z, fractions.tau, rew[:, None], jnp.ones_like(rew[:, None]))

    def train(key, obs, act, rew):
        init_key, key = jax.random.split(key)
        params = critic.init(init_key, obs.shape[-1], act.shape[-1], ensemble=1)
        opt_state = optimizer.init(params)
        size = obs.shape[0]

        def step(carry, _):
            params, opt_state, key = carry
            key, idx_key, tau_key = jax.random.split(key, 3)
            idx = jax.random.randint(idx_key, (batch,), 0, size)  # minibatch drawn in the scan
            loss, grads = jax.value_and_grad(loss_fn)(params, obs[idx], act[idx], rew[idx],
                                                      tau_key)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state, key), loss

        (params, _, _), losses = jax.lax.scan(step, (params, opt_state, key), None, length=steps)
        curve = losses[: steps - steps % log_every].reshape(-1, log_every).mean(axis=-1)
        return params, curve

    return jax.jit(train)


def make_eval(critic: Critic, n_quantiles: int, eval_batch: int):
    """A jitted function (params, key, data obs, data act) -> dict of evaluation numbers."""
    risk = RiskMeasure("cvar", ETA)
    tau = (np.arange(n_quantiles) + 0.5) / n_quantiles
    true_risky = jnp.asarray(true_quantile(2, tau, length=0), jnp.float32)  # [N]
    true_safe = jnp.asarray(true_quantile(1, tau, length=0), jnp.float32)
    actions = jnp.asarray(RISKY_ACTIONS + SAFE_ACTIONS, jnp.float32)[:, None]  # [P, 1]
    n_risky = len(RISKY_ACTIONS)

    def evaluate(params, key, data_obs, data_act):
        obs = jnp.broadcast_to(jnp.asarray(START_OBS), (actions.shape[0], START_OBS.size))
        z = critic.quantiles(params, obs, actions, fixed_fractions(actions.shape[0],
                                                                   n_quantiles))[0]  # [P, N]
        mae = jnp.mean(jnp.abs(z - jnp.concatenate(
            [jnp.broadcast_to(true_risky, (n_risky, n_quantiles)),
             jnp.broadcast_to(true_safe, (actions.shape[0] - n_risky, n_quantiles))])), -1)

        def cvar_at(action, k):  # mean CVaR_eta estimate over eval_batch fraction draws
            o = jnp.broadcast_to(jnp.asarray(START_OBS), (eval_batch, START_OBS.size))
            a = jnp.full((eval_batch, 1), action)
            return jnp.mean(estimate_risk(critic, params, o, a, risk, k, n_quantiles)[0])

        cvar = jax.vmap(cvar_at)(actions[:, 0], jax.random.split(key, actions.shape[0]))  # [P]
        z_data = critic.quantiles(params, data_obs, data_act,
                                  fixed_fractions(data_obs.shape[0], n_quantiles))[0]
        i_r, i_s = RISKY_ACTIONS.index(RISKY_ACTION), n_risky + SAFE_ACTIONS.index(SAFE_ACTION)
        z_low, _, z_high = tail_means(z[i_r], jnp.asarray(tau, jnp.float32))
        return {
            "cvar_risky": cvar[i_r], "cvar_risky_avg": jnp.mean(cvar[:n_risky]),
            "cvar_safe": cvar[i_s],
            "mae_risky": mae[i_r], "mae_risky_avg": jnp.mean(mae[:n_risky]),
            "mae_safe": mae[i_s], "mae_safe_avg": jnp.mean(mae[n_risky:]),
            "z_low_risky": z_low, "z_high_risky": z_high,
            "crossing": crossing_ratio(z_data),
            "quantiles_risky": z[i_r], "quantiles_safe": z[i_s],
        }

    return jax.jit(evaluate)


def atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def suffixed(prefix: Path, suffix: str) -> Path:
    return prefix.with_name(prefix.name + suffix)


def summarize(values):
    a = np.asarray(values, np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def fmt(values, digits=2):
    m, s = summarize(values)
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def table(results: dict, columns) -> str:
    head = "| config | label | " + " | ".join(c[1] for c in columns) + " |"
    rule = "|" + "---|" * (len(columns) + 2)
    rows = [head, rule]
    for name, res in results.items():
        seeds = res["seeds"]
        if not seeds:
            continue
        cells = [fmt([s[key] for s in seeds], d) for key, _, d in columns]
        rows.append(f"| {name} | {LABELS.get(name, '')} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


MAIN_COLUMNS = (
    ("cvar_risky", "CVaR_0.1 risky (true -20)", 2),
    ("z_low_risky", "Z(tau<0.1) risky (true -20)", 2),
    ("mae_risky", "MAE risky", 2),
    ("mae_safe", "MAE safe", 2),
    ("crossing", "crossing ratio", 3),
    ("fit_s", "fit s", 1),
)
AVG_COLUMNS = (
    ("cvar_risky_avg", "CVaR_0.1 risky, mean over a>0 (true -20)", 2),
    ("mae_risky_avg", "MAE risky, mean over a>0", 2),
    ("cvar_safe", "CVaR_0.1 safe (true -5)", 2),
    ("mae_safe_avg", "MAE safe, mean over a<0", 2),
)


def verdict(results: dict) -> str:
    """A paragraph comparing the measurement with the design probe, computed from the numbers."""
    done = {n: r for n, r in results.items() if r["seeds"]}
    if not done:
        return "No fit has finished yet."
    target = true_cvar(2, ETA)

    def per_seed(name, key):
        return np.asarray([s[key] for s in done[name]["seeds"]], np.float64)

    def tail_err(name):  # error of the fixed-fraction tail mean, the probe's "lowest fractions"
        return np.abs(per_seed(name, "z_low_risky") - target)

    def spread(values):
        return float(np.std(values, ddof=1)) if values.size > 1 else 0.0

    mean = {n: {k: float(per_seed(n, k).mean()) for k in
                ("cvar_risky", "z_low_risky", "mae_risky", "mae_safe", "crossing")}
            for n in done}
    parts = []
    probe = [f"`{n}` (probe: {SPEC_PROBE[n]}; here the fixed fractions below 0.1 average "
             f"{mean[n]['z_low_risky']:.2f}, MAE risky {mean[n]['mae_risky']:.2f})"
             for n in SPEC_PROBE if n in mean]
    parts.append("The design probe (docs/algorithm.md#the-critics) against this measurement: "
                 + "; ".join(probe) + ".")
    parts.append(
        "The probe regressed path 2 alone; here one critic is fitted on both paths at once "
        "(the dataset's uniform actions), so the numbers are comparable but not identical.")
    mqn = [n for n in done if n.startswith("mqn")]
    learns = [n for n in mqn if abs(mean[n]["z_low_risky"] - target) < 2.0]
    if mqn:
        parts.append(
            f"MQNs whose tail (fixed fractions below 0.1) comes within 2 of -20: "
            f"{', '.join(f'`{n}`' for n in learns) or 'none'}; "
            f"{'every other' if learns else 'every'} MQN stays between "
            f"{min(mean[n]['z_low_risky'] for n in mqn if n not in learns):.1f} and "
            f"{max(mean[n]['z_low_risky'] for n in mqn if n not in learns):.1f}, i.e. near the "
            f"-3 body, and would let a CVaR_0.1 actor take the risky path."
            if len(learns) < len(mqn) else
            "Every MQN's tail comes within 2 of -20.")
    default = "mqn-median-width-softplus"
    if default in done and len(mqn) > 1:
        criteria = {"tail": tail_err, "MAE": lambda m: per_seed(m, "mae_risky")}

        def compare(name, err):  # +1: default better by more than the spread, -1: worse, 0: tie
            gap = err(name).mean() - err(default).mean()
            margin = spread(err(name)) + spread(err(default))
            return 1 if gap > margin else -1 if gap < -margin else 0

        status = {n: {c: compare(n, f) for c, f in criteria.items()} for n in mqn if n != default}
        beaten = [n for n, st in status.items() if all(v == 1 for v in st.values())]
        better = [n for n, st in status.items() if any(v == -1 for v in st.values())]
        tied = [n for n in status if n not in beaten and n not in better]
        if better:
            parts.append(
                "The project default (`median` + `width` + softplus) is NOT confirmed as the best "
                "MQN: " + ", ".join(
                    f"`{n}` beats it on {' and '.join(c for c, v in status[n].items() if v == -1)}"
                    for n in better) + " by more than the seed spread.")
        elif not tied:
            parts.append("The project default (`median` + `width` + softplus) is confirmed as "
                         "the best MQN: it beats every other one on both the tail and the MAE by "
                         "more than the seed spread.")
        else:
            parts.append(
                f"The project default (`median` + `width` + softplus) is confirmed as a best "
                f"MQN, though not as the unique best: it beats {len(beaten)} of the "
                f"{len(status)} other MQNs on both the tail and the MAE by more than the seed "
                f"spread, and no MQN beats it, but "
                + ", ".join(f"`{n}` ties with it on "
                            + " and ".join(c for c, v in status[n].items() if v == 0)
                            for n in tied)
                + " within the seed spread, which this measurement does not separate.")
    if "iqn" in mean and default in mean and mean["iqn"]["mae_risky"] < mean[default]["mae_risky"]:
        lowest = float(np.mean([s["quantiles_risky"][0] for s in done[default]["seeds"]]))
        shape = (f"; the default's lowest fixed fraction reads {lowest:.2f}: it smooths the "
                 f"step at 0.1 and overshoots below it" if lowest < target - 0.5 else "")
        parts.append(
            f"The IQN fits this one-step task better than the default MQN (MAE risky "
            f"{mean['iqn']['mae_risky']:.2f} vs {mean[default]['mae_risky']:.2f}{shape}), at "
            f"the price of a crossing ratio of {mean['iqn']['crossing']:.2f} on the fixed "
            f"fractions over the dataset (the true quantile functions are flat almost "
            f"everywhere, so its small wiggles count); every MQN reads "
            f"{max(mean[n]['crossing'] for n in mqn):.3f}.")
    off = [n for n in done if abs(mean[n]["cvar_risky"] - mean[n]["z_low_risky"]) > 1.0]
    if off:
        parts.append(
            "Caution on the CVaR_0.1 column: for "
            + ", ".join(f"`{n}` ({mean[n]['cvar_risky']:.2f} vs {mean[n]['z_low_risky']:.2f})"
                        for n in off)
            + " the CVaR read by `risk.estimate_risk` (32 fractions on (0, 0.1), joined to the "
              "grid of `grid_size` cells up to the anchor) differs from the mean of the fixed "
              "fractions below 0.1 by more than 1. A `width` MQN's quantiles are Riemann sums "
              "and it was trained only through sums over 32 cells, so what it reads depends on "
              "the resolution of the set it is read in; treat its CVaR_0.1 as known to about "
              "that difference, not to two decimals.")
    return " ".join(parts)


def write_outputs(out: Path, meta: dict, results: dict) -> None:
    atomic_write(suffixed(out, ".json"), json.dumps({"config": meta, "results": results},
                                                      indent=1) + "\n")
    finished = sum(len(r["seeds"]) for r in results.values())
    total = len(results) * len(meta["seeds"])
    lines = [
        "# Two-paths distribution fit: IQN vs the MQN variants",
        "",
        f"Command: `{meta['command']}`",
        "",
        f"Config: seeds {meta['seeds']}, {meta['steps']} Adam steps (lr {meta['lr']}), batch "
        f"{meta['batch']}, N = {meta['n_quantiles']} `iqn` fractions, hidden {meta['hidden']}, "
        f"gap_scale C = {meta['gap_scale']} for `width`, one critic (ensemble 1), dataset "
        f"`make_dataset(size={meta['dataset_size']}, seed=seed)`, target = the transition's "
        f"reward (one step, terminal). Evaluated at the start state: risky path a = "
        f"{RISKY_ACTION}, safe path a = {SAFE_ACTION} (and means over a in {list(RISKY_ACTIONS)} "
        f"/ {list(SAFE_ACTIONS)}); quantiles at the {meta['n_quantiles']} fixed fractions "
        f"(i + 0.5)/N against `true_quantile`; Z(tau<0.1) is the mean of the fixed fractions "
        f"below 0.1; CVaR_0.1 with `risk.estimate_risk`, mean of "
        f"{meta['eval_batch']} draws of {meta['n_quantiles']} fractions; crossing ratio on the "
        f"fixed fractions over all dataset (s, a). Mean ± sample std over seeds. "
        f"Wall time per fit excludes compilation (one compile per config, listed in the JSON). "
        f"Host: {meta['host']} (1-min load average {meta['load_avg_at_start'][0]} at the "
        f"start: the timings are from a shared machine).",
        "",
        f"Fits finished: {finished} of {total}." + (
            f" Total wall time {meta['total_s'] / 60:.0f} min." if "total_s" in meta
            else " (partial run)"),
        "",
        table(results, MAIN_COLUMNS),
        "",
        "Means over several actions per path:",
        "",
        table(results, AVG_COLUMNS),
        "",
        "## Comparison with the design probe",
        "",
        verdict(results),
        "",
    ]
    atomic_write(suffixed(out, ".md"), "\n".join(lines))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--n-quantiles", type=int, default=32)
    parser.add_argument("--gap-scale", type=float, default=32.0)
    parser.add_argument("--dataset-size", type=int, default=10_000)
    parser.add_argument("--eval-batch", type=int, default=512,
                        help="fraction draws averaged per CVaR estimate")
    parser.add_argument("--log-every", type=int, default=100, help="loss-curve window (steps)")
    parser.add_argument("--configs", nargs="+", default=None,
                        help="subset of configuration names (default: all nine)")
    parser.add_argument("--out", default="docs/results/distribution_fit",
                        help="output prefix: writes <out>.json and <out>.md")
    args = parser.parse_args(argv)
    if args.steps < args.log_every:
        parser.error("--steps must be at least --log-every")

    configs = critic_configs(args.hidden, args.gap_scale)
    if args.configs:
        unknown = sorted(set(args.configs) - set(configs))
        if unknown:
            parser.error(f"unknown configs {unknown}; choose from {list(configs)}")
        configs = {n: c for n, c in configs.items() if n in args.configs}

    out = Path(args.out)
    meta = {
        "command": "python scripts/distribution_fit.py" + (
            " " + shlex.join(sys.argv[1:] if argv is None else argv)
            if (sys.argv[1:] if argv is None else argv) else ""),
        "seeds": args.seeds, "steps": args.steps, "hidden": args.hidden, "lr": args.lr,
        "batch": args.batch, "n_quantiles": args.n_quantiles, "gap_scale": args.gap_scale,
        "dataset_size": args.dataset_size, "eval_batch": args.eval_batch,
        "log_every": args.log_every, "fraction_scheme": "iqn", "ensemble": 1,
        "task": "two-paths (length 0)", "eta": ETA, "true_cvar_risky": true_cvar(2, ETA),
        "true_cvar_safe": true_cvar(1, ETA), "risky_action": RISKY_ACTION,
        "safe_action": SAFE_ACTION, "risky_actions": list(RISKY_ACTIONS),
        "safe_actions": list(SAFE_ACTIONS),
        "host": f"{platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__} on "
                f"{jax.devices()[0].platform}",
        "labels": LABELS,
        "load_avg_at_start": [round(x, 2) for x in os.getloadavg()],
    }
    results = {name: {"critic": {k: getattr(c, k) for k in ("kind", "hidden", "embed_dim",
                                                             "anchor", "gap_weight", "gap_scale",
                                                             "nonneg", "grid_size")},
                      "label": LABELS.get(name, ""), "compile_s": None, "seeds": []}
               for name, c in configs.items()}
    write_outputs(out, meta, results)

    datasets = {}
    for seed in args.seeds:
        data = make_dataset(size=args.dataset_size, seed=seed)
        datasets[seed] = tuple(jnp.asarray(data[k]) for k in ("observations", "actions",
                                                               "rewards"))
    t_start = time.perf_counter()
    for name, critic in configs.items():
        train = make_train(critic, args.steps, args.batch, args.n_quantiles, args.lr,
                           args.log_every)
        evaluate = make_eval(critic, args.n_quantiles, args.eval_batch)
        obs0, act0, rew0 = datasets[args.seeds[0]]
        t0 = time.perf_counter()
        train = train.lower(jax.random.PRNGKey(0), obs0, act0, rew0).compile()
        results[name]["compile_s"] = time.perf_counter() - t0
        for seed in args.seeds:
            obs, act, rew = datasets[seed]
            key = jax.random.PRNGKey(seed)
            train_key, eval_key = jax.random.split(key)
            t0 = time.perf_counter()
            params, curve = jax.block_until_ready(train(train_key, obs, act, rew))
            fit_s = time.perf_counter() - t0
            metrics = jax.device_get(evaluate(params, eval_key, obs, act))
            row = {"seed": seed, "fit_s": fit_s}
            for k, v in metrics.items():
                v = np.asarray(v)
                row[k] = v.tolist() if v.ndim else float(v)
            row["loss_curve"] = np.asarray(curve).tolist()
            if not all(math.isfinite(row[k]) for k in ("cvar_risky", "mae_risky", "mae_safe")):
                print(f"warning: non-finite result for {name} seed {seed}", file=sys.stderr)
            results[name]["seeds"].append(row)
            write_outputs(out, meta, results)
            print(f"{name:28s} seed {seed}: CVaR_0.1 risky {row['cvar_risky']:7.2f}  "
                  f"Z_low {row['z_low_risky']:7.2f}  MAE risky {row['mae_risky']:.2f}  "
                  f"safe {row['mae_safe']:.2f}  crossing {row['crossing']:.3f}  "
                  f"loss {row['loss_curve'][-1]:.3f}  {fit_s:.1f}s", flush=True)
    meta["total_s"] = time.perf_counter() - t_start
    write_outputs(out, meta, results)
    print()
    print(table(results, MAIN_COLUMNS))
    print()
    print(table(results, AVG_COLUMNS))
    print()
    print(verdict(results))
    print(f"\nwrote {suffixed(out, '.md')} and {suffixed(out, '.json')} "
          f"({meta['total_s']:.0f}s)")


if __name__ == "__main__":
    main()
