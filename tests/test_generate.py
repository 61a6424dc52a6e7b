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
from dap.data import gnss_sim
from dap.data import kitti as kitti_loader
from dap.data.gnss_sim import GnssConfig, profile_config, simulate_gnss, simulate_gnss_track, world_to_enu_rotation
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
    noise = ImuNoiseConfig()
    noisy = add_imu_noise(imu, 100.0, noise, np.random.default_rng(1))
    # per channel, 4 sigma of the 2 s mean: turn-on bias + white noise over 201 samples +
    # the bias walk (accel 0.05 + 0.0028 + 0.0003 m/s^2, gyro 5e-4 + 1.4e-4 + 2.8e-5 rad/s)
    white = np.array([noise.accel_noise_density] * 3 + [noise.gyro_noise_density] * 3) * 10.0
    bias = np.array([noise.accel_bias_std] * 3 + [noise.gyro_bias_std] * 3)
    walk = np.array([noise.accel_bias_walk] * 3 + [noise.gyro_bias_walk] * 3) * np.sqrt(2.0)
    bound = 4 * (bias + white / np.sqrt(201) + walk)
    err = np.abs(noisy.mean(0) - [0, 0, GRAVITY, 0, 0, 0])
    assert (err <= bound).all(), (err, bound)
    assert (noisy.std(0) > 0.5 * white).all()  # the noise is there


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


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """[(first, last + 1)] frame index ranges of the True runs of `mask`."""
    edges = np.diff(np.r_[0, mask.astype(int), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _urban_track(hours: float = 3.0, dt: float = 0.1, seed: int = 11, **overrides):
    """A standing receiver (true position 0) under the urban profile, `hours` long."""
    times = np.arange(int(hours * 3600 / dt)) * dt
    cfg = profile_config("urban", **overrides)
    return times, cfg, simulate_gnss_track(np.zeros((len(times), 3)), times, cfg, np.random.default_rng(seed))


def test_urban_outages_cover_a_quarter_of_the_time_in_10_to_40_s_spans():
    times, cfg, track = _urban_track()
    assert cfg.outage_fraction == 0.25 and cfg.outage_len_s == (10.0, 40.0) and cfg.outage_prob == 0.0
    assert abs(track.outage.mean() - 0.25) < 0.05, track.outage.mean()
    spans = _spans(track.outage)
    interior = [(a, b) for a, b in spans if b < len(times)]  # the last one may be cut by the end
    assert len(interior) > 50
    lengths = np.array([times[b - 1] - times[a] + 0.1 for a, b in interior])
    assert lengths.min() >= 10.0 - 0.1 - 1e-9 and lengths.max() <= 40.0 + 0.1 + 1e-9, (lengths.min(), lengths.max())
    assert lengths.mean() == pytest.approx(25.0, abs=2.5)
    # between outages the receiver has a fix for at least 0.5 x 75 s: they never merge
    gaps = np.array([times[a2] - times[b1 - 1] for (_, b1), (a2, _) in zip(spans, spans[1:])])
    assert gaps.min() > 37.0
    assert not track.outage[0]
    # status and NaN rows follow the outages; every fix states the profile's accuracy
    assert np.array_equal(track.status == gnss_sim.STATUS_OUTAGE, track.outage)
    assert np.array_equal(np.isnan(track.lla).all(1), track.outage) and np.isfinite(track.lla[~track.outage]).all()
    np.testing.assert_allclose(track.sigma[~track.outage], np.tile([np.hypot(1.0, 1.5), np.hypot(2.0, 3.0)], (int((~track.outage).sum()), 1)))
    assert np.isnan(track.sigma[track.outage]).all()


def test_urban_noise_and_bias_statistics():
    times, cfg, track = _urban_track()
    valid = ~track.outage
    err = np.full((len(times), 3), np.nan)
    err[valid] = geometry.gnss_to_enu(np.vstack([[cfg.lat0, cfg.lon0, cfg.alt0], track.lla[valid]]))[1:]
    # white part: consecutive fixes 0.1 s apart differ by ~sqrt(2) sigma (the bias barely moves in 0.1 s)
    step = np.diff(err, axis=0)
    step = step[np.isfinite(step).all(1)]
    np.testing.assert_allclose(step.std(0) / np.sqrt(2), [1.0, 1.0, 2.0], rtol=0.03)
    # total error std = the stated accuracy sqrt(sigma^2 + bias^2)
    sh, sv = cfg.stated_sigma
    np.testing.assert_allclose(np.nanstd(err, 0), [sh, sh, sv], rtol=0.1)
    # the bias: covariance at a lag of tau is bias_std^2 / e (white noise is uncorrelated)
    lag = int(round(cfg.bias_tau / 0.1))
    both = np.isfinite(err[:-lag]).all(1) & np.isfinite(err[lag:]).all(1)
    a, b = err[:-lag][both], err[lag:][both]
    cov = ((a - a.mean(0)) * (b - b.mean(0))).mean(0)
    np.testing.assert_allclose(cov, np.array([1.5, 1.5, 3.0]) ** 2 / np.e, rtol=0.3)
    # and half a tau later it has decayed by exp(-1/2) more: tau is what the profile says
    lag2 = int(round(1.5 * cfg.bias_tau / 0.1))
    both2 = np.isfinite(err[:-lag2]).all(1) & np.isfinite(err[lag2:]).all(1)
    a2, b2 = err[:-lag2][both2], err[lag2:][both2]
    cov2 = ((a2 - a2.mean(0)) * (b2 - b2.mean(0))).mean(0)
    assert 0.3 < cov2[:2].sum() / cov[:2].sum() < 0.9


def test_profile_values_and_overrides():
    assert profile_config("open-sky") == GnssConfig()
    assert profile_config("open-sky").stated_sigma == pytest.approx((np.hypot(0.3, 0.5), np.hypot(0.6, 1.0)))
    urban = profile_config("urban", sigma_h=0.7, outage_fraction=0.1, outage_len_s=[2, 3], rate_hz=None)
    assert (urban.sigma_h, urban.sigma_v, urban.bias_std_h, urban.bias_tau) == (0.7, 2.0, 1.5, 30.0)
    assert (urban.outage_fraction, urban.outage_len_s, urban.profile) == (0.1, (2.0, 3.0), "urban")
    with pytest.raises(ValueError, match="profile"):
        profile_config("rural")
    with pytest.raises(ValueError, match="fraction"):
        profile_config("urban", outage_fraction=1.0)


@pytest.mark.parametrize("rate, every", [(10.0, 1), (5.0, 2), (1.0, 10)])
def test_gnss_rate_reports_at_the_fix_epochs(rate, every):
    pos, times = _positions(200)
    cfg = GnssConfig(rate_hz=rate)
    track = simulate_gnss_track(pos, times, cfg, np.random.default_rng(4))
    reported = track.status != gnss_sim.STATUS_NO_REPORT
    assert np.array_equal(np.flatnonzero(reported), np.arange(0, 200, every))
    assert np.array_equal(np.isfinite(track.lla).all(1), reported)
    # the errors are the per-frame model's, sampled: the rate does not change the fixes it keeps
    full = simulate_gnss_track(pos, times, GnssConfig(), np.random.default_rng(4))
    np.testing.assert_array_equal(track.lla[reported], full.lla[reported])
    # on KITTI's ~10.36 Hz camera a 10 Hz receiver skips a frame now and then
    kitti_times = np.arange(300) * 0.0965
    k10 = gnss_sim.reporting_frames(kitti_times, 10.0)
    assert 0.94 < k10.mean() < 0.99 and k10[0]
    assert gnss_sim.reporting_frames(kitti_times, None).all()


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


def _gnss_columns(path: Path) -> np.ndarray:
    return np.array([[float(x) for x in line.split()] for line in path.read_text().splitlines()])


def test_urban_profile_cli_writes_status_accuracy_and_metadata(tmp_path):
    out = tmp_path / "urban"
    generate.main(["--out", str(out), "--frames", "1500", "--sequences", "00", "--height", "16", "--width", "32",
                   "--supersample", "1", "--gnss-profile", "urban", "--gnss-sigma-h", "0.8", "--gnss-rate", "5", "--quiet"])
    summary = json.loads((out / "summary.json").read_text())
    gn = summary["options"]["gnss"]
    assert gn["profile"] == "urban" and gn["rate_hz"] == 5.0
    assert (gn["sigma_h"], gn["sigma_v"], gn["bias_std_h"], gn["bias_std_v"], gn["bias_tau"]) == (0.8, 2.0, 1.5, 3.0, 30.0)
    assert (gn["outage_fraction"], gn["outage_len_s"], gn["outage_prob"]) == (0.25, [10.0, 40.0], 0.0)
    assert gn["stated_sigma_h"] == pytest.approx(np.hypot(0.8, 1.5)) and gn["stated_sigma_v"] == pytest.approx(np.hypot(2.0, 3.0))
    rows = _gnss_columns(out / "gnss" / "00.txt")
    assert rows.shape == (1500, 6)
    status = rows[:, 3]
    assert set(np.unique(status)) <= {0.0, 1.0, 2.0}
    assert (status[1::2] == 2).all(), "5 Hz on a 10 Hz camera: every other frame has no report"
    fix = status == 1
    np.testing.assert_allclose(rows[fix, 4:], np.tile([round(np.hypot(0.8, 1.5), 4), round(np.hypot(2, 3), 4)], (fix.sum(), 1)))
    assert np.isnan(rows[~fix][:, [0, 1, 2, 4, 5]]).all()
    stats = summary["sequences"]["00"]
    assert stats["gnss_outage_frames"] == int((status == 0).sum()) > 0
    assert stats["gnss_no_report_frames"] == 750 and stats["gnss_fix_frames"] == int(fix.sum())
    assert 0.05 < stats["gnss_outage_fraction"] < 0.6
    # the loader exposes it
    seq = kitti_loader.load_sequence(out, "00")
    np.testing.assert_array_equal(seq.gnss_status, status.astype(np.int8))
    np.testing.assert_array_equal(seq.gnss_valid, fix)
    np.testing.assert_array_equal(seq.gnss_sigma[fix], rows[fix, 4:])


def test_default_profile_keeps_the_fixes_of_before(tmp_path):
    """open-sky + one fix per frame is the generator before profiles: the same lat lon alt."""
    generate.generate_dataset(tmp_path, ["00"], seed=3, frames=40, gnss=GnssConfig(outage_prob=0.05), **SMALL)
    rows = _gnss_columns(tmp_path / "gnss" / "00.txt")
    data = generate.procedural_sequence("00", generate.sequence_seed(3, "00"), 40, generate.ImuNoiseConfig())
    lla, _ = simulate_gnss(data.poses[:, :3, 3], data.times, GnssConfig(outage_prob=0.05),
                           generate.stream_rng(generate.sequence_seed(3, "00"), generate._STREAM_GNSS))
    old_text = generate.format_gnss(lla)  # the 3-column text the generator wrote before
    assert [" ".join(line.split()[:3]) for line in (tmp_path / "gnss" / "00.txt").read_text().splitlines()] == old_text.splitlines()
    assert set(rows[:, 3]) == {0.0, 1.0}


def test_layout_loads_with_the_project_loader(tmp_path):
    kitti = pytest.importorskip("dap.data.kitti")
    generate.generate_dataset(tmp_path, ["03"], seed=4, frames=15, **SMALL)
    seq = kitti.load_sequence(tmp_path, "03")
    assert seq.num_frames == 15 and seq.imu.shape == (141, 6) and seq.gnss_lla.shape == (15, 3)


def test_loader_reads_old_3_column_and_new_6_column_gnss_files(tmp_path):
    generate.generate_dataset(tmp_path, ["00"], seed=1, frames=12, **SMALL)
    path = tmp_path / "gnss" / "00.txt"
    new_lines = path.read_text().splitlines()
    # the format before stated accuracies: `lat lon alt`, `nan nan nan` for an outage
    old_lines = [" ".join(line.split()[:3]) for line in new_lines]
    old_lines[4] = "nan nan nan"
    path.write_text("\n".join(old_lines) + "\n")
    seq = kitti_loader.load_sequence(tmp_path, "00")
    assert seq.gnss_lla.shape == (12, 3) and np.isnan(seq.gnss_lla[4]).all()
    np.testing.assert_array_equal(seq.gnss_valid, np.arange(12) != 4)
    np.testing.assert_array_equal(seq.gnss_status, np.where(np.arange(12) != 4, 1, 0))
    assert seq.gnss_sigma.shape == (12, 2) and np.isnan(seq.gnss_sigma).all(), "3 columns state no accuracy"
    # a hand-built sequence gets the same defaults
    built = kitti_loader.KittiSequence("00", tmp_path, seq.times, seq.poses, None, seq.gnss_lla.copy())
    np.testing.assert_array_equal(built.gnss_valid, seq.gnss_valid)
    # the new form, and what is refused in it (each with its line)
    bad = {
        "mixed": (3, "nan nan nan"),
        "status": (2, "49.0 8.4 110.0 3 0.5 1.0"),
        "negative sigma": (2, "49.0 8.4 110.0 1 -0.5 1.0"),
        "nan sigma": (2, "49.0 8.4 110.0 1 nan 1.0"),
        "nan in a fix": (2, "49.0 nan 110.0 1 0.5 1.0"),
        "numbers in an outage": (2, "49.0 8.4 110.0 0 nan nan"),
        "inf": (2, "inf 8.4 110.0 1 0.5 1.0"),
        "columns": (2, "49.0 8.4 110.0 1 0.5"),
    }
    for what, (line, text) in bad.items():
        lines = list(new_lines)
        lines[line - 1] = text
        path.write_text("\n".join(lines) + "\n")
        with pytest.raises(kitti_loader.KittiFormatError, match=rf"gnss/00\.txt:{line}: "):
            kitti_loader.load_sequence(tmp_path, "00")
    path.write_text("\n".join(new_lines) + "\n\n")
    seq = kitti_loader.load_sequence(tmp_path, "00")
    assert np.isfinite(seq.gnss_sigma).all() and seq.gnss_valid.all()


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
