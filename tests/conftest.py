"""Shared test fixtures: a small fabricated KITTI-layout data set.

`make_kitti_sequence(tmp_path, ...)` writes one sequence (PNG images, times, poses from a
smooth trajectory, an IMU .mat consistent with that trajectory, optional GNSS) under
`tmp_path / "kitti"` and returns that root; call it again with another name to add
sequences to the same root. Tests import it with `from conftest import make_kitti_sequence`
or use the `kitti_factory` / `kitti_root` fixtures.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.io import savemat
from scipy.spatial.transform import Rotation

from dap import geometry

FRAME_DT = 0.1  # s, 10 Hz camera
IMU_PER_FRAME = 10  # 100 Hz IMU
GRAVITY = 9.81
GNSS_ORIGIN = (49.011, 8.416, 112.0)  # lat, lon (degrees), alt (m): Karlsruhe
# The real KITTI ground truth + IMU, when present (tests that need it skip and say so).
SHARED_KITTI = Path(os.environ.get("DAP_KITTI_ROOT", Path(__file__).resolve().parents[1].parent / "shared" / "kitti"))
DAP_POSE_BIN = Path(__file__).resolve().parents[1] / "target" / "release" / "dap-pose"


@pytest.fixture(scope="session")
def dap_pose_binary() -> Path:
    """target/release/dap-pose, built now (a missing cargo fails under CI, skips elsewhere
    when no binary was built before)."""
    cargo = shutil.which("cargo")
    if cargo is None:
        if os.environ.get("CI") == "true":
            pytest.fail("cargo not found")
        if not DAP_POSE_BIN.exists():
            pytest.skip("no cargo and no built dap-pose")
        return DAP_POSE_BIN
    subprocess.run([cargo, "build", "--release", "-p", "dap-pose", "--quiet"], cwd=DAP_POSE_BIN.parents[2], check=True)
    return DAP_POSE_BIN


def _trajectory(t: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vehicle in an IMU world frame (x east, y north, z up; body x forward, y left, z up).

    Returns positions (T, 3), accelerations (T, 3) and body-to-world rotations (T, 3, 3).
    A gentle S-curve at ~8 m/s with a little heave, pitch and roll, analytic so the IMU
    can be derived exactly.
    """
    rng = np.random.default_rng(seed)
    speed = 8.0 + rng.uniform(-1.0, 1.0)
    amp, omega = 3.0 + rng.uniform(0, 1), 0.4 + rng.uniform(0, 0.1)
    heave, omega_z = 0.2, 0.7
    pos = np.stack([speed * t, amp * (1 - np.cos(omega * t)), heave * np.sin(omega_z * t)], -1)
    vel = np.stack(
        [np.full_like(t, speed), amp * omega * np.sin(omega * t), heave * omega_z * np.cos(omega_z * t)], -1
    )
    acc = np.stack(
        [np.zeros_like(t), amp * omega**2 * np.cos(omega * t), -heave * omega_z**2 * np.sin(omega_z * t)], -1
    )
    yaw = np.arctan2(vel[:, 1], vel[:, 0])
    pitch = 0.02 * np.sin(0.9 * t)
    roll = 0.015 * np.sin(1.3 * t + 0.5)
    rot = geometry.euler_to_matrix(np.stack([roll, pitch, yaw], -1))
    return pos, acc, rot


def _body_rates(t: np.ndarray, seed: int, h: float = 1e-5) -> np.ndarray:
    """Angular velocity in the body frame by a central difference of the rotation."""
    _, _, r_minus = _trajectory(t - h, seed)
    _, _, r_plus = _trajectory(t + h, seed)
    delta = np.swapaxes(r_minus, -1, -2) @ r_plus  # R(t-h)^T R(t+h), body frame
    return Rotation.from_matrix(delta).as_rotvec() / (2 * h)


def make_kitti_sequence(
    tmp_path: Path,
    name: str = "00",
    frames: int = 40,
    height: int = 32,
    width: int = 64,
    with_gnss: bool = True,
    seed: int = 0,
    *,
    gnss_outages: Sequence[int] = (),
    with_images: bool = True,
    with_imu: bool = True,
) -> Path:
    """Write a valid KITTI-layout sequence `name` under tmp_path/"kitti"; return that root.

    Images are random RGB PNGs (height x width); poses are camera-0-of-frame-0 poses of a
    smooth trajectory; the IMU (specific force incl. gravity, body rates) is consistent
    with it; GNSS fixes (exact, no noise) are `nan nan nan` at the frames in gnss_outages.
    """
    root = Path(tmp_path) / "kitti"
    seq_dir = root / "sequences" / name
    seq_dir.mkdir(parents=True, exist_ok=True)
    for sub in ("poses", "imus", "gnss"):
        (root / sub).mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)

    # times: ~10 Hz with a little jitter, strictly increasing, starting at 0
    times = np.arange(frames) * FRAME_DT + rng.uniform(-0.002, 0.002, frames)
    times[0] = 0.0
    np.savetxt(seq_dir / "times.txt", times, fmt="%.6e")

    # poses: camera-from-IMU extrinsic, world = camera 0 at frame 0
    t_frames = np.arange(frames) * FRAME_DT
    pos, _, rot = _trajectory(t_frames, seed)
    world_cam = geometry.make_pose(rot @ geometry.R_CAM_IMU.T, pos)
    poses = geometry.invert_pose(world_cam[0]) @ world_cam
    np.savetxt(root / "poses" / f"{name}.txt", geometry.poses_to_kitti_rows(poses), fmt="%.9e")

    if with_imu:
        t_imu = np.arange((frames - 1) * IMU_PER_FRAME + 1) * (FRAME_DT / IMU_PER_FRAME)
        _, acc, rot_imu = _trajectory(t_imu, seed)
        specific = acc - np.array([0.0, 0.0, -GRAVITY])  # accelerometer measures a - g
        accel_body = np.einsum("tji,tj->ti", rot_imu, specific)
        imu = np.concatenate([accel_body, _body_rates(t_imu, seed)], -1)
        savemat(root / "imus" / f"{name}.mat", {"imu_data_interp": imu})

    if with_gnss:
        scale = geometry.mercator_scale(GNSS_ORIGIN[0])
        mx0, my0 = geometry.latlon_to_mercator(np.array(GNSS_ORIGIN[0]), np.array(GNSS_ORIGIN[1]), scale)
        lat, lon = geometry.mercator_to_latlon(mx0 + pos[:, 0], my0 + pos[:, 1], scale)
        lla = np.stack([lat, lon, GNSS_ORIGIN[2] + pos[:, 2]], -1)
        lla[list(gnss_outages)] = np.nan
        with open(root / "gnss" / f"{name}.txt", "w") as fh:
            for row in lla:
                fh.write("nan nan nan\n" if np.isnan(row).any() else "%.10f %.10f %.4f\n" % tuple(row))

    if with_images:
        img_dir = seq_dir / "image_2"
        img_dir.mkdir(exist_ok=True)
        for i in range(frames):
            image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
            cv2.imwrite(str(img_dir / f"{i:06d}.png"), image)
    return root


@pytest.fixture
def kitti_factory(tmp_path: Path) -> Callable[..., Path]:
    """make_kitti_sequence bound to this test's tmp_path: factory(name="00", frames=..., ...)."""

    def factory(name: str = "00", frames: int = 40, height: int = 32, width: int = 64,
                with_gnss: bool = True, seed: int = 0, **kwargs) -> Path:
        return make_kitti_sequence(tmp_path, name, frames, height, width, with_gnss, seed, **kwargs)

    return factory


@pytest.fixture
def kitti_root(kitti_factory) -> Path:
    """A data root holding one fabricated sequence "00" (40 frames, 32x64, GNSS)."""
    return kitti_factory()


@pytest.fixture(autouse=True)
def _one_thread():
    """Every test on one torch thread (deterministic, and polite on a shared machine)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of a dependency graph (node -> the nodes it uses) as [a, b, ..., a], or None
    (test_imports.py: Python modules; test_rust_layers.py: Rust files)."""
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None
