"""The GNSS/INS ESKF (dap.eskf) on hand-made sequences whose answer is known.

A vehicle on a level plane at constant speed, on a straight line or a constant-curvature
arc, with the exact IMU (specific force incl. gravity, body rates) on the frame grid and
GNSS fixes with known white noise.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import SHARED_KITTI, make_kitti_sequence
from dap import baselines, eskf, geometry
from dap.config import load_config
from dap.data.kitti import KittiSequence, load_sequence
from dap.metrics import kitti_errors, rpe

CFG = load_config("tiny")
ORIGIN = (49.0, 8.4, 110.0)
GRAVITY = 9.81
# The tuned sensor noise, with the geometry of the hand-made vehicle: it moves exactly along
# the camera's z axis (TUNED's vehicle pitch and rear-axle lever are the KITTI car's).
PARAMS = replace(eskf.TUNED, vehicle_pitch_deg=0.0, nhc_lever_m=0.0)


def _lla(enu: np.ndarray) -> np.ndarray:
    """ENU metres -> lat lon alt (KITTI Mercator around ORIGIN); NaN rows stay NaN."""
    scale = geometry.mercator_scale(ORIGIN[0])
    mx0, my0 = geometry.latlon_to_mercator(np.array(ORIGIN[0]), np.array(ORIGIN[1]), scale)
    lat, lon = geometry.mercator_to_latlon(mx0 + enu[:, 0], my0 + enu[:, 1], scale)
    return np.stack([lat, lon, ORIGIN[2] + enu[:, 2]], -1)


def drive(frames: int, speed: float, yaw_rate: float, gnss_sigma: float, seed: int = 0,
          heading: float = 0.4, outage_s: tuple[float, float] | None = None) -> KittiSequence:
    """Level drive at constant speed and yaw rate (a left turn for yaw_rate > 0), camera 0
    looking along ENU heading `heading`; the exact IMU (f = centripetal + gravity, body
    frame x fwd, y left, z up) at 100 Hz; fixes with white noise gnss_sigma on every axis,
    NaN rows for frames inside outage_s = (start, end) seconds."""
    t = np.arange(frames) * 0.1
    yaw = yaw_rate * t
    rot = geometry.so3_exp(np.stack([np.zeros_like(yaw), -yaw, np.zeros_like(yaw)], -1))  # camera y is down
    if yaw_rate == 0.0:
        pos = np.stack([np.zeros_like(t), np.zeros_like(t), speed * t], -1)
    else:
        radius = speed / yaw_rate
        pos = np.stack([-radius * (1 - np.cos(yaw)), np.zeros_like(t), radius * np.sin(yaw)], -1)
    imu = np.zeros(((frames - 1) * 10 + 1, 6))
    imu[:, 1] = speed * yaw_rate  # centripetal acceleration, to the left
    imu[:, 2] = GRAVITY
    imu[:, 5] = yaw_rate
    east, north = pos[:, 0], pos[:, 2]
    c, s = math.cos(heading), math.sin(heading)
    enu = np.stack([c * east - s * north, s * east + c * north, -pos[:, 1]], -1)
    enu = enu + np.random.default_rng(seed).normal(0.0, gnss_sigma, enu.shape)
    if outage_s is not None:
        enu[(t >= outage_s[0]) & (t < outage_s[1])] = np.nan
    return KittiSequence(name="00", root=Path("."), times=t, poses=geometry.make_pose(rot, pos), imu=imu,
                         gnss_lla=_lla(enu))


def test_straight_line_rpe_far_below_the_fix_noise() -> None:
    """10 m/s for 40 s, fixes with 1 m white noise: a raw fix-to-fix step is off by
    sqrt(6) m RMS (3 axes); the filter, with the exact IMU, must be far steadier than its
    fixes (measured: 0.072 m)."""
    seq = drive(frames=400, speed=10.0, yaw_rate=0.0, gnss_sigma=1.0, seed=3)
    est = eskf.eskf_poses(seq, delay=0, params=PARAMS)
    one = rpe(seq.poses, est, 1)
    # m: a tenth of the fix sigma, 1/24 of the raw fix-to-fix steps' RPE (sqrt(2 * 3) m)
    assert one["rpe_trans_rmse"] < 0.1
    assert one["rpe_rot_rmse_deg"] < 0.05  # the attitude only moves by the filter's corrections
    # the whole track follows the line: every position within 1 m (the fix noise) of the truth
    assert np.abs(est[:, :3, 3] - seq.poses[:, :3, 3]).max() < 1.0
    assert kitti_errors(seq.poses, est)["t_rel"] < 0.5  # percent


def test_outage_on_an_arc_drift_stays_within_the_hand_bound() -> None:
    """A 100 m radius left arc at 10 m/s (yaw rate 0.1 rad/s, 1 m/s^2 centripetal), fixes
    with 0.3 m white noise, no fix from 20 s to 40 s (200 m of arc), fixes again until 60 s.

    Hand bound on the position error at the end of the outage. The IMU is exact, so the
    drift comes from the filter's state error when the fixes stop, which 20 s of fixes pin
    down: a least-squares fit of N = 200 fixes (sigma 0.3 m) over T = 20 s knows the
    velocity to sigma * sqrt(12 / N) / T = 0.0037 m/s (0.07 m after 20 s) and the
    acceleration (the tilt and accelerometer bias it stands for) to
    sigma * sqrt(720 / N) / T^2 = 0.0014 m/s^2 (0.5 a T^2 = 0.28 m); the yaw rate (gyro
    bias) follows from the curvature, a / v = 1.4e-4 rad/s, which turns the velocity:
    0.5 v dw T^2 = 0.28 m. Three sigma of each, added: 3 (0.07 + 0.28 + 0.28) = 1.9 m,
    taken as 2 m. The non-holonomic constraint only tightens it. A filter without the
    IMU (holding the last velocity) misses the arc by over 100 m. Measured: 0.30 m (seed 4;
    0.12-0.51 m over seeds 4-9)."""
    seq = drive(frames=600, speed=10.0, yaw_rate=0.1, gnss_sigma=0.3, seed=4, outage_s=(20.0, 40.0))
    est = eskf.eskf_poses(seq, delay=0, params=PARAMS)
    end = int(round(40.0 / 0.1)) - 1  # last frame without a fix
    drift = np.linalg.norm(est[:, :3, 3] - seq.poses[:, :3, 3], axis=1)
    # the fixes' world frame is pinned at the first fix (its 0.3 m noise): drift is counted
    # from the error the track had when the fixes stopped
    start = int(round(20.0 / 0.1)) - 1
    assert drift[end] - drift[start] < 2.0
    assert drift[start:end + 1].max() < 2.0 + drift[start]
    # rotation never drifts with an exact gyro, and the fixes afterwards pull the track back
    assert rpe(seq.poses, est, 1)["rpe_rot_rmse_deg"] < 0.02
    assert drift[-1] < 1.0


def test_fixes_pull_a_wrong_start_velocity_back() -> None:
    """The same line (0.3 m fixes), the filter started at 9 m/s instead of 10: dead
    reckoning would end 40 m short; the fixes bring the velocity back (within 0.05 m/s
    after 40 s) and the track onto the line."""
    seq = drive(frames=400, speed=10.0, yaw_rate=0.0, gnss_sigma=0.3, seed=5)
    inputs = eskf.eskf_inputs(seq, delay=0, params=PARAMS)
    inputs["start_velocity"] = inputs["start_velocity"] * 0.9
    out = eskf.run_eskf(**inputs)
    assert np.linalg.norm(out["velocity"][-1] - [0.0, 0.0, 10.0]) < 0.05
    assert np.linalg.norm(out["poses"][-1, :3, 3] - seq.poses[-1, :3, 3]) < 1.0


def camera_frame_error(seq: KittiSequence, est: np.ndarray) -> np.ndarray:
    """(F, 3) position error in each true camera frame (x right, y down, z forward)."""
    return np.einsum("kji,kj->ki", seq.poses[:, :3, :3], est[:, :3, 3] - seq.poses[:, :3, 3])


def test_non_holonomic_constraint_holds_the_track_through_an_outage() -> None:
    """Straight at 10 m/s with a 0.05 m/s^2 lateral accelerometer bias and no fix from 10 s
    to 40 s: uncorrected, the bias alone would put the track 0.5 * 0.05 * 30^2 = 22 m to the
    side. The constraint (no lateral velocity) keeps it within 0.5 m (measured 0.23 m);
    without it the filter, having seen 10 s of fixes, still drifts 2 m sideways."""
    seq = drive(frames=500, speed=10.0, yaw_rate=0.0, gnss_sigma=0.3, seed=4, outage_s=(10.0, 40.0))
    seq.imu[:, 1] += 0.05
    lateral = np.abs(camera_frame_error(seq, eskf.eskf_poses(seq, delay=0, params=PARAMS))[:, 0])
    assert lateral.max() < 0.5
    without = replace(PARAMS, nhc_sigma=1e4)  # a constraint that constrains nothing
    assert np.abs(camera_frame_error(seq, eskf.eskf_poses(seq, delay=0, params=without))[:, 0]).max() > 1.0


def test_true_offset_and_streamed_differ_under_a_delay(tmp_path: Path) -> None:
    """An S-curve with its exact IMU (conftest): under a 0.1 s delay the streamed filter
    reads every IMU sample 10 samples late; given the true offset it reads the samples of
    the undelayed stream, bit for bit, so it scores as at delay 0 and the streamed one
    worse."""
    root = make_kitti_sequence(tmp_path, "00", frames=300, seed=2, with_images=False)
    seq = load_sequence(root, "00", require_images=False)
    on_time = eskf.eskf_poses(seq, delay=0, params=PARAMS)
    true_offset = eskf.eskf_poses(seq, delay=10, true_offset=True, lag=0, params=PARAMS)
    streamed = eskf.eskf_poses(seq, delay=10, params=PARAMS)
    np.testing.assert_array_equal(true_offset, on_time)
    rot_on_time = rpe(seq.poses, on_time, 1)["rpe_rot_rmse_deg"]
    rot_streamed = rpe(seq.poses, streamed, 1)["rpe_rot_rmse_deg"]
    assert rot_streamed > 3.0 * rot_on_time
    assert kitti_errors(seq.poses, streamed)["r_rel"] > kitti_errors(seq.poses, on_time)["r_rel"]
    # the baselines' rows are these two filters, with the tuned constants
    rel = baselines.baseline_relative_poses(seq, CFG, delay=10)
    for name, true in (("eskf", False), ("eskf_true_offset", True)):
        want = eskf.eskf_poses(seq, delay=10, true_offset=true)
        np.testing.assert_allclose(geometry.compose_poses(rel[name], seq.poses[0]),
                                   geometry.invert_pose(want[0])[None] @ want, atol=1e-6)


def test_imu_stream_is_the_shift_zero_candidate() -> None:
    """The filter reads what the other baselines read: the stamped windows, joined."""
    seq = drive(frames=20, speed=5.0, yaw_rate=0.2, gnss_sigma=0.0)
    seq.imu[:, 5] = np.linspace(0.0, 0.5, len(seq.imu))
    samples, dt = eskf.imu_stream(seq, delay=3)
    windows = baselines.stamped_imu_windows(seq, CFG, delay=3)
    np.testing.assert_array_equal(samples[:10], windows[0, :10])
    np.testing.assert_array_equal(samples[-11:], windows[-1])
    np.testing.assert_allclose(samples[3:], seq.imu[:-3].astype(np.float32))  # 3 samples late
    np.testing.assert_allclose(dt, 0.01)


def test_frame_alignment_from_the_truth() -> None:
    """The oracle constants: the world-to-ENU heading and gravity in the world frame."""
    seq = drive(frames=200, speed=8.0, yaw_rate=0.05, gnss_sigma=0.0, heading=0.7)
    from dap.data.kitti import gnss_enu

    assert eskf.enu_heading_from_truth(seq, gnss_enu(seq)) == pytest.approx(0.7, abs=1e-6)
    # the end velocities are chords of the arc (0.1 s, 0.005 rad of turn): 1.4e-3 m/s^2 off
    np.testing.assert_allclose(eskf.gravity_from_truth(seq, geometry.R_CAM_IMU), [0.0, GRAVITY, 0.0], atol=3e-3)


def test_no_gnss_gives_no_filter() -> None:
    seq = drive(frames=30, speed=5.0, yaw_rate=0.1, gnss_sigma=0.0)
    seq.gnss_lla = None
    assert eskf.eskf_poses(seq, delay=0, params=PARAMS) is None
    assert set(baselines.baseline_relative_poses(seq, CFG, delay=0)) == {"gyro"}


@pytest.mark.skipif(not (SHARED_KITTI / "poses" / "07.txt").is_file(),
                    reason=f"real KITTI ground truth not found at {SHARED_KITTI} (set DAP_KITTI_ROOT)")
def test_real_kitti_imu_vehicle_geometry() -> None:
    """On the real KITTI 07 trajectory and IMU (simulated 0.3 m fixes): the tuned filter stays
    within the range it reaches on the semi-real data (docs/RESULTS.md)."""
    from dap.data.kitti import load_sequence as load

    seq = load(SHARED_KITTI, "07", require_images=False)
    seq = KittiSequence(**{**seq.__dict__, "times": seq.times[:600], "poses": seq.poses[:600],
                           "imu": seq.imu[:5991]})
    p = seq.poses[:, :3, 3]
    enu = np.stack([p[:, 0], p[:, 2], -p[:, 1]], -1) + np.random.default_rng(0).normal(0, 0.3, p.shape)
    seq.gnss_lla = _lla(enu)
    est = eskf.eskf_poses(seq, delay=0, true_offset=True)
    assert rpe(seq.poses, est, 1)["rpe_trans_rmse"] < 0.08
    assert kitti_errors(seq.poses, est)["t_rel"] < 3.0


def test_stated_accuracy_weights_the_fixes_and_a_1_hz_receiver_works() -> None:
    """A 6-column file's stated 1-sigma (kitti.gnss_sigma) sets each fix's weight, times the
    tuned factor; a 3-column file (no stated accuracy) gets the tuned sigmas. A receiver at
    1 Hz (the other frames report nothing: NaN rows) still gives a steady track."""
    seq = drive(frames=300, speed=10.0, yaw_rate=0.05, gnss_sigma=0.3, seed=6)
    cov = eskf.fix_covariance_enu(seq, PARAMS)
    np.testing.assert_allclose(cov[0], np.diag([PARAMS.gnss_sigma_h ** 2] * 2 + [PARAMS.gnss_sigma_v ** 2]))
    seq.gnss_sigma = np.tile([0.4, 0.9], (seq.num_frames, 1))
    cov = eskf.fix_covariance_enu(seq, PARAMS)
    np.testing.assert_allclose(np.sqrt(np.diagonal(cov[5])), [0.4 * PARAMS.gnss_stated_scale_h] * 2
                               + [0.9 * PARAMS.gnss_stated_scale_v])
    slow = seq.gnss_lla.copy()
    slow[np.arange(seq.num_frames) % 10 != 0] = np.nan
    seq.gnss_lla = slow
    est = eskf.eskf_poses(seq, delay=0, params=PARAMS)
    assert rpe(seq.poses, est, 1)["rpe_trans_rmse"] < 0.05
    assert np.abs(est[:, :3, 3] - seq.poses[:, :3, 3]).max() < 1.0
