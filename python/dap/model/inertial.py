"""Inertial encoder: 1-D CNN over one IMU window of R + 1 = 11 samples (docs/DESIGN.md section 3).

Input (..., L, 6) with L = imu_per_frame + 1 samples of (ax ay az wx wy wz), any number
of leading dims: DAP-Pose encodes all candidate windows of all pairs at once,
(B, N, J, 11, 6) -> (B, N, J, feature_dim). Raw SI units go in; the BatchNorm after the
first conv absorbs the scale difference between m/s^2 (gravity ~9.8) and rad/s.

Blocks block1..blockK: Conv1d(k3, p1) -> BatchNorm1d -> LeakyReLU(0.1) -> Dropout, then
flatten in C-order (channel-major: index c * L + t) and a Linear to feature_dim.
Weight names: inertial.block1.conv.weight/bias, inertial.block1.bn.*, ..., inertial.fc.*.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .layers import ConvNormAct


class InertialEncoder(nn.Module):
    """(..., L, 6) IMU windows -> (..., feature_dim)."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        super().__init__()
        icfg = cfg["inertial"]
        self.window = int(cfg["imu_per_frame"]) + 1
        self.feature_dim = int(icfg["feature_dim"])
        c_in = 6
        self.num_blocks = len(icfg["channels"])
        for i, c_out in enumerate(icfg["channels"], start=1):
            # Conv1d(k3, p1) keeps its bias, as in VIFT / Visual-Selective-VIO.
            self.add_module(f"block{i}", ConvNormAct(c_in, int(c_out), 3, 1, float(icfg["dropout"]), dims=1, bias=True))
            c_in = int(c_out)
        self.flat_dim = c_in * self.window
        self.fc = nn.Linear(self.flat_dim, self.feature_dim)
        # Per-channel standardisation with training-set statistics (set by dap.train,
        # exported as inertial.imu_mean / inertial.imu_std): the gyro is ~100x smaller than
        # gravity, and without it the first conv hardly sees the rotation.
        self.normalize = bool(icfg.get("normalize", False))
        if self.normalize:
            self.register_buffer("imu_mean", torch.zeros(6))
            self.register_buffer("imu_std", torch.ones(6))

    def set_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Store the training set's per-channel mean / std (std floored at 1e-6)."""
        if not self.normalize:
            raise RuntimeError("this inertial encoder was built without inertial.normalize")
        self.imu_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.imu_std.copy_(torch.as_tensor(std, dtype=torch.float32).clamp(min=1e-6))

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        if imu.shape[-2:] != (self.window, 6):
            raise ValueError(f"inertial encoder expects (..., {self.window}, 6), got {tuple(imu.shape)}")
        lead = imu.shape[:-2]
        if self.normalize:
            imu = (imu - self.imu_mean) / self.imu_std
        x = imu.reshape(-1, self.window, 6).transpose(1, 2)  # (B*, 6, L): channels first for Conv1d
        for i in range(1, self.num_blocks + 1):
            x = getattr(self, f"block{i}")(x)
        out = self.fc(torch.flatten(x, 1))
        return out.reshape(*lead, self.feature_dim)
