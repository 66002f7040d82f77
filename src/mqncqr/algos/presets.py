"""Named presets: overrides applied on top of an algorithm's defaults, in order.

* `released`: the authors' MQN (bottom anchor, count weighting, ReLU gaps).
* `released-code`: everything the released code (`distributional/wcql.py` of
  Baichenjia/MQN-offline) does differently: its MQN, its `cql` penalty (on a dataset file
  too, whose MQN default is `location`; give the per-task preset for its Lagrange
  threshold), a soft-updated target policy, clipped CVaR weights, target entropy -3,
  PyTorch's LayerNorm epsilon 1e-5, log(1 - tanh(u)^2 + 1e-6) in the actor's
  log-probabilities, and a learned temperature that starts at 1, is stepped first in each
  update and learns at the actor's rate (`alpha_lr` None: the `actor_lr` of
  whichever per-task preset comes with it; a fixed one stays 0.2). One update of it agrees
  with the released code's given the same weights and draws
  (tests/test_released_crosscheck.py, scripts/released_crosscheck.py).
* `cql-released` (the `cql` baseline): what the released code's CQL (`sac/cql.py`) does
  differently: 2 hidden layers per Q network, its order of updates (`actor_first`), target
  entropy -3 and a learned temperature that starts at 1 and learns at its default actor
  rate, 3e-5. Give a per-task
  preset after it for the weight, threshold, actor rate and learned temperature, as the
  release's `train_offline.py` does.
* `{env}-{level}-neutral` / `{env}-{level}-cvar0.1`: the per-task settings behind the paper's
  tables (docs/algorithm.md#per-task-settings-of-the-papers-tables): the released `cql`
  penalty with its min_z_weight and Lagrange threshold, actor lr, learned temperature.
* `mujoco-cpu`: the study protocol for MuJoCo dataset files on a 2-core CPU (small widths,
  N = N' = K = 8, 9 penalty actions, 25,000 updates; docs/stochastic_mujoco.md). Shared by
  every algorithm: each takes the fields its config has, and the run settings (steps,
  evaluations) it sets too.
"""

from __future__ import annotations

import dataclasses

RELEASED = dict(anchor="bottom", gap_weight="count", nonneg="relu")
RELEASED_CODE = dict(RELEASED, penalty="cql", target_policy=True, released_cvar_clip=True,
                     target_entropy=-3.0, layer_norm_eps=1e-5, tanh_log_prob_eps=1e-6,
                     alpha_init=1.0,
                     alpha_lr=None, temperature_first=True)

# (min_z_weight, lagrange threshold (-1 = none), actor lr, learned entropy), released code
PAPER_TASKS = {
    ("halfcheetah", "random"): (1.0, 10.0, 3e-5, True),
    ("halfcheetah", "medium"): (10.0, 10.0, 3e-5, False),
    ("halfcheetah", "medium-replay"): (1.0, 10.0, 3e-5, True),
    ("halfcheetah", "medium-expert"): (0.1, -1.0, 3e-4, False),
    ("halfcheetah", "expert"): (10.0, -1.0, 3e-4, True),
    ("hopper", "random"): (1.0, 10.0, 3e-5, True),
    ("hopper", "medium"): (10.0, 10.0, 3e-5, True),
    ("hopper", "medium-replay"): (1.0, 10.0, 3e-5, True),
    ("hopper", "medium-expert"): (10.0, 10.0, 3e-5, False),
    ("hopper", "expert"): (10.0, -1.0, 3e-5, False),
    ("walker2d", "random"): (1.0, 10.0, 3e-5, True),
    ("walker2d", "medium"): (10.0, 10.0, 3e-5, False),
    ("walker2d", "medium-replay"): (1.0, 10.0, 3e-6, True),
    ("walker2d", "medium-expert"): (10.0, 10.0, 3e-5, False),
    ("walker2d", "expert"): (10.0, 10.0, 3e-5, False),
}


def _task_presets() -> dict:
    presets = {}
    for (env, level), (weight, threshold, actor_lr, learn_alpha) in PAPER_TASKS.items():
        base = dict(penalty="cql", min_z_weight=weight, lagrange_threshold=threshold,
                    actor_lr=actor_lr, learn_alpha=learn_alpha)
        presets[f"{env}-{level}-neutral"] = dict(base, risk="neutral")
        presets[f"{env}-{level}-cvar0.1"] = dict(base, risk="cvar:0.1")
    return presets


# The CPU-scale protocol of the stochastic-MuJoCo study (docs/stochastic_mujoco.md#protocol,
# where its cost and its gate are measured): 25,000 updates instead of 1M, so that a cell of
# 3 vmapped seeds trains on a 2-core CPU. With 40x fewer updates: the targets move 4x
# faster, so that values propagate over the horizon, and the actor clones the data for its
# first 10,000 updates, since the critic's action gradients alone took it off the data.
MUJOCO_CPU = dict(hidden=64, actor_hidden=256, n_quantiles=8, n_target_quantiles=8,
                  n_risk_quantiles=8, num_penalty_actions=3, grid_size=2, batch_size=256,
                  actor_lr=1e-4, target_update_rate=0.02, bc_warmup_steps=10_000,
                  vae_hidden=(256, 256), perturb_hidden=(64, 64))
# the released code's CQL (`sac/cql.py` there; docs/algorithm.md#baselines)
CQL_RELEASED = dict(q_layers=2, actor_first=True, target_entropy=-3.0, alpha_init=1.0,
                    alpha_lr=3e-5)
# O-RAAC's per-task settings (`oraac` baseline), its json_params/ORAAC/Params_{cheetah,hopper,
# walker}_{medium,expert}.json: the risk (cheetah: RISK_DISTORTION "wang", whose
# Wang_distortion() takes its default eta -0.75, alpha_cvar unused; else CVaR_0.1), lambda,
# gamma, TARGET_UPDATE_TAU and the state and action layers' width; the rest is ORAACConfig's
ORAAC_TASKS = {
    f"oraac-{env}-{level}": dict(risk=risk, perturbation=lamda, gamma=gamma,
                                 target_update_rate=rate, hidden=width)
    for env, level, risk, lamda, gamma, rate, width in (
        ("halfcheetah", "medium", "wang:-0.75", 0.5, 0.99, 5e-3, 256),
        ("halfcheetah", "expert", "wang:-0.75", 0.25, 0.99, 5e-3, 256),
        ("hopper", "medium", "cvar:0.1", 0.25, 0.9, 0.05, 128),
        ("hopper", "expert", "cvar:0.1", 0.25, 0.9, 0.05, 128),
        ("walker2d", "medium", "cvar:0.1", 0.25, 0.99, 5e-3, 256),
        ("walker2d", "expert", "cvar:0.1", 0.25, 0.99, 5e-3, 256))}
TASKS = _task_presets()
PRESETS = {"released": RELEASED, "released-code": RELEASED_CODE, "cql-released": CQL_RELEASED,
           **TASKS, **ORAAC_TASKS, "mujoco-cpu": MUJOCO_CPU}
# presets applied to the fields a config has (a protocol for every algorithm), not refused
SHARED = {"mujoco-cpu"}
# run settings (RunArgs fields) a preset sets besides the config's: the length of the run
# and its evaluations (50 episodes each, so that the best checkpoint's worst-0.1 is a mean
# of 5 episodes, not the single worst of 10)
RUN_PRESETS = {"mujoco-cpu": dict(steps=25_000, eval_every=5_000, eval_episodes=50)}


def run_presets(names) -> dict:
    """The RunArgs fields the presets `names` set, later ones winning."""
    out = {}
    for name in names:
        out.update(RUN_PRESETS.get(name, {}))
    return out


def apply_presets(config, names) -> object:
    """Apply presets in order; unknown names and fields the config lacks raise ValueError."""
    fields = {f.name for f in dataclasses.fields(config)}
    for name in names:
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; see `mqncqr presets` "
                             f"(e.g. released, hopper-medium-cvar0.1)")
        overrides = dict(PRESETS[name])
        if name in SHARED:
            overrides = {k: v for k, v in overrides.items() if k in fields}
        if "risk" not in fields and overrides.get("risk") == "neutral":
            del overrides["risk"]  # a risk-neutral algorithm (cql) takes the rest of the row
        if name in TASKS and "penalty" not in fields:
            del overrides["penalty"]  # cql: its CQL(H) gap is the released `cql` one
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise ValueError(f"preset {name!r} sets {unknown}, which "
                             f"{type(config).__name__} does not have")
        config = dataclasses.replace(config, **overrides)
    return config
