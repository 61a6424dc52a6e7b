"""Calibrate a trained covariance head on validation frames (temperature scaling).

The model is run as a stream (dap.evaluate.predict_sequence) on the validation tail of each
training sequence (the last --val-fraction of its frames, the same split dap.train holds
out); per output channel c the scale s_c = mean(e_c^2 / sigma_c^2) of the emitted pairs'
errors over their predicted variances is what would make those variances right on
average, and log(s_c) is added to the head's bias (decoder.uncertainty.bias), so the pose
is untouched and the runtimes need nothing new. Never run it on test sequences.

    python scripts/calibrate_covariance.py --weights runs/X/export/model.safetensors \
        --data data/semireal-64x128 --out runs/X/export/model-calibrated.safetensors
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from dap import geometry, uncertainty  # noqa: E402
from dap.data.kitti import KittiSequence, load_sequence  # noqa: E402
from dap.data.windows import split_frame_range  # noqa: E402
from dap.evaluate import predict_sequence  # noqa: E402
from dap.export import load_exported  # noqa: E402
from dap.model.decoder import LOG_VAR_MAX, LOG_VAR_MIN  # noqa: E402
from dap.weights import save_weights  # noqa: E402

TRAIN_SEQUENCES = ["00", "01", "02", "04", "06", "08", "09"]


def errors_and_log_vars(model: torch.nn.Module, seqs: list[KittiSequence], cfg: dict) -> tuple[np.ndarray, np.ndarray]:
    """(P, 6) errors and log-variances of every emitted pair of the sequences, as a stream."""
    errors, log_vars = [], []
    for seq in seqs:
        pred = predict_sequence(model, seq, cfg, progress=False)
        errors.append(uncertainty.pair_errors(geometry.relative_poses(pred["poses"]), geometry.relative_poses(seq.poses)))
        log_vars.append(pred["log_var"])
    return np.concatenate(errors), np.concatenate(log_vars)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="the training data set")
    parser.add_argument("--sequences", nargs="+", default=TRAIN_SEQUENCES, help="training sequences")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    model, cfg = load_exported(args.weights)
    model.eval()
    if getattr(model.decoder, "covariance", "none") != "diagonal":
        print(f"error: {args.weights} has no covariance head (decoder.covariance)", file=sys.stderr)
        return 1
    vals = []
    for name in args.sequences:
        seq = load_sequence(args.data, name)
        (_, cut), _ = split_frame_range(seq.num_frames, args.val_fraction, min_frames=cfg["seq_len"])
        vals.append(seq.frames_from(cut, cfg["imu_per_frame"]))
        print(f"{name}: {len(vals[-1].poses)} validation frames", flush=True)
    e, lv = errors_and_log_vars(model, vals, cfg)
    before = uncertainty.calibration(e, lv)
    shift = np.log(np.mean(e * e * np.exp(-lv), axis=0))
    with torch.no_grad():
        model.decoder.uncertainty.bias += torch.from_numpy(shift).to(model.decoder.uncertainty.bias.dtype)
    source = f"{args.weights.name} calibrated on the validation tails of {' '.join(args.sequences)} of {args.data}"
    save_weights(model, args.out, source)
    # what the saved model gives (the head's clamp to [LOG_VAR_MIN, LOG_VAR_MAX] included)
    calibrated, _ = load_exported(args.out)
    e2, lv2 = errors_and_log_vars(calibrated.eval(), vals, cfg)
    after = uncertainty.calibration(e2, lv2)
    clamped = [c for c in range(6) if np.any(lv2[:, c] <= LOG_VAR_MIN) or np.any(lv2[:, c] >= LOG_VAR_MAX)]
    if clamped:
        print(f"warning: channels {clamped} reach the head's clamp [{LOG_VAR_MIN}, {LOG_VAR_MAX}] after scaling: "
              "their variances are not scaled fully", file=sys.stderr)
    report = {"pairs": int(len(e)), "log_scale": shift.tolist(), "before": before, "after": after, "clamped": clamped}
    print(json.dumps(report, indent=2))
    print(f"wrote {args.out} (sigma scaled by {', '.join(f'{math.exp(0.5 * v):.2f}' for v in shift)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
