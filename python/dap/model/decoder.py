"""Pose decoder: a lightweight causal 1-D CNN over the pair sequence (docs/DESIGN.md section 3).

(B, N, fused_dim) -> (B, N, 6) = (rx, ry, rz, tx, ty, tz) per pair (Euler angles in
radians, R = Rz Ry Rx; translation in metres, camera frame).

    conv{i}: left-pad by kernel_size - 1 (zeros), Conv1d(kernel_size, no padding), LeakyReLU(0.1)
    head:    Conv1d(kernel 1) -> 6
    uncertainty (decoder.covariance "diagonal"): Conv1d(kernel 1) on the same features,
             detached -> 6 log-variances of the pose's error per channel, clamped to
             [LOG_VAR_MIN, LOG_VAR_MAX]
    uncertainty_step (decoder.covariance_input "features+step_log_var"): Conv1d(1 -> 6,
             kernel 1) on the log-variance the camera-step source states for each pair's
             step (dap.ins.EskfFrame.step_log_var), added before the clamp; zero at
             initialisation, so it starts as the head without it

Left padding only, so the output of pair k depends on pairs <= k (a stream runtime and
an offline run agree). Weight names: decoder.conv1.*, decoder.conv2.*, ..., decoder.head.*,
decoder.uncertainty.*, decoder.uncertainty_step.*. The uncertainty head reads detached features, so its loss (the
Gaussian NLL, dap.losses.pose_nll_loss) never moves the pose: adding it cannot make the
pose worse.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..config import STEP_LOG_VAR_INPUT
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
        self.reads_step_log_var = dcfg.get("covariance_input", "features") == STEP_LOG_VAR_INPUT
        if self.covariance == "diagonal":
            self.uncertainty = nn.Conv1d(c_in, POSE_DIM, 1)
            if self.reads_step_log_var:
                self.uncertainty_step = nn.Conv1d(1, POSE_DIM, 1)
                nn.init.zeros_(self.uncertainty_step.weight)
                nn.init.zeros_(self.uncertainty_step.bias)

    def features(self, fused: torch.Tensor) -> torch.Tensor:
        """(B, N, C) -> (B, C_last, N): the causal convolutions' output both heads read."""
        x = fused.transpose(1, 2)  # (B, C, N)
        for i in range(1, self.num_convs + 1):
            x = self.act(getattr(self, f"conv{i}")(F.pad(x, (self.kernel_size - 1, 0))))
        return x

    def forward_parts(self, fused: torch.Tensor,
                      step_log_var: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, N, C) -> the pose (B, N, 6) and, with a covariance head, its log-variances
        (B, N, 6) (else None). step_log_var (B, N): the camera steps' stated log-variances
        (covariance_input "features+step_log_var" only, where it is required)."""
        x = self.features(fused)
        pose = self.head(x).transpose(1, 2)
        if self.covariance != "diagonal":
            return pose, None
        log_var = self.uncertainty(x.detach())
        if self.reads_step_log_var:
            if step_log_var is None or step_log_var.shape != fused.shape[:2]:
                got = None if step_log_var is None else tuple(step_log_var.shape)
                raise ValueError(f"decoder.covariance_input 'features+step_log_var' needs gnss_cam_log_var "
                                 f"{tuple(fused.shape[:2])}, got {got}")
            log_var = log_var + self.uncertainty_step(step_log_var.to(x.dtype).unsqueeze(1))
        return pose, log_var.transpose(1, 2).clamp(LOG_VAR_MIN, LOG_VAR_MAX)

    def forward(self, fused: torch.Tensor) -> torch.Tensor:
        """The pose alone (the covariance head and its inputs are not needed)."""
        return self.head(self.features(fused)).transpose(1, 2)
