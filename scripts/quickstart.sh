#!/usr/bin/env bash
# Fresh machine -> the main job end to end on the embedded default (synthetic data).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup_env.sh

echo "== generating the default synthetic data set (procedural trajectories, seed 0)"
.venv/bin/python -m dap.data.generate --out data/synthetic --seed 0 --sequences 00 01 02 --frames 300
