#!/usr/bin/env bash
# The stochastic-MuJoCo study at the paper's scale on a GPU (docs/stochastic_mujoco.md).
#   bash scripts/gpu_stochastic_mujoco.sh rate   # minutes: updates/s of the paper-scale
#                                                # updates of stochastic hopper-medium's two
#                                                # entries, 5 vmapped seeds, on random data
#   bash scripts/gpu_stochastic_mujoco.sh study  # hours: the data, then
#                                                # studies/stochastic_mujoco_paper.toml
# JAX with CUDA must be installed (pip install -e '.[gpu]'); results go to $OUT (default
# ./gpu_stochastic_mujoco).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-gpu_stochastic_mujoco}"
mkdir -p "$out"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
nvidia-smi > "$out/nvidia-smi.txt" 2>&1 || true
case "${1:-rate}" in
  rate)
    # mqn-cqr-cql-5seeds: the released MQN with the cql penalty at hopper sizes; cql: CQL(H)
    python -m mqncqr bench --scan-steps 100 --repeats 3 --json "$out/rate.json" \
      --cases mqn-cqr-cql-5seeds mqn-cqr-cql cql 2>&1 | tee "$out/rate.log" ;;
  study)
    python scripts/make_datasets.py --only hopper-medium --no-progress
    python -m mqncqr compare --study studies/stochastic_mujoco_paper.toml \
      --out runs/paper_scale --no-progress 2>&1 | tee "$out/study.log"
    python scripts/export_study.py runs/paper_scale "$out/paper_scale" ;;
  *) echo "usage: $0 rate|study" >&2; exit 2 ;;
esac
