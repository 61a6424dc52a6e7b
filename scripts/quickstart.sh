#!/usr/bin/env bash
# Fresh machine -> the main job end to end on the embedded default: generate a procedural
# synthetic data set (cached in data/), train the tiny config on CPU, evaluate the held-out
# sequences against an untrained model and a constant-velocity baseline, export the model.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup_env.sh

RUN="runs/quickstart"
echo "== training the tiny config on the embedded synthetic data set (a few minutes on 2 cores)"
.venv/bin/python -m dap.train --out "$RUN" "$@"
echo "== exporting the best checkpoint to safetensors + ONNX"
.venv/bin/python -m dap.export --checkpoint "$RUN/best.pt" --out "$RUN/export"
