#!/usr/bin/env bash
# The issue-6 GPU check in one short run, for a lent device machine (JAX with CUDA is already
# installed there; nothing outside it can be reached, so the project runs from its source
# tree). Results go to $OUT (or ./gpu_bench when OUT is unset):
#   bench_gpu.json       mqncqr bench, the targets first (the JSON is rewritten after
#                        every case, so a run cut short keeps what it finished): mqn-cqr-cql
#                        and its whole-set reference, -fast by fraction and whole, the 5-seed
#                        vmapped mqn-cqr-cql by fraction and whole, then mqn-cqr-paper, sac,
#                        -bf16 and the 5-seed mqn-cqr-paper. The by-fraction loop is many small
#                        kernels, which a GPU may run worse than one large pass: these pairs
#                        say which default a GPU should get.
#   nvidia-smi.txt       the card
# Projection for the target (1M updates of mqn-cqr-cql in under 30 minutes): 1e6 / updates/s.
#
#     bash scripts/gpu_bench.sh            # about 7-10 minutes on an H100 (estimate), compile included
set -euo pipefail
out="${OUT:-gpu_bench}"
mkdir -p "$out"
nvidia-smi > "$out/nvidia-smi.txt" 2>&1 || true
# run from the source tree, not installed: building needs setuptools >= 77, which an offline
# machine may not have (the dependencies, jax included, must already be there)
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
python -c "import jax, mqncqr; print(jax.devices())" | tee "$out/devices.txt"
# 100 updates per timed call, as training's K = 250 would see them (at GPU speeds a call's
# fixed costs weigh more than on the CPU, docs/performance.md#fixed-costs-of-a-call)
python -m mqncqr bench --scan-steps 100 --repeats 5 --json "$out/bench_gpu.json" --cases \
  mqn-cqr-cql mqn-cqr-cql-plain mqn-cqr-cql-fast mqn-cqr-cql-fast-plain \
  mqn-cqr-cql-5seeds mqn-cqr-cql-plain-5seeds mqn-cqr-paper sac mqn-cqr-cql-bf16 \
  mqn-cqr-paper-5seeds 2>&1 | tee "$out/bench_gpu.log"
