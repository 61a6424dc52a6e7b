"""Learning-free fusion of the sensors the model is fed: what a learned model must beat.

Both baselines see exactly what the model sees under an injected IMU delay: the IMU as
stamped (the shift-0 candidate of every pair, i.e. the samples whose stamps fall in the
pair's frame interval, edge-clamped like the windows), the frame times and the GNSS fixes.

- `gyro`: rotation of every pair by integrating the stamped gyro over the pair's frame
  interval (dap.geometry.integrate_gyro: midpoint rule, interval = pair_dt / 10, fixed
  camera-from-IMU rotation R_CAM_IMU); the translation is the ground truth, so the
  t_rel of this row is not an estimate (it isolates the rotation): labelled as such.
- `gyro_gnss`: the same rotation, and the translation from consecutive GNSS fixes: the
  ENU step d_k is rotated into camera k with the gyro-integrated orientation (started at
  the ground-truth pose of frame 0, as the evaluator starts every trajectory) and a
  world-from-ENU rotation. That rotation is not known to a user: camera 0 is taken as
  level (ENU up = -y of the world) and the one unknown, the heading, is fitted by least
  squares so that the GNSS steps point along the camera's forward axis (a vehicle moves
  along its heading). Pairs without a fix hold the last camera-frame step (zero before
  the first fix).
- `eskf`: the causal loosely coupled GNSS/INS error-state Kalman filter of dap.eskf (15
  states, IMU propagation at 100 Hz, GNSS position fixes, the non-holonomic constraint;
  start state and frame alignment from the ground truth, noise tuned on the training
  sequences) on the IMU as streamed, with no offset estimation.
- `eskf_stream`: the same filter as a stream runs it with nothing but the stream
  (dap.ins.EskfFrame: no ground truth but the start pose, its own start after 30 pairs and
  50 m, heading fitted from the fixes, tilt from camera 0 taken as level), the gyro
  rotation above and the filter's camera-frame steps, on the IMU as streamed: the shipped
  model's motion prior without the DTA and without the network.
- `eskf_true_offset` (labelled): the same filter given the IMU's true offset (the injected
  delay plus the data set's own lag, measured on the ground truth): not something a
  user has; it shows what the timing costs the filter.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dap import eskf, geometry
from dap.data.imu_lag import measure_imu_lag  # noqa: F401 - re-exported: train, evaluate, tests
from dap.data.kitti import KittiSequence, gnss_enu
from dap.data.windows import pair_candidate_imu
from dap.ins import eskf_camera_steps

WORLD_TO_ENU_LEVEL = geometry.WORLD_TO_ENU_LEVEL


def stamped_imu_windows(seq: KittiSequence, cfg: dict[str, Any], delay: int) -> np.ndarray:
    """(F-1, L, 6) the IMU samples stamped in each frame interval under `delay` samples."""
    if seq.imu is None:
        raise ValueError(f"sequence {seq.name} has no IMU data; the gyro baseline needs it")
    imu, _ = pair_candidate_imu(seq.imu, seq.num_frames - 1, np.array([0]), cfg["imu_per_frame"], delay)
    return imu[:, 0].astype(np.float64)


def gyro_rotations(seq: KittiSequence, cfg: dict[str, Any], delay: int) -> np.ndarray:
    """(F-1, 3, 3) relative camera rotations from the stamped gyro."""
    rot_cam_imu = getattr(seq, "cam_imu_rotation", None)
    return geometry.integrate_gyro(stamped_imu_windows(seq, cfg, delay), np.diff(seq.times), rot_cam_imu)


def fit_enu_heading(orient: np.ndarray, steps: np.ndarray, valid: np.ndarray) -> float:
    """Heading psi (rad) of the world-from-ENU rotation that best lines the GNSS steps up
    with the camera's forward axis (horizontal components, weighted by step length)."""
    forward = (orient @ np.array([0.0, 0.0, 1.0])) @ WORLD_TO_ENU_LEVEL.T  # (K, 3) in level ENU
    forward = forward * np.linalg.norm(steps, axis=1, keepdims=True)
    f, d = forward[valid], steps[valid]
    cross = np.sum(f[:, 0] * d[:, 1] - f[:, 1] * d[:, 0])
    dot = np.sum(f[:, 0] * d[:, 0] + f[:, 1] * d[:, 1])
    return float(np.arctan2(cross, dot))


def gyro_gnss_translations(seq: KittiSequence, rotations: np.ndarray) -> np.ndarray | None:
    """(F-1, 3) camera-frame steps from the GNSS fixes (None without a GNSS file)."""
    enu = gnss_enu(seq)
    if enu is None:
        return None
    steps = enu[1:] - enu[:-1]
    valid = np.isfinite(steps).all(axis=1)
    steps = np.where(valid[:, None], steps, 0.0)
    orient = np.empty((len(rotations) + 1, 3, 3))
    orient[0] = seq.poses[0, :3, :3]
    for k, rot in enumerate(rotations):
        orient[k + 1] = orient[k] @ rot
    if not valid.any():
        return np.zeros((len(rotations), 3))
    psi = fit_enu_heading(orient[:-1], steps, valid)
    c, s = np.cos(psi), np.sin(psi)
    enu_from_world = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ WORLD_TO_ENU_LEVEL
    world_steps = steps @ enu_from_world  # rows: enu_from_world^T d
    trans = np.einsum("kji,kj->ki", orient[:-1], world_steps)  # orient_k^T (world step)
    last = np.zeros(3)
    for k in range(len(trans)):
        if valid[k]:
            last = trans[k]
        else:
            trans[k] = last
    return trans


def baseline_relative_poses(seq: KittiSequence, cfg: dict[str, Any], delay: int) -> dict[str, np.ndarray]:
    """{'gyro': (F-1, 4, 4)} and, when the sequence has GNSS, 'gyro_gnss', 'eskf',
    'eskf_stream' and 'eskf_true_offset' (F-1, 4, 4) relative poses (the ESKF's per-frame camera poses made
    relative: the evaluator composes them again from the ground-truth start)."""
    rel_gt = geometry.relative_poses(seq.poses)
    rot = gyro_rotations(seq, cfg, delay)
    out = {"gyro": geometry.make_pose(rot, rel_gt[:, :3, 3])}
    trans = gyro_gnss_translations(seq, rot)
    if trans is not None:
        out["gyro_gnss"] = geometry.make_pose(rot, trans)
        for name, true_offset in (("eskf", False), ("eskf_true_offset", True)):
            poses = eskf.eskf_poses(seq, delay, true_offset=true_offset, imu_per_frame=cfg["imu_per_frame"],
                                    lag=measure_imu_lag(seq) if true_offset else None)
            out[name] = geometry.relative_poses(poses)
        out["eskf_stream"] = geometry.make_pose(rot, eskf_stream_translations(seq, rot, stamped_imu_windows(seq, cfg, delay)))
    return out


def eskf_stream_translations(seq: KittiSequence, rotations: np.ndarray, imu: np.ndarray) -> np.ndarray:
    """(F-1, 3) camera-frame steps of dap.ins.EskfFrame started at the ground-truth pose of
    frame 0 with the pairs' rotations (F-1, 3, 3) and IMU windows (F-1, L, 6)."""
    enu = gnss_enu(seq)
    steps = enu[1:] - enu[:-1]
    return eskf_camera_steps(rotations, steps, np.isfinite(steps).all(axis=1), imu, np.diff(seq.times), enu,
                             seq.gnss_sigma * seq.gnss_sigma, seq.poses[0, :3, :3])[0]


BASELINE_LABELS = {
    "gyro": "gyro integration (rotation only; translation = ground truth)",
    "gyro_gnss": "gyro + GNSS steps (learning-free fusion)",
    "eskf": "GNSS/INS ESKF, IMU as streamed (learning-free; start state from ground truth)",
    "eskf_stream": "GNSS/INS ESKF from the stream alone (no ground truth but the start pose), IMU as streamed",
    "eskf_true_offset": "GNSS/INS ESKF given the true IMU offset (labelled: delay + lag known)",
}


