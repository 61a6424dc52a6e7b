#!/usr/bin/env python3
"""Trajectory accuracy of the runtime's bf16 path against fp32 (docs/RUNTIME.md, "bf16").

    .venv/bin/python scripts/precision_trajectories.py --weights models/tiny-semireal.safetensors \\
        --data data/semireal-64x128 --sequences 05 07 10 [--imu-delay 0.1] [--out FILE.json]

For each sequence it runs the deployment binary (`target/release/dap-pose run`, KITTI folder
input, `--threads 1`) once per precision and reports KITTI t_rel / r_rel against the
sequence's poses (`dap.metrics.kitti_errors`), the relative change of t_rel, how often the
per-pair DTA choice (`selected_v` in the JSON-lines log) agrees, and the largest
difference between the two runs' relative poses. bf16 needs AVX512-BF16: on other CPUs the
binary refuses `--precision bf16` and this script says so and exits 2.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

from dap.data.kitti import read_poses  # noqa: E402
from dap.metrics import kitti_errors  # noqa: E402

BINARY = ROOT / "target" / "release" / "dap-pose"


def run(weights: Path, seq_dir: Path, precision: str, delay: float, work: Path) -> tuple[np.ndarray, list[dict[str, Any]], dict[str, Any]]:
    poses, log, summary = work / f"poses-{precision}.txt", work / f"log-{precision}.jsonl", work / f"summary-{precision}.json"
    cmd = [str(BINARY), "run", "--weights", str(weights), "--input", str(seq_dir), "--output", str(poses),
           "--log", str(log), "--summary-json", str(summary), "--threads", "1", "--quiet", "--precision", precision]
    if delay:
        cmd += ["--imu-delay", str(delay)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        print(f"dap-pose run --precision {precision} failed ({r.returncode}): {r.stderr.strip()}", file=sys.stderr)
        # 2: this CPU cannot run bf16 (the binary says so); 1: anything else
        sys.exit(2 if "bf16 needs" in r.stderr else 1)
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return read_poses(poses), records, json.loads(summary.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True, help="KITTI-layout root (sequences/XX, poses/XX.txt)")
    ap.add_argument("--sequences", nargs="+", default=["05", "07", "10"])
    ap.add_argument("--imu-delay", type=float, default=0.0)
    ap.add_argument("--out", type=Path, help="also write the results as JSON")
    args = ap.parse_args()
    if not BINARY.exists():
        sys.exit(f"{BINARY} is missing: build it with `cargo build --release -p dap-pose`")
    rows = []
    for seq in args.sequences:
        gt = read_poses(args.data / "poses" / f"{seq}.txt")
        with tempfile.TemporaryDirectory() as tmp:
            res = {p: run(args.weights, args.data / "sequences" / seq, p, args.imu_delay, Path(tmp)) for p in ("fp32", "bf16")}
        err = {p: kitti_errors(gt, res[p][0]) for p in res}
        sel = {p: [r.get("selected_v") for r in res[p][1]] for p in res}
        pairs = [(a, b) for a, b in zip(sel["fp32"], sel["bf16"]) if a is not None]
        agree = sum(a == b for a, b in pairs)
        rel = {p: np.array([r["relative"] for r in res[p][1] if r.get("relative") is not None], dtype=float) for p in res}
        rel_d = float(np.abs(rel["fp32"] - rel["bf16"]).max()) if rel["fp32"].size else 0.0
        t32, tb = err["fp32"]["t_rel"], err["bf16"]["t_rel"]
        row = {"sequence": seq, "frames": len(gt), "t_rel_fp32": t32, "t_rel_bf16": tb, "t_rel_change_rel": (tb - t32) / t32,
               "r_rel_fp32": err["fp32"]["r_rel"], "r_rel_bf16": err["bf16"]["r_rel"], "dta_agree": agree, "dta_pairs": len(pairs),
               "relative_pose_max_abs_diff": rel_d,
               # as the binary reported them (its summary): what actually ran
               "kernels": {p: f"{res[p][2]['precision']} ({res[p][2]['kernel']})" for p in res}}
        rows.append(row)
        print(f"{seq}: t_rel {t32:.3f} -> {tb:.3f} % ({100 * row['t_rel_change_rel']:+.2f} % relative), "
              f"r_rel {row['r_rel_fp32']:.3f} -> {row['r_rel_bf16']:.3f}, DTA choice agreement {agree}/{len(pairs)}, "
              f"relative pose max |d| {rel_d:.2e}; ran {row['kernels']['fp32']} vs {row['kernels']['bf16']}", flush=True)
    print("\n| sequence | frames | t_rel fp32 % | t_rel bf16 % | change (relative) | r_rel fp32 / bf16 deg/100 m | DTA choice agreement | relative pose max abs diff |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['sequence']} | {r['frames']} | {r['t_rel_fp32']:.3f} | {r['t_rel_bf16']:.3f} | {100 * r['t_rel_change_rel']:+.2f} % | "
              f"{r['r_rel_fp32']:.3f} / {r['r_rel_bf16']:.3f} | {r['dta_agree']}/{r['dta_pairs']} | {r['relative_pose_max_abs_diff']:.1e} |")
    if args.out:
        args.out.write_text(json.dumps({"weights": str(args.weights), "data": str(args.data), "imu_delay": args.imu_delay, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
