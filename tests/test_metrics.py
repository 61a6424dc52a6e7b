"""Tests of dap.metrics against hand-computed KITTI devkit cases."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dap import geometry
from dap.metrics import (
    SEGMENT_LENGTHS,
    ate_rmse,
    kitti_errors,
    kitti_summary,
    last_frame_from_segment_length,
    plot_trajectory,
    read_kitti_poses,
    read_tum_poses,
    rpe,
    rpe_errors,
    sequence_errors,
    shift_accuracy,
    trajectory_distances,
    umeyama_alignment,
    write_kitti_poses,
    write_tum_poses,
)


def straight_line(frames: int, step: float = 1.0) -> np.ndarray:
    """Camera driving along +z (forward), identity orientation, `step` metres per frame."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = step * np.arange(frames)
    return poses


def segments_per_length(frames: int, length: float, step: float = 1.0) -> int:
    """Segments of a straight line at `step` m/frame: last = first + length/step + 1 (strict >),
    firsts every 10 frames while last <= frames - 1."""
    n = int(round(length / step)) + 1
    return len(range(0, frames - n, 10))


# ---------------------------------------------------------------- segment rule


def test_trajectory_distances_and_strict_segment_end():
    dist = trajectory_distances(straight_line(301))
    assert np.allclose(dist, np.arange(301.0))
    # dist[100] == 100 does not exceed 0 + 100; the end is frame 101.
    assert last_frame_from_segment_length(dist, 0, 100.0) == 101
    assert last_frame_from_segment_length(dist, 10, 100.0) == 111
    assert last_frame_from_segment_length(dist, 199, 100.0) == 300
    assert last_frame_from_segment_length(dist, 200, 100.0) == -1  # needs dist 300.x
    # Same in the devkit's float32 arithmetic.
    d32 = trajectory_distances(straight_line(301), devkit_float32=True)
    assert d32.dtype == np.float32
    assert last_frame_from_segment_length(d32, 0, 100.0) == 101


def test_segments_start_every_ten_frames():
    rec = sequence_errors(straight_line(400), straight_line(400), lengths=(100.0,))
    assert np.array_equal(rec[:, 0], np.arange(0, 300, 10))  # last start 290 -> end 391 <= 399
    assert np.all(rec[:, 3] == 100.0)
    # devkit speed: len / (0.1 * (last - first + 1)) = 100 / (0.1 * 102)
    assert np.allclose(rec[:, 4], 100.0 / (0.1 * 102))


def test_short_sequence_gives_nan_with_warning():
    gt = straight_line(100)  # 99 m: not even one 100 m segment
    with pytest.warns(RuntimeWarning, match="no segment"):
        err = kitti_errors(gt, gt)
    assert err["segments"] == 0 and math.isnan(err["t_rel"]) and math.isnan(err["r_rel"])
    # Exactly 100 m is still not enough: the end must *exceed* start + 100.
    with pytest.warns(RuntimeWarning):
        assert kitti_errors(straight_line(101), straight_line(101))["segments"] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert kitti_errors(straight_line(102), straight_line(102))["segments"] == 1


def test_perfect_estimate_has_zero_error():
    rng = np.random.default_rng(0)
    rel = geometry.euler_trans_to_pose(rng.normal(scale=0.02, size=(500, 3)),
                                       np.column_stack([rng.normal(scale=0.1, size=500), np.zeros(500),
                                                        np.full(500, 1.2)]))
    gt = geometry.compose_poses(rel)
    err = kitti_errors(gt, gt)
    assert err["segments"] > 0
    assert err["t_rel"] == pytest.approx(0.0, abs=1e-9) and err["r_rel"] == pytest.approx(0.0, abs=1e-4)
    assert err["ate_rmse"] == pytest.approx(0.0, abs=1e-12)


def test_mismatched_lengths_raise():
    with pytest.raises(ValueError):
        kitti_errors(straight_line(200), straight_line(199))


# ---------------------------------------------------------------- hand cases


def test_scale_error_straight_line():
    """est = 1.02 * gt on 1000 m at 1 m/frame. A segment of nominal length L spans L + 1 m
    (strict >), so t_err = 0.02 (L + 1) and t_err / L = 2 % x (L + 1) / L; r = 0."""
    frames = 1001
    gt = straight_line(frames)
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    err = kitti_errors(gt, est)

    per_len = {}
    values = []
    for length in SEGMENT_LENGTHS:
        n = segments_per_length(frames, length)
        per_len[length] = (n, 2.0 * (length + 1) / length)
        values += [2.0 * (length + 1) / length] * n
    assert err["segments"] == len(values) == sum(n for n, _ in per_len.values())
    assert err["r_rel"] == 0.0
    # Pooled: mean over all segments, not the mean of the per-length means.
    assert err["t_rel"] == pytest.approx(np.mean(values), rel=1e-12)
    per_length_mean = np.mean([v for _, v in per_len.values()])
    assert abs(err["t_rel"] - per_length_mean) > 1e-4
    for length, (n, value) in per_len.items():
        assert err["per_length"][length]["segments"] == n
        assert err["per_length"][length]["t_rel"] == pytest.approx(value, rel=1e-12)
    # 100 m segments: 90 of them (first = 0 .. 890), each 2.02 %.
    assert per_len[100.0] == (90, 2.02)


def test_scale_error_overshoot_scales_with_frame_spacing():
    """The strict > makes a segment overshoot its nominal length by one frame step, so a
    2 % scale error reads 2 % x (L + step) / L: at 0.25 m per frame the pooled value is
    closer to 2 % than at 1 m per frame."""
    step = 0.25
    frames = 3201  # 800 m
    gt = straight_line(frames, step)
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    err = kitti_errors(gt, est)
    values = []
    for length in SEGMENT_LENGTHS:
        values += [2.0 * (length + step) / length] * segments_per_length(frames, length, step)
    assert err["t_rel"] == pytest.approx(np.mean(values), rel=1e-12)


def test_constant_yaw_drift_straight_line():
    """gt: straight along z at 1 m/frame. est: each step moves 1 m forward in its own heading
    and then yaws by delta (rotation about the camera y axis), so over n steps the heading
    error is n delta and the chord is |sum_k Ry(k delta) e_z| = sin(n d / 2) / sin(d / 2)
    at angle (n - 1) d / 2. With n = L + 1 frames per segment:
        r_err = n delta
        t_err^2 = n^2 - 2 n cos((n-1) d/2) C + C^2,   C = sin(n d / 2) / sin(d / 2)."""
    delta = math.radians(0.01)  # 1 deg / 100 frames
    frames = 1001
    gt = straight_line(frames)
    step = geometry.make_pose(Rotation.from_euler("y", delta).as_matrix(), np.array([0.0, 0.0, 1.0]))
    est = geometry.compose_poses(np.repeat(step[None], frames - 1, axis=0))
    err = kitti_errors(gt, est)

    t_vals, r_vals = [], []
    for length in SEGMENT_LENGTHS:
        n = length + 1
        chord = math.sin(n * delta / 2) / math.sin(delta / 2)
        t_err = math.sqrt(n * n - 2 * n * math.cos((n - 1) * delta / 2) * chord + chord * chord)
        count = segments_per_length(frames, length)
        t_vals += [t_err / length] * count
        r_vals += [n * delta / length] * count
        pl = err["per_length"][length]
        assert pl["t_rel"] == pytest.approx(100 * t_err / length, rel=1e-9)
        assert pl["r_rel"] == pytest.approx(100 * math.degrees(n * delta / length), rel=1e-6)
    assert err["t_rel"] == pytest.approx(100 * np.mean(t_vals), rel=1e-9)
    assert err["r_rel"] == pytest.approx(100 * math.degrees(np.mean(r_vals)), rel=1e-6)
    # Sanity: 0.01 deg/frame at 1 m/frame is ~1 deg / 100 m (slightly more from the +1 frame).
    assert 1.0 < err["r_rel"] < 1.02


# ---------------------------------------------------------------- averaging over sequences


def test_summary_mean_of_sequences_vs_pooled():
    long_gt = straight_line(1001)
    short_gt = straight_line(301)
    long_est, short_est = long_gt.copy(), short_gt.copy()
    long_est[:, :3, 3] *= 1.01
    short_est[:, :3, 3] *= 1.05
    with pytest.warns(RuntimeWarning, match="tiny"):
        summary = kitti_summary({"long": (long_gt, long_est), "short": (short_gt, short_est),
                                 "tiny": (straight_line(50), straight_line(50))})
    a, b = summary["sequences"]["long"], summary["sequences"]["short"]
    assert summary["mean_t_rel"] == pytest.approx((a["t_rel"] + b["t_rel"]) / 2, rel=1e-12)
    pooled = np.concatenate([a["records"], b["records"]])[:, 2].mean() * 100
    assert summary["pooled_t_rel"] == pytest.approx(pooled, rel=1e-12)
    assert summary["segments"] == a["segments"] + b["segments"]
    assert abs(summary["pooled_t_rel"] - summary["mean_t_rel"]) > 0.1  # long sequence weighs more


# ---------------------------------------------------------------- extras


def test_ate_and_umeyama():
    rng = np.random.default_rng(1)
    rel = geometry.euler_trans_to_pose(rng.normal(scale=0.05, size=(300, 3)), rng.normal(size=(300, 3)))
    gt = geometry.compose_poses(rel)
    rot = Rotation.from_euler("xyz", [0.1, -0.4, 1.0]).as_matrix()
    off = geometry.make_pose(rot, np.array([3.0, -2.0, 5.0]))
    est = off @ gt  # the same trajectory in another world frame
    assert ate_rmse(gt, est, "none") > 1.0
    assert ate_rmse(gt, est, "se3") == pytest.approx(0.0, abs=1e-9)
    scaled = est.copy()
    scaled[:, :3, 3] *= 0.7
    assert ate_rmse(gt, scaled, "se3") > 0.1
    assert ate_rmse(gt, scaled, "sim3") == pytest.approx(0.0, abs=1e-9)
    r, t, s = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3])
    assert np.allclose(r, rot.T, atol=1e-9) and s == 1.0
    # RPE is frame-independent: unchanged by the world-frame offset.
    assert rpe(gt, est)["rpe_trans_rmse"] == pytest.approx(0.0, abs=1e-9)
    assert rpe(gt, est)["rpe_rot_rmse_deg"] == pytest.approx(0.0, abs=1e-4)


def test_rpe_hand_case():
    gt = straight_line(11)
    est = gt.copy()
    est[:, :3, 3] *= 1.1  # every frame-to-frame step is 0.1 m too long
    out = rpe(gt, est)
    assert out["rpe_trans_rmse"] == pytest.approx(0.1, rel=1e-12)
    assert out["rpe_rot_rmse_deg"] == 0.0


def test_rpe_hand_computation_at_gaps_1_and_2():
    """Four frames along z (1 m apart); the estimate puts frame 2 0.3 m to the right and
    turns frame 3 by 2 degrees about y (at frame 2's lateral offset).

    Gap 1 by hand: pair 0 exact; pair 1 steps (0.3, 0, 1) instead of (0, 0, 1): 0.3 m;
    pair 2 dT_est = [Ry(2 deg) | (0, 0, 1)]: no translation error, 2 degrees. RMSE:
    sqrt(0.3^2 / 3) = 0.1732 m and sqrt(2^2 / 3) = 1.1547 deg.
    Gap 2: pair 0 steps (0.3, 0, 2) for (0, 0, 2): 0.3 m; pair 1 dT_est =
    [Ry | (0.3, 0, 2)]: |Ry^T ((0, 0, 2) - (0.3, 0, 2))| = 0.3 m, 2 degrees. RMSE: 0.3 m
    and sqrt(2^2 / 2) = 1.4142 deg."""
    gt = straight_line(4)
    est = gt.copy()
    est[2, 0, 3] = 0.3
    est[3, :3, :3] = Rotation.from_euler("y", 2.0, degrees=True).as_matrix()
    est[3, 0, 3] = 0.3
    one, two = rpe(gt, est, 1), rpe(gt, est, 2)
    assert one["rpe_trans_rmse"] == pytest.approx(math.sqrt(0.09 / 3), rel=1e-9)
    assert one["rpe_rot_rmse_deg"] == pytest.approx(math.sqrt(4.0 / 3), rel=1e-6)
    assert two["rpe_trans_rmse"] == pytest.approx(0.3, rel=1e-9)
    assert two["rpe_rot_rmse_deg"] == pytest.approx(math.sqrt(2.0), rel=1e-6)
    assert math.isnan(rpe(gt, est, 4)["rpe_trans_rmse"])  # no pair 4 frames apart
    cols = rpe_errors(gt, est, gaps=(1, 2))
    assert cols == {"rpe1_t": one["rpe_trans_rmse"], "rpe1_r": one["rpe_rot_rmse_deg"],
                    "rpe2_t": two["rpe_trans_rmse"], "rpe2_r": two["rpe_rot_rmse_deg"]}
    assert set(rpe_errors(gt, est)) == {"rpe1_t", "rpe1_r", "rpe10_t", "rpe10_r"}


def test_shift_accuracy():
    est = np.array([0, 1, 2, 3, -1, np.nan])
    assert shift_accuracy(est, 1, tol=1) == pytest.approx(3 / 5)
    assert shift_accuracy(est, 1, tol=0) == pytest.approx(1 / 5)
    assert shift_accuracy(torch.tensor([[4, 5], [6, 5]]), torch.tensor([[5, 5], [5, 5]]), tol=0) == 0.5
    assert math.isnan(shift_accuracy(np.array([np.nan]), 0))


# ---------------------------------------------------------------- files and plot


def _random_trajectory(frames: int = 50, seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rel = geometry.euler_trans_to_pose(rng.normal(scale=0.3, size=(frames - 1, 3)), rng.normal(size=(frames - 1, 3)))
    return geometry.compose_poses(rel)


def test_kitti_pose_file_round_trip(tmp_path):
    poses = _random_trajectory()
    path = write_kitti_poses(tmp_path / "out" / "00.txt", poses)
    lines = path.read_text().strip().splitlines()
    assert len(lines) == 50 and all(len(line.split()) == 12 for line in lines)
    back = read_kitti_poses(path)
    assert np.allclose(back, poses, rtol=1e-9, atol=1e-9)
    # The devkit's ground-truth format (3x4 rows) is read as well.
    np.savetxt(tmp_path / "gt.txt", poses[:, :3, :].reshape(-1, 12), fmt="%e")
    assert np.allclose(read_kitti_poses(tmp_path / "gt.txt"), poses, atol=1e-5 * np.abs(poses).max())


def test_tum_pose_file_round_trip(tmp_path):
    poses = _random_trajectory()
    times = 1317380000.0 + 0.1 * np.arange(50) + 0.0123456
    path = write_tum_poses(tmp_path / "00_tum.txt", times, poses)
    first = [line for line in path.read_text().splitlines() if not line.startswith("#")][0].split()
    assert len(first) == 8
    q = np.array(first[4:], dtype=float)
    assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-9)
    t_back, p_back = read_tum_poses(path)
    assert np.allclose(t_back, times, atol=1e-8, rtol=0)
    assert np.allclose(p_back, poses, atol=1e-9)
    with pytest.raises(ValueError):
        write_tum_poses(tmp_path / "bad.txt", times[:-1], poses)


def test_plot_trajectory_writes_png(tmp_path):
    gt = _random_trajectory(seed=3)
    est = gt.copy()
    est[:, 0, 3] += 0.5
    path = plot_trajectory(tmp_path / "plots" / "00.png", gt, est, title="seq 00")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
