#!/usr/bin/env bash
# The GPU figures of the README's Table 3: batch-1 CUDA latency (PyTorch FP32 and FP16, and
# TensorRT FP32/FP16 engines built from the ONNX export where the tensorrt package is
# installed) of the LiMoSeg head, the opt-in fast head and the motion + detection model, all at
# the paper's 480 x 320 grid with T = 3. Random weights: latency does not depend on them.
#
#   scripts/gpu_check.sh                 # uses python3 on PATH (bevmtl and a CUDA torch)
#   PYTHON=.venv/bin/python scripts/gpu_check.sh --repeat 100
#
# Needs a CUDA GPU; prints one markdown table per model, headed by the GPU's name.
set -euo pipefail
PY="${PYTHON:-python3}"
cd "$(dirname "$0")/.."
"$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA GPU visible to torch')"
for setup in "experiment=limoseg" "experiment=[limoseg,limoseg_fast]" "experiment=multitask grid=paper"; do
    echo "## $setup"
    # shellcheck disable=SC2086  # the setup holds several overrides on purpose
    "$PY" -m bevmtl.cli.bench gpu "$@" $setup
    echo
done
