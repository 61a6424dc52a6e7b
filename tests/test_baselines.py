"""Learning-free baselines on hand-made sequences whose answer is known."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dap import baselines, geometry
from dap.config import load_config
from dap.data.kitti import KittiSequence
from dap.metrics import kitti_errors

CFG = load_config("tiny")
ORIGIN = (49.0, 8.4, 110.0)


def _lla(enu: np.ndarray) -> np.ndarray:
    """ENU metres -> lat lon alt with the KITTI Mercator projection around ORIGIN."""
    scale = geometry.mercator_scale(ORIGIN[0])
    mx0, my0 = geometry.latlon_to_mercator(np.array(ORIGIN[0]), np.array(ORIGIN[1]), scale)
    lat, lon = geometry.mercator_to_latlon(mx0 + enu[:, 0], my0 + enu[:, 1], scale)
    return np.stack([lat, lon, ORIGIN[2] + enu[:, 2]], -1)


def _sequence(frames: int, frame_dt: float, speed: float, yaw_rate: float, gnss_sigma: float = 0.0,
              seed: int = 0, heading: float = 0.0) -> KittiSequence:
    """A vehicle at constant speed and yaw rate on a level plane (camera 0 level, looking
    along ENU heading `heading` rad counter-clockwise from north); exact IMU on the frame grid."""
    t = np.arange(frames) * frame_dt
    yaw = yaw_rate * t
    # Camera frame: x right, y down, z forward; a left turn (positive IMU yaw) is a
    # rotation by -yaw about the camera's y axis.
    rot = np.stack([geometry.so3_exp(np.array([0.0, -a, 0.0])) for a in yaw])
    if yaw_rate == 0.0:
        fwd_dist = speed * t
        pos = np.stack([np.zeros_like(t), np.zeros_like(t), fwd_dist], -1)
    else:
        radius = speed / yaw_rate
        pos = np.stack([-radius * (1 - np.cos(yaw)), np.zeros_like(t), radius * np.sin(yaw)], -1)
    poses = geometry.make_pose(rot, pos)
    samples = (frames - 1) * 10 + 1
    imu = np.zeros((samples, 6))
    imu[:, 2] = 9.81
    imu[:, 5] = yaw_rate
    # world (x right, z forward, y down) -> ENU rotated by heading
    east, north = pos[:, 0], pos[:, 2]
    c, s = np.cos(heading), np.sin(heading)
    enu = np.stack([c * east - s * north, s * east + c * north, -pos[:, 1]], -1)
    enu += np.random.default_rng(seed).normal(0.0, gnss_sigma, enu.shape)
    return KittiSequence(name="00", root=Path("."), times=t, poses=poses, imu=imu, gnss_lla=_lla(enu))


def test_constant_yaw_rate_gyro_gives_the_exact_rotation() -> None:
    seq = _sequence(frames=60, frame_dt=0.1036, speed=8.0, yaw_rate=0.3)
    rel = baselines.baseline_relative_poses(seq, CFG, delay=0)
    truth = geometry.relative_poses(seq.poses)
    np.testing.assert_allclose(rel["gyro"][:, :3, :3], truth[:, :3, :3], atol=1e-7)
    # The stamped frame interval matters: 10 ms per sample would miss 3.6 % of each turn.
    angle = geometry.rotation_angle(rel["gyro"][:, :3, :3])
    np.testing.assert_allclose(angle, 0.3 * 0.1036, rtol=1e-6)  # the model sees float32 IMU samples


def test_delay_shifts_the_stamped_gyro() -> None:
    """Under a delay the stamped IMU of the first pairs is edge-clamped (the yaw rate of
    this sequence is constant, so the rotation stays exact) — and a ramp shows the shift."""
    seq = _sequence(frames=40, frame_dt=0.1, speed=5.0, yaw_rate=0.2)
    seq.imu[:, 5] = np.linspace(0.0, 0.4, len(seq.imu))  # yaw rate ramp
    r0 = geometry.so3_log(baselines.gyro_rotations(seq, CFG, delay=0))[:, 1]
    r5 = geometry.so3_log(baselines.gyro_rotations(seq, CFG, delay=5))[:, 1]
    # The delayed stream carries older (smaller) rates at each stamp: less turn per pair.
    assert np.all(np.abs(r5[1:-1]) < np.abs(r0[1:-1]))


@pytest.mark.parametrize("heading", [0.0, 0.7])
def test_straight_line_with_gnss_noise(heading: float) -> None:
    """Straight at 10 m/s with 0.3 m GNSS noise: the fused translation telescopes, so its
    drift over 100+ m segments stays at the GNSS noise level."""
    seq = _sequence(frames=400, frame_dt=0.1, speed=10.0, yaw_rate=0.0, gnss_sigma=0.3, seed=1, heading=heading)
    rel = baselines.baseline_relative_poses(seq, CFG, delay=0)
    est = geometry.compose_poses(rel["gyro_gnss"], start=seq.poses[0])
    err = kitti_errors(seq.poses, est)
    assert err["r_rel"] < 1e-6
    assert err["t_rel"] < 1.5  # percent: GNSS noise plus the fitted heading
    # The heading of the ENU frame is found from the track: the end point lands within 1 % of the distance.
    assert np.abs(est[-1, :3, 3] - seq.poses[-1, :3, 3]).max() < 0.01 * 400.0


def test_gnss_outage_holds_the_last_step() -> None:
    seq = _sequence(frames=50, frame_dt=0.1, speed=10.0, yaw_rate=0.0)
    seq.gnss_lla[20:25] = np.nan
    trans = baselines.baseline_relative_poses(seq, CFG, delay=0)["gyro_gnss"][:, :3, 3]
    # steps 19..24 touch an outage fix: they repeat step 18
    np.testing.assert_allclose(trans[19:25], np.repeat(trans[18:19], 6, axis=0))
    np.testing.assert_allclose(trans[18], [0.0, 0.0, 1.0], atol=1e-6)


def test_no_gnss_file_gives_only_the_gyro_row() -> None:
    seq = _sequence(frames=30, frame_dt=0.1, speed=5.0, yaw_rate=0.1)
    seq.gnss_lla = None
    assert set(baselines.baseline_relative_poses(seq, CFG, delay=0)) == {"gyro"}


# --- the camera-frame GNSS steps of the "gnss_step" prior (dap.geometry.GnssFrame) ----------

def test_gnss_frame_straight_drive_at_a_heading_and_outage_hold() -> None:
    """A level drive along camera z at compass heading 40 deg: every camera-frame step is
    (0, 0, |d|) once the heading is fitted, and an outage holds the last step."""
    psi = np.radians(40.0)
    steps = np.tile([np.sin(psi) * 1.5, np.cos(psi) * 1.5, 0.0], (6, 1))
    valid = np.array([False, True, True, False, True, True])
    cam = geometry.gnss_camera_steps(np.tile(np.eye(3), (6, 1, 1)), steps, valid)
    np.testing.assert_allclose(cam[0], 0.0)                      # no fix yet
    np.testing.assert_allclose(cam[1:], np.tile([0.0, 0.0, 1.5], (5, 1)), atol=1e-12)


def test_gnss_frame_outage_holds_the_mean_of_the_last_steps() -> None:
    """An outage holds the mean camera-frame step of the last GNSS_HOLD_PAIRS fixes (the
    noise of one step averaged out), not the last step; the Rust twin has the same test."""
    n = geometry.GNSS_HOLD_PAIRS
    north = np.concatenate([np.full(10, 5.0), np.tile([0.5, 1.5], n // 2)])
    steps = np.stack([np.zeros_like(north), north, np.zeros_like(north)], 1)
    steps = np.concatenate([steps, np.zeros((3, 3))])
    valid = np.concatenate([np.ones(len(north), bool), np.zeros(3, bool)])
    cam = geometry.gnss_camera_steps(np.tile(np.eye(3), (len(valid), 1, 1)), steps, valid)
    np.testing.assert_allclose(cam[:len(north), 2], north, atol=1e-12)  # a fix's own step
    np.testing.assert_allclose(cam[len(north):], np.tile([0.0, 0.0, 1.0], (3, 1)), atol=1e-12)


def test_gnss_frame_follows_the_orientation_through_a_turn() -> None:
    """A constant-rate left turn: the vehicle always moves along its own forward axis, so
    whatever the heading, the camera-frame steps stay (0, 0, step) as the orientation turns."""
    yaw = np.radians(3.0)  # per pair, camera y is down: a left turn is a negative y rotation
    rel = geometry.so3_exp(np.tile([0.0, -yaw, 0.0], (30, 1)))
    # world positions of the camera along the turn, rotated into a north-east-up frame at 70 deg
    orient, pos = np.eye(3), [np.zeros(3)]
    for r in rel:
        pos.append(pos[-1] + orient @ np.array([0.0, 0.0, 1.0]))
        orient = orient @ r
    pos = np.array(pos)
    c, s = np.cos(np.radians(70.0)), np.sin(np.radians(70.0))
    enu = pos @ geometry.WORLD_TO_ENU_LEVEL.T @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    cam = geometry.gnss_camera_steps(rel, enu[1:] - enu[:-1], np.ones(30, bool))
    np.testing.assert_allclose(cam, np.tile([0.0, 0.0, 1.0], (30, 1)), atol=1e-9)


# --- the ESKF rows and the per-frame RPE columns of the evaluator ---------------------------

def test_learning_free_rows_carry_the_eskf_and_rpe_columns() -> None:
    """Straight at 10 m/s, 0.3 m fixes: every learning-free row has t_rel, r_rel and the RPE
    columns; the ESKF's RPE(1) is far below the raw GNSS steps' (gyro_gnss) and both ESKF
    rows agree without a delay (the exact IMU here has no lag of its own)."""
    from dap.evaluate import RPE_KEYS, format_baselines, learning_free_errors

    seq = _sequence(frames=300, frame_dt=0.1, speed=10.0, yaw_rate=0.0, gnss_sigma=0.3, seed=2)
    rows = learning_free_errors([seq], CFG, delay=0)
    assert set(rows) == {"gyro", "gyro_gnss", "eskf", "eskf_stream", "eskf_true_offset"}
    for row in rows.values():
        assert {"t_rel", "r_rel", *RPE_KEYS} <= set(row["sequences"]["00"])
        assert {f"mean_{k}" for k in ("t_rel", "r_rel", *RPE_KEYS)} <= set(row)
    assert rows["eskf"]["mean_rpe1_t"] < 0.1 * rows["gyro_gnss"]["mean_rpe1_t"]
    assert rows["eskf"]["mean_rpe1_t"] == pytest.approx(rows["eskf_true_offset"]["mean_rpe1_t"], rel=1e-9)
    # the stream's own filter: raw GNSS steps until it starts (30 pairs, 50 m), then smooth
    assert rows["eskf_stream"]["mean_rpe1_t"] < 0.5 * rows["gyro_gnss"]["mean_rpe1_t"]
    text = format_baselines(rows)
    assert "GNSS/INS ESKF" in text and "RPE(1)" in text and "RPE(10)" in text
