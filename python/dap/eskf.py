"""Causal loosely coupled GNSS/INS error-state Kalman filter: the learning-free anchor.

What users compare a learned VIO/VIG model against is a GNSS/INS filter, not "gyro + raw
GNSS steps". This is a textbook 15-state ESKF (Sola 2017, "Quaternion kinematics for the
error-state Kalman filter"; Groves 2013, ch. 14) run causally over a sequence:

- Nominal state in the world frame W of the sequence (camera 0 of frame 0, KITTI: x right,
  y down, z forward): position p and velocity v of the IMU/camera point (they share the
  origin, docs/CONVENTIONS.md), attitude R = R_W_IMU, gyro bias b_g, accelerometer bias
  b_a. Error state (15): dp, dv, dtheta (body frame, R_true = R Exp(dtheta)), db_g, db_a.
- Propagation at the IMU rate (100 Hz samples, each interval pair_dt / 10 long as the
  other baselines take it): midpoint rule, w = w_m - b_g, a = f_m - b_a,
  v += (R a + g_W) dt, p += v dt + (R a + g_W) dt^2 / 2, R = R Exp(w dt); the error
  covariance with F = I + A dt and white accelerometer / gyro noise and bias random walks.
- Updates at every frame (10 Hz), in this order: the land-vehicle non-holonomic
  constraint (the velocity in the vehicle frame has no lateral and no vertical part, a
  pseudo-measurement of sigma `nhc_sigma`; the vehicle's forward axis is the camera's z
  axis pitched up by `vehicle_pitch_deg`, and the camera, `nhc_lever_m` ahead of the rear
  axle, moves sideways at yaw rate x lever: both measured on the training ground truth), then
  the GNSS position fix when the frame has one (`gnss/XX.txt` through dap.data.kitti: an
  outage or a frame a slower receiver does not report is a NaN row), white, with the fix's
  stated 1-sigma accuracy times `gnss_stated_scale_h` / `_v` (a 3-column file states
  none: then `gnss_sigma_h` / `_v`): the Gauss-Markov bias of the fixes is not a state, so
  the tuned factors inflate the stated accuracy to cover it.
- Output: every frame's camera pose T_W_cam = [R C^T | p] (C = the camera-from-IMU
  rotation, `KittiSequence.cam_imu_rotation` or dap.geometry.R_CAM_IMU), after that
  frame's updates: causal, one pose per image.

Given from the ground truth (an oracle, the same for every variant; say so when quoting):
the start state (pose of frame 0, velocity from the first two ground-truth positions) and
the constants that tie the world frame to the sensors' frames, which a real GNSS/INS gets
from its own alignment: the world-to-ENU map, heading and offset (least squares of the
ground-truth track onto the fixes, camera 0 taken as level as the generator does), and
the gravity vector in W (the mean world-frame specific force over the sequence, from the
ground-truth attitude and the IMU: KITTI's camera 0 is 1-3.5 degrees off level, which a
level assumption would turn into attitude errors of that size).

IMU timing, as the other baselines (`dap.baselines.stamped_imu_windows`): under an
injected delay of d samples the IMU as streamed is the shift-0 candidate of every pair.
`eskf` runs on it with no offset estimation (the KITTI IMU's own ~55 ms lag stays in it);
`eskf_true_offset` is given the true offset d + lag (lag = dap.baselines.measure_imu_lag,
from the ground truth), i.e. runs on the samples measured during each frame interval. It
then uses samples stamped up to d + lag after a frame: causal with that latency.

Noise constants: `dap.ins.TUNED`, tuned once on the training sequences (00 01 02 04 06 08 09) of
the semi-real data, never on 05/07/10, with `TUNE_COMMAND`.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from dap import geometry
from dap.cli import add_debug_flag, command
from dap.data.imu_lag import measure_imu_lag
from dap.data.kitti import KittiSequence, gnss_enu
from dap.data.windows import pair_candidate_imu
from dap.ins import TUNED, Eskf, EskfParams
from dap.timing import IMU_PER_FRAME

# The filter and its tuned noise constants live in dap.ins (one filter for this baseline
# and the motion prior's "eskf" camera steps); TUNE_COMMAND wrote TUNED there.
TUNE_COMMAND = "PYTHONPATH=python .venv/bin/python -m dap.eskf --tune --data data/semireal-64x128"


# --------------------------------------------------------------------------------------
# inputs


def imu_stream(seq: KittiSequence, delay: int, shift: int = 0,
               imu_per_frame: int = IMU_PER_FRAME) -> tuple[np.ndarray, np.ndarray]:
    """The IMU as the filter reads it: (M, 6) samples on the frame grid and (M-1,) interval
    lengths (pair_dt / imu_per_frame). Sample 10k + r is the candidate `shift` of pair k
    under an injected delay of `delay` samples (dap.data.windows.pair_candidate_imu, edge-
    clamped like the windows): shift 0 is the IMU as streamed, shift = delay + lag the
    samples really measured during each frame interval."""
    if seq.imu is None:
        raise ValueError(f"sequence {seq.name} has no IMU data; the ESKF needs it")
    pairs = seq.num_frames - 1
    windows, _ = pair_candidate_imu(seq.imu, pairs, np.array([shift]), imu_per_frame, delay)
    w = windows[:, 0].astype(np.float64)  # the model's float32 samples, as the other baselines
    samples = np.concatenate([w[:, :imu_per_frame].reshape(-1, 6), w[-1:, imu_per_frame]])
    dt = np.repeat(np.diff(seq.times) / imu_per_frame, imu_per_frame)
    return samples, dt


def enu_heading_from_truth(seq: KittiSequence, enu: np.ndarray) -> float:
    """Heading psi (rad) of enu = Rz(psi) WORLD_TO_ENU_LEVEL p_world + c that best lays the
    ground-truth track onto the fixes (2-D Procrustes over the valid fixes; oracle)."""
    valid = np.isfinite(enu).all(axis=1)
    if valid.sum() < 2:
        return 0.0
    q = (seq.poses[valid, :3, 3] @ geometry.WORLD_TO_ENU_LEVEL.T)[:, :2]
    e = enu[valid, :2]
    q, e = q - q.mean(0), e - e.mean(0)
    cross = float(np.sum(q[:, 0] * e[:, 1] - q[:, 1] * e[:, 0]))
    dot = float(np.sum(q[:, 0] * e[:, 0] + q[:, 1] * e[:, 1]))
    return math.atan2(cross, dot) if abs(cross) + abs(dot) > 1e-9 else 0.0


def gnss_alignment_from_truth(seq: KittiSequence, enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, c) with enu = A p_world + c (oracle): A = Rz(psi) WORLD_TO_ENU_LEVEL with the
    fitted heading, c the mean offset of the fixes from the mapped ground-truth track. The
    start position is then known in the fixes' frame (a single fix would put it off by
    that fix's error, a spurious jump in the first frames)."""
    psi = enu_heading_from_truth(seq, enu)
    cz, sz = math.cos(psi), math.sin(psi)
    a = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]]) @ geometry.WORLD_TO_ENU_LEVEL
    valid = np.isfinite(enu).all(axis=1)
    if not valid.any():
        return a, np.zeros(3)
    return a, (enu[valid] - seq.poses[valid, :3, 3] @ a.T).mean(0)


def gravity_from_truth(seq: KittiSequence, rot_cam_imu: np.ndarray, imu_per_frame: int = IMU_PER_FRAME) -> np.ndarray:
    """(3,) gravity in the world frame (m/s^2; oracle): g = dv / T - mean(R_W_IMU f) over
    the frames, R_W_IMU from the ground-truth camera attitude (a = f + g averaged over the
    sequence; dv / T from its first and last ground-truth velocities)."""
    f = seq.imu[::imu_per_frame, :3]
    rot = seq.poses[:, :3, :3] @ rot_cam_imu  # R_W_IMU = R_W_cam C
    specific = np.einsum("kij,kj->ki", rot, f).mean(0)
    p, t = seq.poses[:, :3, 3], seq.times
    v0 = (p[1] - p[0]) / (t[1] - t[0])
    v1 = (p[-1] - p[-2]) / (t[-1] - t[-2])
    return (v1 - v0) / (t[-1] - t[0]) - specific


# --------------------------------------------------------------------------------------
# the filter


def run_eskf(
    imu: np.ndarray,
    dt: np.ndarray,
    fixes: np.ndarray,
    gnss_cov: np.ndarray,
    start_pose: np.ndarray,
    start_velocity: np.ndarray,
    gravity: np.ndarray,
    rot_cam_imu: np.ndarray,
    params: EskfParams = TUNED,
    imu_per_frame: int = IMU_PER_FRAME,
) -> dict[str, np.ndarray]:
    """Run the filter over one sequence, everything in the world frame.

    imu (M, 6) ax ay az wx wy wz on the frame grid (sample imu_per_frame k = frame k), dt
    (M-1,) interval lengths; fixes (F, 3) GNSS positions in the world frame, NaN rows
    without a fix; gnss_cov (F, 3, 3) (or one (3, 3) for all) their covariance; start_pose (4, 4) T_W_cam of frame 0;
    start_velocity (3,) m/s; gravity (3,) m/s^2 in W; rot_cam_imu (3, 3) p_cam = C p_imu.

    Returns `poses` (F, 4, 4) camera poses after each frame's updates, `bias_gyro`,
    `bias_accel` (F, 3), `velocity` (F, 3).
    """
    frames = fixes.shape[0]
    gnss_cov = np.broadcast_to(np.asarray(gnss_cov, dtype=np.float64), (frames, 3, 3))
    if imu.shape[0] != (frames - 1) * imu_per_frame + 1:
        raise ValueError(f"{imu.shape[0]} IMU samples for {frames} frames")
    c = np.asarray(rot_cam_imu, dtype=np.float64)
    f = Eskf(start_pose[:3, :3] @ c, start_pose[:3, 3].astype(np.float64), start_velocity, gravity, c, params,
             params.init_position, params.init_velocity, params.init_attitude_deg)
    poses = np.empty((frames, 4, 4))
    out_bg, out_ba, out_v = np.empty((frames, 3)), np.empty((frames, 3)), np.empty((frames, 3))
    for k in range(frames):
        if k > 0:
            lo, hi = (k - 1) * imu_per_frame, k * imu_per_frame
            f.propagate(imu[lo:hi + 1], dt[lo:hi])
            f.constrain(float(imu[hi, 5]))
        if np.isfinite(fixes[k]).all():
            f.fix(fixes[k], gnss_cov[k])
        poses[k] = geometry.make_pose(f.camera_rotation(), f.pos)
        out_bg[k], out_ba[k], out_v[k] = f.bg, f.ba, f.vel
    return {"poses": poses, "bias_gyro": out_bg, "bias_accel": out_ba, "velocity": out_v}


def fix_covariance_enu(seq: KittiSequence, params: EskfParams) -> np.ndarray:
    """(F, 3, 3) ENU covariance the filter gives each fix: the stated accuracy times the
    tuned factors where the file states one, else the tuned sigmas."""
    frames = seq.num_frames
    stated = getattr(seq, "gnss_sigma", None)
    stated = np.full((frames, 2), math.nan) if stated is None else np.asarray(stated, dtype=np.float64)
    known = np.isfinite(stated).all(axis=1)
    sigma_h = np.where(known, stated[:, 0] * params.gnss_stated_scale_h, params.gnss_sigma_h)
    sigma_v = np.where(known, stated[:, 1] * params.gnss_stated_scale_v, params.gnss_sigma_v)
    cov = np.zeros((frames, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = sigma_h ** 2
    cov[:, 2, 2] = sigma_v ** 2
    return cov


def eskf_inputs(seq: KittiSequence, delay: int, true_offset: bool = False, params: EskfParams = TUNED,
                imu_per_frame: int = IMU_PER_FRAME, lag: int | None = None) -> dict[str, Any] | None:
    """run_eskf's keyword arguments for a sequence under an injected IMU delay of `delay`
    samples (None without GNSS). true_offset: the IMU shifted by the true offset delay + lag
    (lag: the IMU's own lag, default dap.baselines.measure_imu_lag from the ground truth)
    instead of the IMU as streamed. The start state and the frame alignment come from the
    ground truth (module docstring)."""
    enu = gnss_enu(seq)
    if enu is None:
        return None
    if true_offset and lag is None:
        lag = measure_imu_lag(seq)
    shift = delay + (lag or 0) if true_offset else 0
    imu, dt = imu_stream(seq, delay, shift, imu_per_frame)
    rot_cam_imu = getattr(seq, "cam_imu_rotation", None)
    rot_cam_imu = geometry.R_CAM_IMU if rot_cam_imu is None else rot_cam_imu
    enu_from_world, offset = gnss_alignment_from_truth(seq, enu)
    fixes = (enu - offset) @ enu_from_world  # rows: world = A^T (enu - c); NaN rows stay NaN
    gnss_cov = enu_from_world.T @ fix_covariance_enu(seq, params) @ enu_from_world  # (F, 3, 3)
    p = seq.poses[:, :3, 3]
    return {"imu": imu, "dt": dt, "fixes": fixes, "gnss_cov": gnss_cov, "start_pose": seq.poses[0],
            "start_velocity": (p[1] - p[0]) / (seq.times[1] - seq.times[0]),
            "gravity": gravity_from_truth(seq, rot_cam_imu, imu_per_frame), "rot_cam_imu": rot_cam_imu,
            "params": params, "imu_per_frame": imu_per_frame}


def eskf_poses(seq: KittiSequence, delay: int, true_offset: bool = False, params: EskfParams = TUNED,
               imu_per_frame: int = IMU_PER_FRAME, lag: int | None = None) -> np.ndarray | None:
    """(F, 4, 4) camera poses of the ESKF on a sequence (eskf_inputs); None without GNSS."""
    inputs = eskf_inputs(seq, delay, true_offset, params, imu_per_frame, lag)
    return None if inputs is None else run_eskf(**inputs)["poses"]


# --------------------------------------------------------------------------------------
# tuning (once, on the training sequences) and a command line


TRAIN_SEQUENCES = ("00", "01", "02", "04", "06", "08", "09")
HELD_OUT = ("05", "07", "10")
MIN_SPEED = 2.0  # m/s: pairs slower than this say little about the vehicle's geometry


def vehicle_geometry_from_truth(sequences: list[KittiSequence]) -> tuple[float, float]:
    """(pitch_deg, lever_m) of the vehicle frame from ground truth, pooled over sequences:
    the mean direction of travel in the camera frame (up from z), and the slope of the
    camera's lateral (left) velocity against its yaw rate (a camera l metres ahead of the
    rear axle moves sideways at yaw_rate * l)."""
    pitch, yaw_rate, lateral = [], [], []
    for seq in sequences:
        rel = geometry.relative_poses(seq.poses)
        dt = np.diff(seq.times)
        v = rel[:, :3, 3] / dt[:, None]
        fast = np.linalg.norm(v, axis=1) > MIN_SPEED
        w_left = -geometry.so3_log(rel[:, :3, :3])[:, 1] / dt  # camera y is down
        pitch.append(np.arctan2(-v[fast, 1], v[fast, 2]))
        # the pair's mean velocity leans into the turn by half its angle: take that out
        lateral.append((-v[:, 0] - 0.5 * w_left * dt * v[:, 2])[fast])
        yaw_rate.append(w_left[fast])
    y, x = np.concatenate(lateral), np.concatenate(yaw_rate)
    lever = float(np.sum((x - x.mean()) * (y - y.mean())) / np.sum((x - x.mean()) ** 2))
    return float(np.degrees(np.mean(np.concatenate(pitch)))), lever


def score(sequences: list[KittiSequence], params: EskfParams, delay: int = 0,
          true_offset: bool = True) -> dict[str, float]:
    """Mean t_rel (%), r_rel (deg/100 m), RPE(1) translation (m) over the sequences and the
    tuning objective t_rel + r_rel + 20 RPE(1) (each term ~1 for a good filter)."""
    from dap.metrics import kitti_errors, rpe

    rows = []
    for seq in sequences:
        est = eskf_poses(seq, delay, true_offset=true_offset, params=params)
        err = kitti_errors(seq.poses, est, extras=False)
        rows.append((err["t_rel"], err["r_rel"], rpe(seq.poses, est, 1)["rpe_trans_rmse"]))
    t_rel, r_rel, rpe1 = (float(np.nanmean(col)) for col in zip(*rows))
    objective = t_rel + r_rel + 20.0 * rpe1
    return {"t_rel": t_rel, "r_rel": r_rel, "rpe1": rpe1, "objective": objective if math.isfinite(objective) else math.inf}


TUNED_NOISE = ("accel_noise", "gyro_noise", "accel_bias_walk", "gyro_bias_walk", "gnss_sigma_h", "gnss_sigma_v",
               "nhc_sigma", "init_accel_bias", "init_gyro_bias", "init_position")


def stated_accuracy(sequences: list[KittiSequence]) -> tuple[float, float] | None:
    """Median stated (horizontal, vertical) 1-sigma of the sequences' fixes; None when a
    sequence states none (3-column files)."""
    rows = []
    for seq in sequences:
        sigma = getattr(seq, "gnss_sigma", None)
        if sigma is None or not np.isfinite(sigma).all(axis=1).any():
            return None
        rows.append(sigma[np.isfinite(sigma).all(axis=1)])
    both = np.concatenate(rows)
    return float(np.median(both[:, 0])), float(np.median(both[:, 1]))


def tune(sequences: list[KittiSequence], start: EskfParams | None = None, rounds: int = 3,
         log=print) -> EskfParams:
    """Coordinate search: the vehicle geometry from the ground truth, then each noise
    constant in turn multiplied by 2^(+-1) (then +-0.5) while the objective (`score`, true
    offset, no delay) improves."""
    pitch, lever = vehicle_geometry_from_truth(sequences)
    best = replace(start or EskfParams(), vehicle_pitch_deg=round(pitch, 3), nhc_lever_m=round(lever, 3))
    log(f"vehicle geometry from the ground truth: pitch {pitch:.3f} deg, lever {lever:.3f} m")
    stated = stated_accuracy(sequences)
    # Fixes that state their accuracy are weighted by it (times a factor): search the factors
    # then, and keep the absolute sigmas (used for files that state none) equal to them.
    names = TUNED_NOISE if stated is None else tuple(
        {"gnss_sigma_h": "gnss_stated_scale_h", "gnss_sigma_v": "gnss_stated_scale_v"}.get(n, n) for n in TUNED_NOISE)
    if stated is not None:
        log(f"the fixes state {stated[0]:.4f} m / {stated[1]:.4f} m (median): tuning the factors on them")
    best_score = score(sequences, best)
    log(f"start: {best_score}")
    for r in range(rounds):
        factor = 2.0 if r == 0 else 2.0 ** 0.5
        improved = False
        for name in names:
            for direction in (factor, 1.0 / factor):
                while True:
                    trial = replace(best, **{name: float(f"{getattr(best, name) * direction:.3g}")})
                    s = score(sequences, trial)
                    if s["objective"] < best_score["objective"] - 1e-4:
                        best, best_score, improved = trial, s, True
                        log(f"  {name} = {getattr(best, name):.3g}: {s}")
                    else:
                        break
        if not improved:
            break
    if stated is not None:
        best = replace(best, gnss_sigma_h=float(f"{best.gnss_stated_scale_h * stated[0]:.3g}"),
                       gnss_sigma_v=float(f"{best.gnss_stated_scale_v * stated[1]:.3g}"))
    return best


@command
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dap.eskf", description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, type=Path, help="KITTI-layout data root with gnss/ (images not needed)")
    parser.add_argument("--sequences", nargs="+", default=None,
                        help="sequences (default: 05 07 10; with --tune the training ones 00 01 02 04 06 08 09)")
    parser.add_argument("--imu-delay", nargs="+", type=float, default=[0.0], help="IMU delays in seconds")
    parser.add_argument("--tune", action="store_true", help="tune the noise constants on --sequences and print them")
    add_debug_flag(parser)
    args = parser.parse_args(argv)

    from dap.data.kitti import load_sequence

    names = args.sequences or list(TRAIN_SEQUENCES if args.tune else HELD_OUT)
    if args.tune and set(names) & set(HELD_OUT):
        parser.error(f"tuning on a held-out sequence ({' '.join(HELD_OUT)}) is refused")
    sequences = [load_sequence(args.data, n, require_images=False) for n in names]
    if args.tune:
        start = time.time()
        best = tune(sequences, log=lambda m: print(m, flush=True))
        print(f"tuned in {time.time() - start:.0f} s on {' '.join(names)}:")
        print("TUNED = EskfParams(" + ", ".join(f"{k}={v!r}" for k, v in best.to_dict().items()) + ")")
        return 0
    from dap.metrics import kitti_errors, rpe_errors
    from dap.timing import shift_of_seconds

    cols = ("t_rel", "r_rel", "rpe1_t", "rpe1_r", "rpe10_t", "rpe10_r")
    print("| row | delay (s) | seq | t_rel % | r_rel deg/100m | RPE(1) m | RPE(1) deg | RPE(10) m | RPE(10) deg |")
    print("|---|---|---|---|---|---|---|---|---|")
    for delay_s in args.imu_delay:
        delay = shift_of_seconds(delay_s)
        for name, true_offset in (("eskf", False), ("eskf_true_offset", True)):
            rows = {}
            for seq in sequences:
                poses = eskf_poses(seq, delay, true_offset=true_offset)
                if poses is None:
                    continue
                err = kitti_errors(seq.poses, poses, extras=False)
                rows[seq.name] = {"t_rel": float(err["t_rel"]), "r_rel": float(err["r_rel"]),
                                  **rpe_errors(seq.poses, poses)}
            if rows:
                rows["mean"] = {k: float(np.nanmean([r[k] for r in rows.values()])) for k in cols}
            for seq_name, r in rows.items():
                print(f"| {name} | {delay_s:g} | {seq_name} | " + " | ".join(
                    f"{r[k]:.3f}" if k != "rpe1_t" else f"{r[k]:.4f}" for k in cols) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
