"""The camera renderer: intrinsics, geometry (depth, rigid-scene optical flow), culling,
antialiasing and determinism."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from dap import geometry
from dap.data.render import CameraIntrinsics, Renderer, WorldConfig, build_world
from dap.data.trajectory import camera_poses_world, vehicle_trajectory
from conftest import SHARED_KITTI

REPO = Path(__file__).resolve().parents[1]
FIXED_LIGHT = (1.0, 0.5)  # exposure gain, sun strength: constant brightness for flow


@pytest.fixture(scope="module")
def scene():
    """A procedural drive and the world built along it."""
    traj = vehicle_trajectory(300, 0.1, np.random.default_rng(5))
    poses = camera_poses_world(traj, np.arange(300) * 0.1)
    return poses, build_world(poses, 5)


def straight_poses(frames: int, step: float = 1.0) -> np.ndarray:
    """Level camera driving straight ahead (+z of camera 0)."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = step * np.arange(frames)
    return poses


def test_intrinsics_are_kitti_scaled():
    full = CameraIntrinsics.kitti_scaled(1241, 376)
    np.testing.assert_allclose([full.fx, full.fy, full.cx, full.cy], [718.856, 718.856, 607.1928, 185.2157], atol=1e-9)
    small = CameraIntrinsics.kitti_scaled(512, 256)
    assert small.fx == pytest.approx(718.856 * 512 / 1241) and small.fy == pytest.approx(718.856 * 256 / 376)
    assert small.cx == pytest.approx((607.1928 + 0.5) * 512 / 1241 - 0.5)
    ss = small.scaled(2)
    assert (ss.width, ss.height) == (1024, 512) and ss.fx == pytest.approx(2 * small.fx)


def test_ground_depth_matches_the_camera_height():
    """On a flat, empty road the depth of image row v is fy * h / (v - cy)."""
    poses = straight_poses(40)
    world = build_world(poses, 0, WorldConfig(objects=False))
    intr = CameraIntrinsics.kitti_scaled(256, 128)
    out = Renderer(world, intr, supersample=1).render(poses[0], 0, noise=False)
    rows = np.arange(80, 128)
    expected = intr.fy * 1.65 / (rows - intr.cy)
    np.testing.assert_allclose(out.depth[rows, 128], expected, rtol=1e-4)
    assert np.isinf(out.depth[:40]).all(), "the upper rows are sky"


def _predicted_flow(depth: np.ndarray, rel: np.ndarray, intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Flow of frame a's pixels into frame b from depth and rel = inv(T_b) @ T_a; rays
    without depth (sky) move by the rotation only."""
    h, w = depth.shape
    k = intr.matrix()
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.linalg.inv(k) @ np.stack([uu.ravel(), vv.ravel(), np.ones(h * w)])
    z = depth.ravel()
    finite = np.isfinite(z)
    pts = np.where(finite, rays * np.where(finite, z, 0.0), 0.0)
    moved = np.where(finite, rel[:3, :3] @ pts + rel[:3, 3:], rel[:3, :3] @ rays)
    with np.errstate(divide="ignore", invalid="ignore"):
        u2 = k[0, 0] * moved[0] / moved[2] + k[0, 2]
        v2 = k[1, 1] * moved[1] / moved[2] + k[1, 2]
    flow = np.stack([u2 - uu.ravel(), v2 - vv.ravel()], -1).reshape(h, w, 2)
    inside = (moved[2] > 0.1) & (u2 > 2) & (u2 < w - 3) & (v2 > 2) & (v2 < h - 3)
    return flow, inside.reshape(h, w)


def _flow_agreement(poses, world, k: int, size=(128, 256)) -> dict[str, float]:
    intr = CameraIntrinsics.kitti_scaled(size[1], size[0])
    renderer = Renderer(world, intr, supersample=2)
    a = renderer.render(poses[k], k, noise=False, lighting=FIXED_LIGHT)
    b = renderer.render(poses[k + 1], k + 1, noise=False, lighting=FIXED_LIGHT)
    pred, inside = _predicted_flow(a.depth, geometry.invert_pose(poses[k + 1]) @ poses[k], intr)
    g1 = cv2.cvtColor(a.image, cv2.COLOR_RGB2GRAY)
    g2 = cv2.cvtColor(b.image, cv2.COLOR_RGB2GRAY)
    farneback = cv2.calcOpticalFlowFarneback(g1, g2, None, 0.5, 4, 15, 5, 5, 1.1, 0)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(g1, g2, None)
    # Textured pixels away from depth discontinuities (where occlusions make flow undefined).
    grad = np.hypot(cv2.Sobel(g1, cv2.CV_32F, 1, 0), cv2.Sobel(g1, cv2.CV_32F, 0, 1))
    logd = np.log(np.where(np.isfinite(a.depth), a.depth, 1e4)).astype(np.float32)
    edges = (np.abs(cv2.Sobel(logd, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(logd, cv2.CV_32F, 0, 1))) > 0.2
    edges = cv2.dilate(edges.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    mask = (grad > 20) & ~edges & inside & np.isfinite(pred).all(-1)
    mask[:4] = mask[-4:] = False
    mask[:, :4] = mask[:, -4:] = False
    out = {"pixels": float(mask.sum()), "flow_median": float(np.median(np.linalg.norm(pred[mask], axis=-1)))}
    for name, flow in (("farneback", farneback), ("dis", dis)):
        epe = np.linalg.norm(flow - pred, axis=-1)[mask]
        out[f"{name}_median_epe"] = float(np.median(epe))
        out[f"{name}_within_1px"] = float((epe < 1.0).mean())
    return out


@pytest.mark.parametrize("k", [60, 200])
def test_rendered_motion_matches_the_pose_and_depth(scene, k):
    """Dense optical flow between consecutive frames agrees with the flow predicted from the
    known relative pose and the rendered depth: the scene is rigid and textures stick to it."""
    poses, world = scene
    step = np.linalg.norm(poses[k + 1, :3, 3] - poses[k, :3, 3])
    assert step > 0.5, "pick frames where the camera moves"
    stats = _flow_agreement(poses, world, k)
    print(f"frame {k}: step {step:.2f} m, {stats}")
    assert stats["pixels"] > 2000 and stats["flow_median"] > 2.0
    assert stats["farneback_median_epe"] < 0.6
    assert stats["dis_median_epe"] < 0.6
    assert stats["farneback_within_1px"] > 0.6


def test_warping_by_the_predicted_flow_reproduces_the_frame(scene):
    """Photometric check without a flow estimator: frame k+1 sampled at x + flow(x) looks
    like frame k, and best so at the true scale of the motion (not 10 % more or less)."""
    poses, world = scene
    k = 200
    intr = CameraIntrinsics.kitti_scaled(256, 128)
    renderer = Renderer(world, intr, supersample=2)
    a = renderer.render(poses[k], k, noise=False, lighting=FIXED_LIGHT)
    b = renderer.render(poses[k + 1], k + 1, noise=False, lighting=FIXED_LIGHT)
    pred, inside = _predicted_flow(a.depth, geometry.invert_pose(poses[k + 1]) @ poses[k], intr)
    uu, vv = np.meshgrid(np.arange(256), np.arange(128))
    mask = inside & np.isfinite(pred).all(-1)

    def error(scale: float) -> float:
        mx = (uu + scale * pred[..., 0]).astype(np.float32)
        my = (vv + scale * pred[..., 1]).astype(np.float32)
        warped = cv2.remap(b.image.astype(np.float32), mx, my, cv2.INTER_LINEAR)
        return float(np.abs(warped - a.image)[mask].mean())

    still = float(np.abs(b.image.astype(np.float32) - a.image)[mask].mean())
    e = {s: error(s) for s in (0.9, 1.0, 1.1)}
    assert e[1.0] < 0.8 * e[0.9] and e[1.0] < 0.8 * e[1.1] and e[1.0] < 0.4 * still, (e, still)


def test_box_culling_changes_nothing(scene, monkeypatch):
    """Testing each box only on its projected rectangle gives the same frame as testing it
    on every pixel."""
    poses, world = scene
    intr = CameraIntrinsics.kitti_scaled(96, 48)
    renderer = Renderer(world, intr, supersample=1)
    fast = renderer.render(poses[150], 150)
    full = (0, renderer.ray_intr.height, 0, renderer.ray_intr.width)
    original = Renderer._box_rects

    def everywhere(self, *args):
        rects = original(self, *args)
        assert rects, "the frame should show boxes"
        return [(b, full, 0.0) for b, _, _ in rects]

    monkeypatch.setattr(Renderer, "_box_rects", everywhere)
    slow = renderer.render(poses[150], 150)
    np.testing.assert_array_equal(fast.image, slow.image)
    np.testing.assert_array_equal(fast.depth, slow.depth)


def test_supersampling_reduces_aliasing(scene):
    poses, world = scene
    intr = CameraIntrinsics.kitti_scaled(128, 64)
    frames = {ss: Renderer(world, intr, supersample=ss).render(poses[40], 40, noise=False).image.astype(float) for ss in (1, 2, 4)}
    err1 = np.abs(frames[1] - frames[4]).mean()
    err2 = np.abs(frames[2] - frames[4]).mean()
    assert err2 < 0.75 * err1


def test_rendering_is_deterministic(scene):
    poses, _ = scene
    intr = CameraIntrinsics.kitti_scaled(128, 64)
    a = Renderer(build_world(poses, 11), intr).render(poses[30], 30)
    b = Renderer(build_world(poses, 11), intr).render(poses[30], 30)
    c = Renderer(build_world(poses, 12), intr).render(poses[30], 30)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert not np.array_equal(a.image, c.image)


def test_images_have_content_and_noise(scene):
    poses, world = scene
    renderer = Renderer(world, CameraIntrinsics.kitti_scaled(512, 256))
    noisy = renderer.render(poses[100], 100)
    clean = renderer.render(poses[100], 100, noise=False)
    assert noisy.image.shape == (256, 512, 3) and noisy.image.dtype == np.uint8 and noisy.depth.shape == (256, 512)
    assert noisy.image.std() > 20, "a textured scene, not a flat colour"
    diff = noisy.image.astype(float) - clean.image
    assert 0.5 < diff.std() < 6.0 and abs(diff.mean()) < 0.5
    top = noisy.image[:10].reshape(-1, 3).mean(0)
    assert top[2] > top[0], "the sky is blue-ish"
    # Lighting drifts slowly: frames a second apart differ by a few percent of exposure.
    gains = [renderer.lighting(t)[0] for t in np.arange(0, 60, 0.1)]
    assert 0.7 < min(gains) < max(gains) < 1.3 and np.abs(np.diff(gains)).max() < 0.01


def test_world_along_a_real_kitti_trajectory():
    path = SHARED_KITTI / "poses" / "00.txt"
    if not path.is_file():
        pytest.skip(f"real KITTI ground truth: {SHARED_KITTI} not present")
    poses = geometry.poses_from_kitti_rows(np.loadtxt(path))
    world = build_world(poses, 0)
    assert world.road.nearest.size <= 8e6 and len(world.boxes) > 500
    renderer = Renderer(world, CameraIntrinsics.kitti_scaled(128, 64))
    for k in (0, 2000, 4540):
        out = renderer.render(poses[k], k)
        assert out.image.std() > 10 and np.isfinite(out.depth).mean() > 0.3
