"""Pose maths shared by data, losses, evaluation and export (docs/DESIGN.md sections 2, 3, 5).

Conventions
- Euler angles: R = Rz(rz) @ Ry(ry) @ Rx(rx); inverse rx = atan2(R21, R22),
  ry = atan2(-R20, sqrt(R00^2 + R10^2)), rz = atan2(R10, R00).
- Poses are 4x4 homogeneous matrices; T_world_k maps camera-k coordinates to the world
  (KITTI: camera 0 of frame 0). The relative pose of pair k is inv(T_world_k) @ T_world_(k+1).
- IMU body frame: x forward, y left, z up. Camera frame: x right, y down, z forward.
  The camera-from-IMU rotation is x_cam = -y_imu, y_cam = -z_imu, z_cam = x_imu
  (KITTI's extrinsic up to small angles), with no lever arm: the two frames share an origin.
- GNSS: KITTI devkit Mercator projection with scale = cos(lat0) and er = 6378137 m.

Every function accepts numpy arrays; the Euler functions also accept torch tensors (so the
losses can reuse them under autograd).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

EARTH_RADIUS_M = 6378137.0

# p_cam = R_CAM_IMU @ p_imu
R_CAM_IMU = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _backend(x: Any):
    """numpy for arrays and scalars, torch for tensors."""
    if isinstance(x, np.ndarray) or np.isscalar(x):
        return np
    import torch

    if isinstance(x, torch.Tensor):
        return torch
    raise TypeError(f"expected numpy array or torch tensor, got {type(x).__name__}")


def euler_to_matrix(euler: Any) -> Any:
    """(..., 3) angles (rx, ry, rz) in radians -> (..., 3, 3) rotation Rz @ Ry @ Rx."""
    xp = _backend(euler)
    rx, ry, rz = euler[..., 0], euler[..., 1], euler[..., 2]
    cx, sx = xp.cos(rx), xp.sin(rx)
    cy, sy = xp.cos(ry), xp.sin(ry)
    cz, sz = xp.cos(rz), xp.sin(rz)
    rows = [
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ]
    return xp.stack([xp.stack(r, -1) for r in rows], -2)


def matrix_to_euler(rot: Any) -> Any:
    """(..., 3, 3) rotation -> (..., 3) angles (rx, ry, rz), the inverse of euler_to_matrix."""
    xp = _backend(rot)
    atan2 = np.arctan2 if xp is np else xp.atan2
    rx = atan2(rot[..., 2, 1], rot[..., 2, 2])
    ry = atan2(-rot[..., 2, 0], xp.sqrt(rot[..., 0, 0] ** 2 + rot[..., 1, 0] ** 2))
    rz = atan2(rot[..., 1, 0], rot[..., 0, 0])
    return xp.stack([rx, ry, rz], -1)


def make_pose(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4) homogeneous pose."""
    shape = rot.shape[:-2]
    pose = np.zeros(shape + (4, 4), dtype=np.float64)
    pose[..., :3, :3] = rot
    pose[..., :3, 3] = trans
    pose[..., 3, 3] = 1.0
    return pose


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of rigid (..., 4, 4) poses, without a general matrix inverse."""
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    trans = -np.einsum("...ij,...j->...i", rot_t, pose[..., :3, 3])
    return make_pose(rot_t, trans)


def relative_poses(poses_world: np.ndarray) -> np.ndarray:
    """(F, 4, 4) absolute poses -> (F-1, 4, 4) relative poses inv(T_k) @ T_(k+1)."""
    return invert_pose(poses_world[:-1]) @ poses_world[1:]


def compose_poses(relative: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """(N, 4, 4) relative poses -> (N+1, 4, 4) absolute poses starting at `start` (identity)."""
    out = np.empty((relative.shape[0] + 1, 4, 4), dtype=np.float64)
    out[0] = np.eye(4) if start is None else start
    for k in range(relative.shape[0]):
        out[k + 1] = out[k] @ relative[k]
    return out


def euler_trans_to_pose(euler: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(..., 3) Euler angles and (..., 3) translations -> (..., 4, 4) poses."""
    return make_pose(euler_to_matrix(np.asarray(euler, dtype=np.float64)), np.asarray(trans, dtype=np.float64))


def poses_from_kitti_rows(rows: np.ndarray) -> np.ndarray:
    """(F, 12) row-major 3x4 matrices (KITTI poses file) -> (F, 4, 4)."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    out = np.zeros((rows.shape[0], 4, 4))
    out[:, :3, :] = rows
    out[:, 3, 3] = 1.0
    return out


def poses_to_kitti_rows(poses: np.ndarray) -> np.ndarray:
    """(F, 4, 4) -> (F, 12) rows for a KITTI poses file."""
    return np.asarray(poses)[:, :3, :].reshape(-1, 12)


def rotation_angle(rot: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of (..., 3, 3) matrices, as the KITTI devkit computes it."""
    trace = np.trace(rot, axis1=-2, axis2=-1)
    return np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0))


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 4) unit quaternion (qx, qy, qz, qw), qw >= 0 (TUM order)."""
    from scipy.spatial.transform import Rotation

    flat = np.asarray(rot, dtype=np.float64).reshape(-1, 3, 3)
    quat = Rotation.from_matrix(flat).as_quat()
    quat[quat[:, 3] < 0] *= -1.0
    return quat.reshape(np.shape(rot)[:-2] + (4,))


def mercator_scale(lat0_deg: float) -> float:
    """KITTI devkit: scale = cos(lat0)."""
    return math.cos(math.radians(lat0_deg))


def latlon_to_mercator(lat_deg: np.ndarray, lon_deg: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """KITTI devkit latlonToMercator: degrees -> metres (east, north)."""
    mx = scale * np.radians(lon_deg) * EARTH_RADIUS_M
    my = scale * EARTH_RADIUS_M * np.log(np.tan(np.radians(90.0 + lat_deg) / 2.0))
    return mx, my


def mercator_to_latlon(mx: np.ndarray, my: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of latlon_to_mercator: metres -> degrees (lat, lon)."""
    lon = np.degrees(mx / (scale * EARTH_RADIUS_M))
    lat = 2.0 * np.degrees(np.arctan(np.exp(my / (scale * EARTH_RADIUS_M)))) - 90.0
    return lat, lon


def gnss_to_enu(lat_lon_alt: np.ndarray) -> np.ndarray:
    """(F, 3) lat lon alt fixes -> (F, 3) metres east, north, up relative to the first fix."""
    lla = np.asarray(lat_lon_alt, dtype=np.float64)
    scale = mercator_scale(float(lla[0, 0]))
    mx, my = latlon_to_mercator(lla[:, 0], lla[:, 1], scale)
    enu = np.stack([mx, my, lla[:, 2]], -1)
    return enu - enu[0]


# --------------------------------------------------------------------------------------
# Gyro integration (the learning-free rotation of a pair; the model's rotation prior)
# --------------------------------------------------------------------------------------

SMALL_ANGLE = 1e-6  # below this |phi| (rad) exp() uses its Taylor series (no 0/0)


def so3_exp(phi: Any) -> Any:
    """(..., 3) rotation vectors -> (..., 3, 3) matrices (Rodrigues), numpy or torch."""
    xp = _backend(phi)
    theta2 = (phi * phi).sum(-1)
    theta = xp.sqrt(theta2)
    small = theta < SMALL_ANGLE
    safe = xp.where(small, xp.ones_like(theta), theta)
    a = xp.where(small, 1.0 - theta2 / 6.0, xp.sin(safe) / safe)
    b = xp.where(small, 0.5 - theta2 / 24.0, (1.0 - xp.cos(safe)) / (safe * safe))
    zero = xp.zeros_like(phi[..., 0])
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    k = xp.stack([xp.stack([zero, -z, y], -1), xp.stack([z, zero, -x], -1), xp.stack([-y, x, zero], -1)], -2)
    eye = xp.eye(3, dtype=phi.dtype) if xp is np else xp.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(rot: Any) -> Any:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors (angles below pi)."""
    xp = _backend(rot)
    trace = rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2]
    cos = xp.clip(0.5 * (trace - 1.0), -1.0, 1.0) if xp is np else xp.clamp(0.5 * (trace - 1.0), -1.0, 1.0)
    theta = xp.arccos(cos) if xp is np else xp.acos(cos)
    vee = xp.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]], -1)
    small = theta < SMALL_ANGLE
    sin = xp.sin(theta)
    scale = xp.where(small, 0.5 + theta * theta / 12.0, theta / (2.0 * xp.where(small, xp.ones_like(sin), sin)))
    return scale[..., None] * vee


def integrate_gyro(imu: Any, pair_dt: Any, rot_cam_imu: Any = None) -> Any:
    """Relative camera rotation of each IMU window by integrating its gyro.

    imu (..., L, 6) samples (ax ay az wx wy wz) on the frame grid: L - 1 intervals span one
    frame interval `pair_dt` (...,) seconds, so each interval lasts pair_dt / (L - 1). KITTI's
    camera clock runs at ~10.36 Hz, so assuming 10 ms per sample underestimates every
    rotation by ~3.6 %. Midpoint rule per interval, R = exp(phi_1) ... exp(phi_{L-1}) in the
    IMU frame, returned in the camera frame: R_cam = C R C^T with C = rot_cam_imu
    (default R_CAM_IMU). Computed in float64 (the Rust runtime does the same).
    Returns (..., 3, 3) float64.
    """
    xp = _backend(imu)
    if xp is np:
        imu = np.asarray(imu, dtype=np.float64)
        dt = np.asarray(pair_dt, dtype=np.float64)
        c = np.asarray(R_CAM_IMU if rot_cam_imu is None else rot_cam_imu, dtype=np.float64)
    else:
        imu = imu.to(xp.float64)
        dt = xp.as_tensor(pair_dt, dtype=xp.float64, device=imu.device)
        c = xp.as_tensor(R_CAM_IMU if rot_cam_imu is None else rot_cam_imu, dtype=xp.float64, device=imu.device)
    intervals = imu.shape[-2] - 1
    omega = 0.5 * (imu[..., :-1, 3:6] + imu[..., 1:, 3:6])  # (..., L-1, 3) midpoint rates
    steps = so3_exp(omega * (dt / intervals)[..., None, None])  # (..., L-1, 3, 3)
    rot = steps[..., 0, :, :]
    for i in range(1, intervals):
        rot = rot @ steps[..., i, :, :]
    return c @ rot @ xp.swapaxes(c, -1, -2) if xp is np else c @ rot @ c.transpose(-1, -2)


# --------------------------------------------------------------------------------------
# GNSS steps in the camera frame (the model's "gnss_step" translation prior)
# --------------------------------------------------------------------------------------

# World (camera 0: x right, y down, z forward) -> ENU before the heading: east = x,
# north = z, up = -y (camera 0 level and looking north).
WORLD_TO_ENU_LEVEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


# Pairs with a fix whose mean camera-frame step a GNSS outage holds (GnssFrame; 3 s at 10 Hz).
GNSS_HOLD_PAIRS = 30


class GnssFrame:
    """Causal camera-frame GNSS steps of a stream (the Rust twin: model/gnss_frame.rs).

    A GNSS step d_k (ENU, frame k -> k+1) in camera k's frame is c_k = R_k^T A^T d_k, with
    R_k the world-from-camera-k orientation composed from the pairs' rotations since the
    stream's start (world = camera 0, taken as level) and A = Rz(psi) WORLD_TO_ENU_LEVEL the
    world-to-ENU rotation. The one unknown, the heading psi, is fitted causally: the
    least-squares angle that turns the camera's forward axes onto the GNSS steps so far
    (running sums of the horizontal cross and dot products, each forward axis weighted by
    its step's length: a vehicle moves along its heading). A pair without a fix holds the
    mean camera-frame step of the last GNSS_HOLD_PAIRS pairs with a fix (zero before the
    first fix): a vehicle keeps its speed along its own axes, and the mean of 30 steps is
    their end points' difference over 30, so the held step carries 1/30 of one fix's noise
    where the last step alone carries sqrt(2) of it (an urban 10-40 s outage held on one
    step of 1 m fixes ran away by hundreds of metres). The world positions these steps
    compose to follow the GNSS track whatever the orientation drift, as the learning-free
    gyro + GNSS baseline's do (which fits psi on the whole trajectory instead).
    """

    def __init__(self, start_rotation: np.ndarray | None = None, hold_pairs: int | None = None) -> None:
        self.rotation = np.eye(3) if start_rotation is None else np.array(start_rotation, dtype=np.float64)
        self.cross = 0.0
        self.dot = 0.0
        self.last = np.zeros(3)
        self.hold_pairs = GNSS_HOLD_PAIRS if hold_pairs is None else int(hold_pairs)
        self.recent: deque[np.ndarray] = deque(maxlen=self.hold_pairs)

    def step(self, relative_rotation: np.ndarray, enu_step: np.ndarray, valid: bool) -> np.ndarray:
        """Pair k: its rotation (camera k -> k+1) and ENU step -> its camera-frame step (3,)."""
        if valid:
            d = np.asarray(enu_step, dtype=np.float64)
            forward = WORLD_TO_ENU_LEVEL @ self.rotation[:, 2] * math.sqrt(float(d @ d))
            self.cross += forward[0] * d[1] - forward[1] * d[0]
            self.dot += forward[0] * d[0] + forward[1] * d[1]
            psi = math.atan2(self.cross, self.dot)
            c, s = math.cos(psi), math.sin(psi)
            enu_from_world = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ WORLD_TO_ENU_LEVEL
            step = self.rotation.T @ (enu_from_world.T @ d)
            self.recent.append(step)
            total = np.zeros(3)
            for v in self.recent:  # oldest first, as the Rust twin sums
                total = total + v
            self.last = total / len(self.recent)
            out = step
        else:
            out = self.last.copy()
        self.rotation = self.rotation @ np.asarray(relative_rotation, dtype=np.float64)
        return out


def gnss_camera_steps(relative_rotations: np.ndarray, enu_steps: np.ndarray, valid: np.ndarray,
                      start_rotation: np.ndarray | None = None) -> np.ndarray:
    """(P, 3, 3) pair rotations, (P, 3) ENU steps, (P,) validity -> (P, 3) float64 camera-frame
    steps of a stream started at `start_rotation` (GnssFrame)."""
    frame = GnssFrame(start_rotation)
    return np.stack([frame.step(r, d, bool(v)) for r, d, v in zip(relative_rotations, enu_steps, valid)]) \
        if len(valid) else np.zeros((0, 3))
