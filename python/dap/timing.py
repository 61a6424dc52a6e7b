"""The time conventions every module shares (docs/CONVENTIONS.md; docs/DESIGN.md section 2).

The IMU samples at 100 Hz and the camera at 10 Hz, so one frame interval holds 10 IMU
samples. A temporal shift (the IMU delay DTA estimates) is counted in IMU samples; a
model's candidate index i stands for the shift offset_min + i; a shift of d samples is
d / IMU_RATE_HZ seconds. Rust's twin: ModelConfig::shift_of_index (rust/dap-runtime).

The helpers work on ints, numpy arrays and torch tensors alike.
"""

from __future__ import annotations

from typing import TypeVar

IMU_RATE_HZ = 100.0
CAMERA_RATE_HZ = 10.0
IMU_PER_FRAME = 10  # IMU_RATE_HZ / CAMERA_RATE_HZ samples per frame interval (KITTI's oxts)
IMU_SAMPLE_S = 1.0 / IMU_RATE_HZ

T = TypeVar("T")


def shift_of_index(index: T, offset_min: int) -> T:
    """Shift in IMU samples of candidate index `index` (offset_min + index)."""
    return index + offset_min  # type: ignore[operator, return-value]


def index_of_shift(shift: T, offset_min: int) -> T:
    """Candidate index of a shift in IMU samples (shift - offset_min)."""
    return shift - offset_min  # type: ignore[operator, return-value]


def seconds_of_shift(shift: T) -> T:
    """A shift in IMU samples as seconds."""
    return shift / IMU_RATE_HZ  # type: ignore[operator, return-value]


def nominal_pair_dt(imu_per_frame: int) -> float:
    """The frame interval (s) of imu_per_frame IMU samples, where no stamps give one (Rust:
    ModelConfig::nominal_pair_dt, which rounds this double once to f32, as torch does)."""
    return imu_per_frame / IMU_RATE_HZ


def shift_of_seconds(seconds: float) -> int:
    """A delay in seconds as the nearest whole number of IMU samples."""
    return int(round(seconds * IMU_RATE_HZ))
