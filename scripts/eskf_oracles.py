"""How much of the oracle ESKF baseline (dap.eskf) comes from what it takes from the ground
truth: the fixes' mean offset from the track, the gravity vector in the world frame and the
start velocity. Each variant replaces one more of them by what a stream has (docs/RESULTS.md,
"Session 7"):

    oracle           dap.eskf.eskf_inputs as the evaluator's `eskf` row (IMU as streamed)
    firstfix         the ENU-to-world offset from the first fix alone (the start pose given)
    +level           gravity (0, 9.81, 0) in the world frame: camera 0 taken as level
    +gnssvel         the start velocity from the first second of fixes

    python scripts/eskf_oracles.py --data data/semireal-64x128-seed7 [--sequences 05 07 10]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from dap import eskf  # noqa: E402
from dap.data.kitti import gnss_enu, load_sequence  # noqa: E402
from dap.metrics import kitti_errors, rpe_errors  # noqa: E402

VARIANTS = ("oracle", "firstfix", "firstfix+level", "firstfix+level+gnssvel")


def variant_poses(seq, variant: str) -> np.ndarray:
    inputs = eskf.eskf_inputs(seq, 0, true_offset=False)
    enu = gnss_enu(seq)
    a, _ = eskf.gnss_alignment_from_truth(seq, enu)
    if "firstfix" in variant:
        first = np.flatnonzero(np.isfinite(enu).all(axis=1))[0]
        inputs["fixes"] = (enu - (enu[first] - a @ seq.poses[first, :3, 3])) @ a
    if "level" in variant:
        inputs["gravity"] = np.array([0.0, 9.81, 0.0])
    if "gnssvel" in variant:
        f = inputs["fixes"]
        v = np.flatnonzero(np.isfinite(f).all(axis=1))[:11]
        inputs["start_velocity"] = (f[v[-1]] - f[v[0]]) / (seq.times[v[-1]] - seq.times[v[0]])
    return eskf.run_eskf(**inputs)["poses"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, type=Path)
    parser.add_argument("--sequences", nargs="+", default=["05", "07", "10"])
    args = parser.parse_args()
    seqs = [load_sequence(args.data, n, require_images=False) for n in args.sequences]
    print("| variant | " + " | ".join(f"{s.name} t_rel / RPE(1)" for s in seqs) + " | mean |")
    print("|---|" + "---|" * (len(seqs) + 1))
    for variant in VARIANTS:
        rows = []
        for seq in seqs:
            est = variant_poses(seq, variant)
            rows.append((kitti_errors(seq.poses, est, extras=False)["t_rel"], rpe_errors(seq.poses, est)["rpe1_t"]))
        mean = np.mean(rows, axis=0)
        print(f"| {variant} | " + " | ".join(f"{t:.3f} / {r:.3f}" for t, r in rows) + f" | {mean[0]:.3f} / {mean[1]:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
