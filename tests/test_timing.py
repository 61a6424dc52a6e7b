"""dap.timing: one IMU rate and the shift <-> candidate index <-> seconds helpers."""

from __future__ import annotations

import numpy as np
import torch

from dap.config import load_config, n_candidates, zero_shift_index
from dap.data import kitti
from dap.timing import (CAMERA_RATE_HZ, IMU_PER_FRAME, IMU_RATE_HZ, IMU_SAMPLE_S, index_of_shift, seconds_of_shift,
                        shift_of_index, shift_of_seconds)


def test_rates_agree() -> None:
    assert IMU_PER_FRAME == IMU_RATE_HZ / CAMERA_RATE_HZ and IMU_SAMPLE_S * IMU_RATE_HZ == 1.0
    assert kitti.IMU_PER_FRAME is IMU_PER_FRAME
    for name in ("tiny", "small", "paper"):
        assert load_config(name)["imu_per_frame"] == IMU_PER_FRAME, name


def test_shift_index_seconds_round_trip() -> None:
    cfg = load_config("paper")
    lo = cfg["offset_min"]
    indices = np.arange(n_candidates(cfg))
    shifts = shift_of_index(indices, lo)
    assert shifts[0] == lo and shifts[-1] == cfg["offset_max"]
    assert np.array_equal(index_of_shift(shifts, lo), indices)
    assert index_of_shift(0, lo) == zero_shift_index(cfg)
    assert torch.equal(shift_of_index(torch.tensor([0, 3]), -2), torch.tensor([-2, 1]))
    for d in (-25, -1, 0, 7, 25):
        assert shift_of_seconds(seconds_of_shift(d)) == d
    assert shift_of_seconds(0.1) == 10 and shift_of_seconds(-0.2) == -20 and seconds_of_shift(10) == 0.1
