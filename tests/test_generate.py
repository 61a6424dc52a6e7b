"""The sensor generator `python -m dap.data.generate`: trajectories, IMU, GNSS, layout,
determinism and the from-KITTI (semi-real) mode."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from conftest import SHARED_KITTI
from dap import geometry
from dap.data import generate
from dap.data.gnss_sim import GnssConfig, simulate_gnss, world_to_enu_rotation
from dap.data.imu_sim import GRAVITY, NOISE_FREE, ImuNoiseConfig, add_imu_noise, ideal_imu, strapdown
from dap.data.trajectory import (
    TrajectoryConfig,
    camera_poses_world,
    make_route,
    trajectory_from_route,
    vehicle_trajectory,
)

REPO = Path(__file__).resolve().parents[1]
SMALL = {"height": 24, "width": 48, "supersample": 1, "quiet": True}


@pytest.fixture(scope="module")
def drive():
    """A 60 s procedural drive (600 frames) and its noise-free 100 Hz IMU."""
    traj = vehicle_trajectory(601, 0.1, np.random.default_rng(3))
    times = np.arange(6001) * 0.01
    return traj, times, ideal_imu(traj, times)


# --------------------------------------------------------------------------- trajectory


def test_trajectory_is_vehicle_like(drive):
    traj, _, _ = drive
    cfg = TrajectoryConfig()
    assert traj.speed.min() >= 0.0 and traj.speed.max() <= cfg.max_speed + 1e-6
    assert np.abs(traj.accel).max() <= cfg.decel_max + 1e-6
    assert (traj.speed == 0).any(), "the drive should include a stop"
    assert traj.speed.max() > 5.0
    yaw = np.unwrap(np.arctan2(traj.rotation[:, 1, 0], traj.rotation[:, 0, 0]))
    assert np.ptp(yaw) > np.radians(20), "the drive should turn"
    assert np.ptp(traj.position[:, 2]) > 0.3, "the road should have slopes"
    # No side slip: the velocity is along the road tangent, close to the body x axis.
    moving = traj.speed > 1.0
    fwd = traj.rotation[moving][:, :, 0]
    cosang = np.einsum("ni,ni->n", fwd, traj.velocity[moving]) / traj.speed[moving]
    assert cosang.min() > np.cos(np.radians(2.0))


def test_speed_range_across_seeds():
    """Over several drives the speed covers 0 .. ~20 m/s."""
    top = max(vehicle_trajectory(801, 0.1, np.random.default_rng(s)).speed.max() for s in range(4))
    assert top > 15.0


def test_camera_poses_start_at_identity_and_follow_the_imu_frame(drive):
    traj, _, _ = drive
    frame_times = np.arange(50) * 0.1
    poses = camera_poses_world(traj, frame_times)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    # Driving forward = +z of camera 0 (the trajectory starts level and straight).
    assert poses[10, 2, 3] > 0 and abs(poses[10, 0, 3]) < 0.05 * poses[10, 2, 3] + 0.05
    # Camera axes: x_cam = -y_imu, y_cam = -z_imu, z_cam = x_imu.
    idx = traj.fine_index(frame_times)
    rel_imu = np.swapaxes(traj.rotation[idx[0]], 0, 1) @ traj.rotation[idx]
    expected = geometry.R_CAM_IMU @ rel_imu @ geometry.R_CAM_IMU.T
    np.testing.assert_allclose(poses[:, :3, :3], expected, atol=1e-9)


# --------------------------------------------------------------------------- IMU


def test_imu_at_rest_reads_gravity():
    cfg = TrajectoryConfig()
    route = make_route(500.0, np.random.default_rng(0), cfg)
    n = 2003
    zeros = np.zeros(n)
    traj = trajectory_from_route(route, zeros, zeros, zeros, cfg)
    imu = ideal_imu(traj, np.arange(201) * 0.01)
    np.testing.assert_allclose(imu, np.tile([0, 0, GRAVITY, 0, 0, 0], (201, 1)), atol=1e-9)
    noisy = add_imu_noise(imu, 100.0, ImuNoiseConfig(), np.random.default_rng(1))
    np.testing.assert_allclose(noisy.mean(0), [0, 0, GRAVITY, 0, 0, 0], atol=0.2)


def test_imu_reads_gravity_during_a_stop(drive):
    traj, times, imu = drive
    idx = traj.fine_index(times)
    # At least 3 s into a stop, once the suspension (time constant 0.25 s) has settled
    # after the jolt of stopping.
    stopped = (traj.speed[idx] == 0).astype(int)
    still = np.convolve(stopped, np.ones(301), mode="full")[: len(stopped)] >= 301
    assert still.any()
    assert np.abs(imu[still, 3:]).max() < 1e-5
    assert np.abs(np.linalg.norm(imu[still, :3], axis=1) - GRAVITY).max() < 1e-5


@pytest.mark.parametrize("start_s", [0.0, 7.0, 21.0, 38.0, 52.0])
def test_strapdown_of_noise_free_imu_reproduces_the_trajectory(drive, start_s):
    traj, times, imu = drive
    k0 = int(round(start_s * 100))
    span = slice(k0, k0 + 501)  # 5 s
    idx = traj.fine_index(times[span])
    rots, vels, poss = strapdown(imu[span], 0.01, traj.rotation[idx[0]], traj.velocity[idx[0]], traj.position[idx[0]])
    pos_err = np.linalg.norm(poss - traj.position[idx], axis=1).max()
    rot_err = geometry.rotation_angle(np.swapaxes(rots, -1, -2) @ traj.rotation[idx]).max()
    assert pos_err < 0.02, f"position drift {pos_err:.4f} m over 5 s"
    assert rot_err < 1e-3, f"attitude drift {np.degrees(rot_err):.4f} deg over 5 s"
    # The same integration with a wrong gravity sign would be far off: the test has teeth.
    assert np.linalg.norm(vels - traj.velocity[idx], axis=1).max() < 0.02


def test_imu_noise_levels_match_config():
    cfg = ImuNoiseConfig(accel_bias_walk=0.0, gyro_bias_walk=0.0)
    ideal = np.zeros((20000, 6))
    noisy = add_imu_noise(ideal, 100.0, cfg, np.random.default_rng(0))
    white = noisy - noisy.mean(0)
    np.testing.assert_allclose(white[:, :3].std(0), cfg.accel_noise_density * 10, rtol=0.05)
    np.testing.assert_allclose(white[:, 3:].std(0), cfg.gyro_noise_density * 10, rtol=0.05)
    assert np.array_equal(add_imu_noise(ideal, 100.0, NOISE_FREE, np.random.default_rng(0)), ideal)


# --------------------------------------------------------------------------- GNSS


def _positions(n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    traj = vehicle_trajectory(n, 0.1, np.random.default_rng(5))
    times = np.arange(n) * 0.1
    return camera_poses_world(traj, times)[:, :3, 3], times


def test_gnss_noise_free_round_trip_through_gnss_to_enu():
    pos, times = _positions()
    cfg = GnssConfig(sigma_h=0, sigma_v=0, bias_std_h=0, bias_std_v=0, heading_deg=35.0)
    lla, enu_true = simulate_gnss(pos, times, cfg, np.random.default_rng(0))
    text = generate.format_gnss(lla)
    back = np.loadtxt(text.splitlines())
    enu = geometry.gnss_to_enu(back)
    np.testing.assert_allclose(enu, enu_true - enu_true[0], atol=2e-3)
    # Camera 0's forward axis (+z) points at the compass heading; up = -y of camera 0.
    rot = world_to_enu_rotation(35.0)
    np.testing.assert_allclose(rot @ [0, 0, 1], [np.sin(np.radians(35)), np.cos(np.radians(35)), 0], atol=1e-12)
    np.testing.assert_allclose(rot @ [0, -1, 0], [0, 0, 1], atol=1e-12)


def test_gnss_recovers_true_positions_within_noise():
    pos, times = _positions()
    cfg = GnssConfig()
    lla, enu_true = simulate_gnss(pos, times, cfg, np.random.default_rng(1))
    enu = geometry.gnss_to_enu(np.loadtxt(generate.format_gnss(lla).splitlines()))
    err = enu - (enu_true - enu_true[0])
    # Relative to the first fix, errors are white noise + bias drift + the first fix's error.
    bound_h = 5 * np.sqrt(2 * (cfg.sigma_h**2 + cfg.bias_std_h**2))
    bound_v = 5 * np.sqrt(2 * (cfg.sigma_v**2 + cfg.bias_std_v**2))
    assert np.abs(err[:, :2]).max() < bound_h and np.abs(err[:, 2]).max() < bound_v
    # The white part: differences of consecutive fixes carry ~sqrt(2) sigma.
    dh = np.diff(err[:, :2], axis=0).std()
    assert 0.7 * np.sqrt(2) * cfg.sigma_h < dh < 1.3 * np.sqrt(2) * cfg.sigma_h


def test_gnss_outages_are_contiguous_nan_spans():
    pos, times = _positions(600)
    cfg = GnssConfig(outage_prob=0.02, outage_len_s=(1.0, 3.0))
    lla, _ = simulate_gnss(pos, times, cfg, np.random.default_rng(2))
    bad = np.isnan(lla).any(1)
    assert bad.any() and not bad[0]
    assert np.array_equal(bad, np.isnan(lla).all(1))
    starts = np.flatnonzero(np.diff(bad.astype(int)) == 1) + 1
    ends = np.flatnonzero(np.diff(bad.astype(int)) == -1) + 1
    assert len(starts) > 0
    for a, b in zip(starts, ends):
        assert b - a >= 10, "an outage lasts at least 1 s (10 frames)"
    assert "nan nan nan" in generate.format_gnss(lla)


# --------------------------------------------------------------------------- data set


def _read_dataset(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and p.name != "summary.json"}


def test_layout_written_correctly(tmp_path):
    out = tmp_path / "synth"
    generate.main(["--out", str(out), "--frames", "21", "--sequences", "00", "07", "--height", "24", "--width", "48",
                   "--supersample", "1", "--gnss-outage-prob", "0.05", "--quiet"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["options"]["seed"] == 0 and summary["options"]["sequences"] == ["00", "07"]
    assert summary["options"]["gnss"]["outage_prob"] == 0.05
    for name in ("00", "07"):
        images = sorted((out / "sequences" / name / "image_2").glob("*.png"))
        assert [p.name for p in images] == [f"{k:06d}.png" for k in range(21)]
        img = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (24, 48, 3) and img.dtype == np.uint8
        times = np.loadtxt(out / "sequences" / name / "times.txt")
        np.testing.assert_allclose(np.diff(times), 0.1, atol=1e-9)
        poses = np.loadtxt(out / "poses" / f"{name}.txt")
        assert poses.shape == (21, 12) and np.isfinite(poses).all()
        np.testing.assert_allclose(poses[0], np.eye(4)[:3].ravel(), atol=1e-12)
        imu = scipy.io.loadmat(out / "imus" / f"{name}.mat")["imu_data_interp"]
        assert imu.shape == (201, 6) and imu.dtype == np.float64 and np.isfinite(imu).all()
        assert abs(np.median(imu[:, 2]) - GRAVITY) < 0.5
        gnss = (out / "gnss" / f"{name}.txt").read_text().splitlines()
        assert len(gnss) == 21
        stats = summary["sequences"][name]
        assert stats["frames"] == 21 and stats["imu_rows"] == 201 and stats["path_length_m"] >= 0
    assert summary["total"]["frames"] == 42
    assert set(summary["timing"]) >= {"total_s", "frames_per_s", "sequences"}


def test_layout_loads_with_the_project_loader(tmp_path):
    kitti = pytest.importorskip("dap.data.kitti")
    generate.generate_dataset(tmp_path, ["03"], seed=4, frames=15, **SMALL)
    seq = kitti.load_sequence(tmp_path, "03")
    assert seq.num_frames == 15 and seq.imu.shape == (141, 6) and seq.gnss_lla.shape == (15, 3)


def test_same_seed_gives_identical_files_and_other_seeds_differ(tmp_path):
    a = generate.generate_dataset(tmp_path / "a", ["00"], seed=7, frames=12, **SMALL)
    generate.generate_dataset(tmp_path / "b", ["00"], seed=7, frames=12, **SMALL)
    generate.generate_dataset(tmp_path / "c", ["00"], seed=8, frames=12, **SMALL)
    files_a, files_b, files_c = (_read_dataset(tmp_path / x) for x in "abc")
    assert files_a == files_b
    assert files_a.keys() == files_c.keys()
    for key in ("poses/00.txt", "imus/00.mat", "gnss/00.txt", "sequences/00/image_2/000005.png"):
        assert files_a[key] != files_c[key], key
    sa = json.loads((tmp_path / "a" / "summary.json").read_text())
    sb = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert {k: v for k, v in sa.items() if k != "timing"} == {k: v for k, v in sb.items() if k != "timing"}
    assert a["options"]["seed"] == 7


def test_sequence_seeds_depend_on_name_and_seed():
    assert generate.sequence_seed(0, "00") != generate.sequence_seed(0, "01")
    assert generate.sequence_seed(0, "00") != generate.sequence_seed(1, "00")
    assert generate.sequence_seed(3, "05") == generate.sequence_seed(3, "05")


# --------------------------------------------------------------------------- from KITTI


def _fabricate_kitti(root: Path, frames: int = 25) -> None:
    """A tiny KITTI folder: sequence 00 (poses, times, IMU), 03 (poses and times only)."""
    rng = np.random.default_rng(0)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.1, 0.107, frames - 1)])
    yaw = 0.02 * np.arange(frames)
    rot = geometry.euler_to_matrix(np.stack([np.zeros(frames), yaw, np.zeros(frames)], -1))  # about camera y
    pos = np.stack([np.cumsum(np.sin(yaw)) * 0.8, np.zeros(frames), np.cumsum(np.cos(yaw)) * 0.8], -1)
    rows = geometry.poses_to_kitti_rows(geometry.make_pose(rot, pos))
    for name in ("00", "03"):
        (root / "sequences" / name).mkdir(parents=True)
        (root / "poses").mkdir(exist_ok=True)
        np.savetxt(root / "poses" / f"{name}.txt", rows, fmt="%.6e")
        np.savetxt(root / "sequences" / name / "times.txt", t, fmt="%.6e")
    (root / "imus").mkdir()
    imu = rng.normal(0, 0.1, ((frames - 1) * 10 + 1, 6)) + [0, 0, 9.81, 0, 0, 0]
    scipy.io.savemat(root / "imus" / "00.mat", {"imu_data_interp": imu})


def test_from_kitti_copies_motion_and_renders(tmp_path, capsys):
    src = tmp_path / "kitti"
    _fabricate_kitti(src)
    out = tmp_path / "semi"
    summary = generate.generate_dataset(out, None, seed=1, from_kitti=src, **SMALL)
    assert summary["options"]["sequences"] == ["00"]
    for rel in ("poses/00.txt", "sequences/00/times.txt", "imus/00.mat"):
        assert (out / rel).read_bytes() == (src / rel).read_bytes(), rel
    assert len(list((out / "sequences" / "00" / "image_2").glob("*.png"))) == 25
    assert len((out / "gnss" / "00.txt").read_text().splitlines()) == 25
    # Asking for 03 (no IMU) skips it with a message.
    generate.generate_dataset(tmp_path / "semi2", ["00", "03"], seed=1, from_kitti=src, **SMALL)
    assert "skipping sequence 03: no IMU file" in capsys.readouterr().err
    assert not (tmp_path / "semi2" / "poses" / "03.txt").exists()


def test_from_kitti_max_frames_truncates(tmp_path):
    src = tmp_path / "kitti"
    _fabricate_kitti(src)
    out = tmp_path / "semi"
    generate.main(["--out", str(out), "--from-kitti", str(src), "--max-frames", "10", "--height", "24", "--width", "48",
                   "--supersample", "1", "--quiet"])
    imu_src = scipy.io.loadmat(src / "imus" / "00.mat")["imu_data_interp"]
    imu = scipy.io.loadmat(out / "imus" / "00.mat")["imu_data_interp"]
    np.testing.assert_array_equal(imu, imu_src[:91])
    src_lines = (src / "poses" / "00.txt").read_text().splitlines()
    assert (out / "poses" / "00.txt").read_text().splitlines() == src_lines[:10]
    assert len((out / "sequences" / "00" / "times.txt").read_text().splitlines()) == 10
    assert len(list((out / "sequences" / "00" / "image_2").glob("*.png"))) == 10


def test_from_real_kitti_first_frames(tmp_path):
    if not (SHARED_KITTI / "imus" / "05.mat").is_file():
        pytest.skip(f"real KITTI ground truth: {SHARED_KITTI} not present")
    out = tmp_path / "semi"
    summary = generate.generate_dataset(out, ["05"], seed=0, from_kitti=SHARED_KITTI, max_frames=30, **SMALL)
    imu_src = scipy.io.loadmat(SHARED_KITTI / "imus" / "05.mat")["imu_data_interp"]
    np.testing.assert_array_equal(scipy.io.loadmat(out / "imus" / "05.mat")["imu_data_interp"], imu_src[:291])
    poses = np.loadtxt(out / "poses" / "05.txt")
    np.testing.assert_array_equal(poses, np.loadtxt(SHARED_KITTI / "poses" / "05.txt")[:30])
    assert summary["sequences"]["05"]["frames"] == 30 and summary["sequences"]["05"]["truncated_from"] == 2761
    lla = np.loadtxt(out / "gnss" / "05.txt")
    enu = geometry.gnss_to_enu(lla)
    truth = poses[:, [3, 7, 11]] @ world_to_enu_rotation(0.0).T
    assert np.abs(enu - (truth - truth[0])).max() < 5.0


def test_rerun_into_the_same_folder_leaves_no_stale_frames(tmp_path):
    generate.generate_dataset(tmp_path, "00", seed=2, frames=14, **SMALL)
    generate.generate_dataset(tmp_path, "00", seed=2, frames=9, **SMALL)
    assert len(list((tmp_path / "sequences" / "00" / "image_2").glob("*.png"))) == 9
    assert len(np.loadtxt(tmp_path / "poses" / "00.txt")) == 9
