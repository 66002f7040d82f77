#!/usr/bin/env bash
# The stochastic-MuJoCo study's compute, in order, resumable (rerun it after a stop): the
# hopper-medium data, the protocol's gate, then the table and the penalty comparison cell by
# cell, then the other datasets. Each finished piece's small outputs are copied into
# docs/results/ (scripts/export_study.py) for committing. Runs live in runs/ (ignored).
# See docs/stochastic_mujoco.md.
set -euo pipefail
cd "$(dirname "$0")/.."
RESULTS=docs/results/stochastic_mujoco

restore() {  # a committed piece's finished cells (config, summary, logs): a fresh machine
  # skips them instead of training them again (`compare` reads a run with a summary as done)
  local piece="$RESULTS/$1" out="$2"
  [ -d "$piece/cells" ] || return 0
  mkdir -p "$out/runs"
  cp -rn "$piece/cells/." "$out/runs/"
  [ -e "$out/study.json" ] || cp "$piece/study.json" "$out/"
}
restore table runs/stochastic_mujoco
restore penalty runs/penalty

python scripts/make_datasets.py --only hopper-medium --no-progress
if [ ! -e "$RESULTS/table/results.json" ]; then  # else the gate passed once: the table started
  mqncqr compare --study studies/hopper_medium_gate.toml --out runs/gate --no-progress
  python scripts/export_study.py runs/gate "$RESULTS/gate"
  # the table only under a protocol that passed: CQL at least BC's normalized mean
  python - <<'EOF'
import json, sys
rows = {r["label"]: r["normalized_mean"]["mean"] for r in
        json.load(open("runs/gate/results.json"))["rows"]}
if rows["cql"] < rows["bc"]:
    sys.exit(f"the gate failed (CQL {rows['cql']:.1f} < BC {rows['bc']:.1f} normalized): "
             "grow the protocol first (docs/stochastic_mujoco.md)")
EOF
fi

table() {  # cells of the table, one `--only` each
  for cell in "$@"; do
    mqncqr compare --study studies/stochastic_mujoco.toml --only "$cell" \
      --out runs/stochastic_mujoco --no-progress
    python scripts/export_study.py runs/stochastic_mujoco "$RESULTS/table"
  done
}
penalty() {  # the penalty comparison's cells
  for label in "$@"; do
    mqncqr compare --study studies/hopper_medium_penalty.toml \
      --only "hopper-medium/$label" --out runs/penalty --no-progress
    python scripts/export_study.py runs/penalty "$RESULTS/penalty"
  done
}

table hopper-medium/mqn-cqr hopper-medium/cql hopper-medium/bc
# the penalty study's `location` at a fixed weight is the table's mqn-cqr (one configuration)
mkdir -p runs/penalty/runs/hopper-medium
for seed in 0 1 2; do
  [ -e runs/penalty/runs/hopper-medium/mqn-cqr-location-fixed-seed$seed ] || cp -r \
    runs/stochastic_mujoco/runs/hopper-medium/mqn-cqr-seed$seed \
    runs/penalty/runs/hopper-medium/mqn-cqr-location-fixed-seed$seed
done
penalty mqn-cqr-cql mqn-cqr-location mqn-cqr-location-fixed
table hopper-medium/iqn-cqr hopper-medium/oraac hopper-medium/cql-released \
  hopper-medium/mqn-cqr-released
penalty mqn-cqr-none mqn-cqr-paper

python scripts/make_datasets.py --no-progress  # the other datasets
for dataset in halfcheetah-medium walker2d-medium hopper-medium-replay hopper-expert; do
  for label in mqn-cqr cql bc iqn-cqr cql-released mqn-cqr-released oraac; do
    # O-RAAC has no settings for hopper-medium-replay (the study's `datasets` of its entry)
    [ "$label/$dataset" = oraac/hopper-medium-replay ] || table "$dataset/$label"
  done
done
