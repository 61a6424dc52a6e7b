"""Pose decoder: a lightweight causal 1-D CNN over the pair sequence (docs/DESIGN.md section 3).

(B, N, fused_dim) -> (B, N, 6) = (rx, ry, rz, tx, ty, tz) per pair (Euler angles in
radians, R = Rz Ry Rx; translation in metres, camera frame).

    conv{i}: left-pad by kernel_size - 1 (zeros), Conv1d(kernel_size, no padding), LeakyReLU(0.1)
    head:    Conv1d(kernel 1) -> 6
    uncertainty (decoder.covariance "diagonal"): Conv1d(kernel 1) on the same features,
             detached -> 6 log-variances of the pose's error per channel, clamped to
             [LOG_VAR_MIN, LOG_VAR_MAX]

Left padding only, so the output of pair k depends on pairs <= k (a stream runtime and
an offline run agree). Weight names: decoder.conv1.*, decoder.conv2.*, ..., decoder.head.*,
decoder.uncertainty.*. The uncertainty head reads detached features, so its loss (the
Gaussian NLL, dap.losses.pose_nll_loss) never moves the pose: adding it cannot make the
pose worse.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .layers import LEAKY_SLOPE

POSE_DIM = 6
COVARIANCES = ("none", "diagonal")
# log-variance range (both runtimes clamp): sigma from 1.2e-4 (rad or m) to 55 m.
LOG_VAR_MIN, LOG_VAR_MAX = -18.0, 8.0


class PoseDecoder(nn.Module):
    """(B, N, C) fused features -> (B, N, 6) relative poses, causal over N."""

    def __init__(self, in_dim: int, cfg: dict[str, Any]) -> None:
        super().__init__()
        dcfg = cfg["decoder"]
        self.kernel_size = int(dcfg["kernel_size"])
        self.num_convs = len(dcfg["channels"])
        c_in = in_dim
        for i, c_out in enumerate(dcfg["channels"], start=1):
            self.add_module(f"conv{i}", nn.Conv1d(c_in, int(c_out), self.kernel_size))
            c_in = int(c_out)
        self.act = nn.LeakyReLU(LEAKY_SLOPE)
        self.head = nn.Conv1d(c_in, POSE_DIM, 1)
        self.covariance = str(dcfg.get("covariance", "none"))
        if self.covariance == "diagonal":
            self.uncertainty = nn.Conv1d(c_in, POSE_DIM, 1)

    def forward_parts(self, fused: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, N, C) -> the pose (B, N, 6) and, with a covariance head, its log-variances
        (B, N, 6) (else None)."""
        x = fused.transpose(1, 2)  # (B, C, N)
        for i in range(1, self.num_convs + 1):
            x = self.act(getattr(self, f"conv{i}")(F.pad(x, (self.kernel_size - 1, 0))))
        pose = self.head(x).transpose(1, 2)
        if self.covariance != "diagonal":
            return pose, None
        log_var = self.uncertainty(x.detach()).transpose(1, 2)
        return pose, log_var.clamp(LOG_VAR_MIN, LOG_VAR_MAX)

    def forward(self, fused: torch.Tensor) -> torch.Tensor:
        return self.forward_parts(fused)[0]
