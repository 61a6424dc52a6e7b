#!/usr/bin/env bash
# Fresh machine -> the main job end to end on the embedded default:
#  1. set-up (venv, pip, Rust build, Python bindings);
#  2. generate a procedural synthetic data set (cached in data/), train the tiny config on
#     CPU, evaluate the held-out sequences against an untrained model and a
#     constant-velocity baseline, export the best checkpoint to safetensors + ONNX;
#  3. the deployment path: a demo sequence is converted to an MCAP stream with the IMU
#     delayed by 0.1 s, `dap-pose run` (Rust, no Python) estimates its poses and the
#     offset, and the result is scored against `python -m dap.evaluate` on the same data.
# Extra arguments go to `python -m dap.train`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup_env.sh
PY=.venv/bin/python

RUN="runs/quickstart"
echo "== training the tiny config on the embedded synthetic data set (minutes on 2 cores)"
"$PY" -m dap.train --out "$RUN" "$@"
echo "== exporting the best checkpoint to safetensors + ONNX"
"$PY" -m dap.export --checkpoint "$RUN/best.pt" --out "$RUN/export"

# Semi-real demo when the KITTI ground truth is at hand (real trajectory + IMU, rendered
# images, simulated GNSS; sequence 07 is held out from the shipped model's training),
# with the shipped model; otherwise a procedural sequence with the model trained above.
KITTI="${DAP_KITTI_ROOT:-$ROOT/../shared/kitti}"
DEMO="data/stream-demo"
if [ -f "$KITTI/imus/07.mat" ]; then
    SEQ=07; WEIGHTS=models/tiny-semireal.safetensors
    echo "== demo sequence: KITTI 07 trajectory and IMU from $KITTI, rendered images (first 600 frames)"
    "$PY" -m dap.data.generate --from-kitti "$KITTI" --sequences $SEQ --max-frames 600 --out "$DEMO" --quiet
else
    SEQ=90; WEIGHTS="$RUN/export/model.safetensors"
    echo "== no KITTI ground truth at $KITTI: procedural demo sequence (synthetic)"
    "$PY" -m dap.data.generate --sequences $SEQ --frames 600 --seed 90 --out "$DEMO" --quiet
fi
# The shipped model's DTA finds the IMU offset (docs/RESULTS.md): the demo stream delays the
# IMU by 0.1 s. (The procedural fallback uses the default model, which has DTA off.)
DELAY="${DAP_DEMO_IMU_DELAY:-0.1}"
STREAM="$DEMO/$SEQ-imu-delay-$DELAY.mcap"
"$PY" -m dap.data.to_mcap --sequence "$DEMO" $SEQ --imu-delay "$DELAY" --out "$STREAM"
mkdir -p "$RUN/stream"
echo "== dap-pose run on $STREAM with $WEIGHTS"
target/release/dap-pose run --weights "$WEIGHTS" --input "$STREAM" --output "$RUN/stream/$SEQ.txt" \
    --log "$RUN/stream/$SEQ.jsonl" --pose-mcap "$RUN/stream/$SEQ-poses.mcap" \
    --summary-json "$RUN/stream/summary.json"
echo "== scores on the same data (rendered images, not a KITTI benchmark result)"
"$PY" -m dap.metrics --gt "$DEMO/poses/$SEQ.txt" --est "$RUN/stream/$SEQ.txt" --plot "$RUN/stream/$SEQ.png"
"$PY" -m dap.evaluate --weights "$WEIGHTS" --data "$DEMO" --sequences $SEQ --imu-delay "$DELAY" --baselines \
    --out "$RUN/stream/offline" --quiet
