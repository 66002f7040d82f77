"""Off-policy estimates against Monte Carlo rollouts of the same policies (docs/ope.md).

For each run directory: `mqncqr ope`'s estimate of the last policy's discounted return
distribution (from the run's own dataset; `ope.evaluate_run_dir`, which keeps RUN/ope.json),
the discounted returns of rollouts in the run's evaluation env, and the run's own critic's
reading at the same states. Then, over the runs:
the error of the CVaR_0.1 estimate, how often the interval covers the rollouts' value, the
rank correlation of estimated and measured CVaR_0.1 (and of the estimate with the runs'
final normalized worst-0.1), and which run each rule would pick. Writes OUT after every run
(a rerun skips the runs OUT already has, if OUT was made with the same settings).

    python scripts/ope_vs_monte_carlo.py runs/stochastic_mujoco/runs/hopper-medium/*-seed* \\
        --out docs/results/ope/stochastic_hopper_medium.json --steps 10000 --hidden 64
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from mqncqr import ope
from mqncqr.evaluate import run_episodes, worst_fraction_mean
from mqncqr.io import read_json, write_json_atomic
from mqncqr.provenance import commit as source_commit
from mqncqr.tasks import get_task

ETAS = (0.05, 0.1, 0.25)
RISKS = ("neutral",) + tuple(f"cvar:{eta:g}" for eta in ETAS)


def monte_carlo(task, policy, episodes: int, seed: int, gamma: float) -> dict:
    """The rollouts' discounted mean and CVaRs (the worst eta of the episodes)."""
    returns, *_ = run_episodes(task.make_env(), policy, episodes, seed, task.max_steps, gamma)
    return {"neutral": float(returns.mean()),
            **{f"cvar:{eta:g}": worst_fraction_mean(returns, eta) for eta in ETAS}}


def pick(runs: list[dict], score) -> str:
    return max(runs, key=score)["run"]


def summarize(rows: list[dict]) -> dict:
    key = "cvar:0.1"
    est = np.array([r["ope"][key]["estimate"] for r in rows])
    mc = np.array([r["monte_carlo"][key] for r in rows])
    covered = [r["ope"][key]["low"] <= r["monte_carlo"][key] <= r["ope"][key]["high"]
               for r in rows]
    summary = dict(runs=len(rows), cvar_0_1_error_mean=float(np.mean(est - mc)),
                   cvar_0_1_abs_error_mean=float(np.mean(np.abs(est - mc))),
                   coverage=float(np.mean(covered)))
    if len(rows) >= 3:
        summary["spearman_ope_vs_monte_carlo"] = float(spearmanr(est, mc).statistic)
        worst = [r.get("final_normalized_worst_0.1") for r in rows]
        if all(w is not None for w in worst):
            summary["spearman_ope_vs_final_worst_0.1"] = float(spearmanr(est, worst).statistic)
        critic = [r["own_critic"][key] if r["own_critic"] else None for r in rows]
        if all(c is not None for c in critic):
            summary["spearman_own_critic_vs_monte_carlo"] = float(spearmanr(critic, mc).statistic)
    best = max(mc)
    choices = {"monte_carlo": pick(rows, lambda r: r["monte_carlo"][key]),
               "ope": pick(rows, lambda r: r["ope"][key]["estimate"])}
    if all(r["own_critic"] for r in rows):
        choices["own_critic"] = pick(rows, lambda r: r["own_critic"][key])
    by_run = {r["run"]: r["monte_carlo"][key] for r in rows}
    summary["selection"] = {rule: dict(run=run, regret=float(best - by_run[run]))
                            for rule, run in choices.items()}
    summary["selection"]["random_expected_regret"] = float(best - np.mean(mc))
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    for name in ("steps", "ensemble", "hidden", "embed_dim", "n_quantiles", "batch_size"):
        parser.add_argument("--" + name.replace("_", "-"), type=int,
                            default=getattr(ope.OPEConfig(), name))
    parser.add_argument("--target-update-rate", type=float,
                        default=ope.OPEConfig().target_update_rate)
    args = parser.parse_args()
    base = ope.OPEConfig(steps=args.steps, ensemble=args.ensemble, hidden=args.hidden,
                         embed_dim=args.embed_dim, n_quantiles=args.n_quantiles,
                         n_target_quantiles=args.n_quantiles, batch_size=args.batch_size,
                         target_update_rate=args.target_update_rate)
    commit = source_commit()
    settings = dict(config=dataclasses.asdict(base), episodes=args.episodes, seed=args.seed)
    record = read_json(args.out) if args.out.is_file() else None
    if record is not None and record["settings"] != json.loads(json.dumps(settings)):
        raise SystemExit(f"{args.out} was made with other settings; use another --out")
    rows = record["rows"] if record else []
    done = {r["run"] for r in rows}
    for run_dir in args.runs:
        if str(run_dir) in done:
            continue
        result = ope.evaluate_run_dir(run_dir, base, args.seed, RISKS)  # also RUN/ope.json
        policy, described, trained = ope.load_policy_source(run_dir)
        run = trained[0]
        task = get_task(run.dataset, run.env, run.stochastic)
        where = "initial_states" if "initial_states" in result else "start_states"
        summary = read_json(run_dir / "summary.json") if (run_dir / "summary.json").is_file() \
            else {}
        final = summary.get("final") or {}
        rows.append(dict(
            run=str(run_dir), algorithm=described["algorithm"], step=described["step"],
            ope=result[where], states=where, ope_seconds=result["seconds"],
            monte_carlo=monte_carlo(task, policy, args.episodes, args.seed + 3 * 10**6,
                                    result["config"]["gamma"]),
            own_critic=result["own_critic"], commit=commit,
            **{"final_normalized_worst_0.1": final.get("normalized_worst_0.1")}))
        out = dict(settings=settings, commit=commit, rows=rows, summary=summarize(rows))
        write_json_atomic(args.out, out)
        r = rows[-1]
        print(f"{run_dir}: CVaR_0.1 estimate {r['ope']['cvar:0.1']['estimate']:.2f} "
              f"[{r['ope']['cvar:0.1']['low']:.2f}, {r['ope']['cvar:0.1']['high']:.2f}], "
              f"rollouts {r['monte_carlo']['cvar:0.1']:.2f} ({r['ope_seconds']:.0f} s)",
              flush=True)


if __name__ == "__main__":
    main()
