"""Would the stream filter's own state calibrate the covariance head? (issue 24 evidence)

Refits the shipped head's log-variances per output channel c as

    log s2_c = a_c * log_var_c + b_c * log(sigma_step^2) + d_c

by the Gaussian NLL on the validation tail of each training sequence. sigma_step is the
camera step's 1-sigma the stream's filter (dap.ins.EskfFrame) states itself: the pair
interval times the root of the trace of its velocity covariance. That is the ESKF's while it
runs, FixSmoother's before the start. The filter is fed the ground-truth rotations and the
IMU at the sequence's lag, as the training windows are. The fit is then scored on the test
sequences: coverage of the 1- and 2-sigma chi-square regions and Spearman(sigma_t, error),
without the step term (a, d alone: temperature scaling) and with it. A post-hoc refit on
validation tails (which hold no pre-start pairs): the evidence behind the learned input
decoder.covariance_input "features+step_log_var" that the runtimes now compute.

    python scripts/covariance_inputs.py --weights models/tiny-semireal.safetensors \
        --train-data data/semireal-64x128-mix \
        --train-sequences 00 01 02 04 06 08 09 u00 u01 u02 u04 u06 u08 u09 \
        --test open-sky=data/semireal-64x128-seed7 urban=data/semireal-64x128-urban-seed7
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from dap import geometry, ins, uncertainty  # noqa: E402
from dap.data.imu_lag import measure_imu_lag  # noqa: E402
from dap.data.kitti import KittiSequence, gnss_enu, load_sequence  # noqa: E402
from dap.data.windows import pair_candidate_imu, split_frame_range  # noqa: E402
from dap.evaluate import predict_sequence  # noqa: E402
from dap.export import load_exported  # noqa: E402


def step_sigma(seq: KittiSequence, imu_per_frame: int) -> np.ndarray:
    """(P,) the camera step's 1-sigma (m) the stream filter states after each pair."""
    fixes = gnss_enu(seq)
    if fixes is None:
        raise SystemExit(f"sequence {seq.name} has no GNSS")
    pairs = seq.num_frames - 1
    rel = geometry.relative_poses(seq.poses)
    steps = np.diff(fixes, axis=0)
    valid = np.isfinite(steps).all(axis=1)
    windows, _ = pair_candidate_imu(seq.imu, pairs, np.array([measure_imu_lag(seq)]), imu_per_frame, 0)
    dt = np.diff(seq.times)
    var = seq.gnss_sigma * seq.gnss_sigma
    frame = ins.EskfFrame(seq.poses[0, :3, :3])
    out = np.empty(pairs)
    for k in range(pairs):
        frame.step(rel[k, :3, :3], steps[k] if valid[k] else np.zeros(3), bool(valid[k]), windows[k, 0],
                   float(dt[k]), fixes[k + 1], (float(var[k + 1, 0]), float(var[k + 1, 1])))
        if frame.filter is not None:
            velocity_cov = frame.filter.cov[3:6, 3:6]
        elif frame.smoother.state is not None:
            velocity_cov = frame.smoother.cov[3:6, 3:6]
        else:
            velocity_cov = np.eye(3) * ins.SMOOTHER_START_VELOCITY ** 2
        out[k] = math.sqrt(float(np.trace(velocity_cov))) * dt[k]
    return out


def collect(model: torch.nn.Module, cfg: dict, root: Path, names: list[str], tail: bool) -> list[tuple[np.ndarray, ...]]:
    """Per sequence: (P, 6) errors, (P, 6) log-variances, (P,) step sigmas (the validation
    tail only with `tail`)."""
    out = []
    for name in names:
        seq = load_sequence(root, name)
        pred = predict_sequence(model, seq, cfg, progress=False)
        errors = uncertainty.pair_errors(geometry.relative_poses(pred["poses"]), geometry.relative_poses(seq.poses))
        sigma = step_sigma(seq, cfg["imu_per_frame"])
        keep = slice(split_frame_range(seq.num_frames, 0.1, cfg["seq_len"])[1][0], None) if tail else slice(None)
        out.append((errors[keep], pred["log_var"][keep], sigma[keep]))
    return out


def refit(theta: np.ndarray, log_var: np.ndarray, sigma: np.ndarray, with_step: bool) -> np.ndarray:
    a, b, d = theta[:6], theta[6:12], theta[12:18]
    z = a * log_var + d
    return z + b * np.log(sigma * sigma)[:, None] if with_step else z


def fit(errors: np.ndarray, log_var: np.ndarray, sigma: np.ndarray, with_step: bool) -> tuple[np.ndarray, float]:
    from scipy.optimize import minimize

    def nll(theta: np.ndarray) -> float:
        z = refit(theta, log_var, sigma, with_step)
        return float(np.mean(0.5 * (errors * errors * np.exp(-z) + z)))

    best = minimize(nll, np.concatenate([np.ones(6), np.zeros(12)]), method="L-BFGS-B")
    return best.x, float(best.fun)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--train-data", type=Path, required=True)
    p.add_argument("--train-sequences", nargs="+", required=True)
    p.add_argument("--test", nargs="+", required=True, metavar="NAME=DIR", help="test sets (sequences 05 07 10)")
    p.add_argument("--test-sequences", nargs="+", default=["05", "07", "10"])
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    model, cfg = load_exported(args.weights)
    model.eval()
    val = collect(model, cfg, args.train_data, args.train_sequences, tail=True)
    errors, log_var, sigma = (np.concatenate([v[i] for v in val]) for i in range(3))
    tests = {}
    for item in args.test:
        name, _, root = item.partition("=")
        tests[name] = collect(model, cfg, Path(root), args.test_sequences, tail=False)
    print("coverage 1 sigma / 2 sigma (%) / Spearman(sigma_t, error), per test sequence "
          + " / ".join(args.test_sequences))
    rows = [("the head as shipped", None)]
    for with_step in (False, True):
        theta, value = fit(errors, log_var, sigma, with_step)
        label = "refit with the filter's step sigma" if with_step else "refit without it (temperature scaling)"
        rows.append((f"{label} (validation NLL {value:.3f})", (theta, with_step)))
    for label, how in rows:
        print(label)
        for name, seqs in tests.items():
            cells = []
            for e, lv, s in seqs:
                z = lv if how is None else refit(how[0], lv, s, how[1])
                c = uncertainty.calibration(e, z)
                cells.append(f"{100 * c['coverage_1sigma']:.1f} / {100 * c['coverage_2sigma']:.1f} / {c['spearman_t']:+.2f}")
            print(f"  {name}: " + "   ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
