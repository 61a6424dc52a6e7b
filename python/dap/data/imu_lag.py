"""The IMU's own lag behind the images, measured from the ground truth (dap.baselines and
dap.eskf use it; it lives below both so that neither imports the other for it)."""

from __future__ import annotations

from dap import geometry
from dap.data.import_kitti import gyro_pose_lag
from dap.data.kitti import KittiSequence


def measure_imu_lag(seq: KittiSequence, frame_range: tuple[int, int | None] | None = None) -> int:
    """The IMU's own lag behind the images (whole samples), from the ground truth: the
    shift that best lines the integrated gyro up with the relative rotations of the poses
    (dap.data.import_kitti.gyro_pose_lag). 0 without enough frames. A property of the data
    set (the deep-VIO KITTI IMU files lag their poses by ~6 samples); training uses it as
    the DTA's target on its own sequences, evaluation only to report the true offset."""
    if seq.imu is None:
        return 0
    # A property of the sequence's data: measured once per frame range (an evaluation at
    # several delays asks for it again and again).
    memo: dict = seq.__dict__.setdefault("_imu_lag", {})
    if frame_range in memo:
        return memo[frame_range]
    memo[frame_range] = lag = _measure_imu_lag(seq, frame_range)
    return lag


def _measure_imu_lag(seq: KittiSequence, frame_range: tuple[int, int | None] | None) -> int:
    start, stop = (0, None) if frame_range is None else frame_range
    stop = seq.num_frames if stop is None else stop
    imu = seq.imu[start * 10:(stop - 1) * 10 + 1]
    rot = getattr(seq, "cam_imu_rotation", None)
    found = gyro_pose_lag(seq.poses[start:stop], seq.times[start:stop], imu,
                          geometry.R_CAM_IMU if rot is None else rot)
    lag = found["lag_samples"]
    return 0 if lag is None else int(round(lag))
