"""Visual encoder: FlowNetS-style convolutions over two stacked frames (docs/DESIGN.md section 3).

Input (B*, 6, H, W): frames k and k+1 stacked on channels, pixels in [0, 1]; the
encoder subtracts 0.5 itself so every caller (trainer, ONNX, Rust) feeds to_tensor()
images. Nine named conv blocks (conv1 .. conv6, FlowNetS names) each
Conv2d(bias=False) -> BatchNorm2d -> LeakyReLU(0.1) -> Dropout, then a flatten in C-order
(c, y, x) and a Linear to feature_dim.

Weight names: visual.conv1.conv.weight, visual.conv1.bn.{weight,bias,running_mean,
running_var,num_batches_tracked}, ..., visual.fc.{weight,bias}.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from ..config import VISUAL_LAYOUT
from .layers import ConvNormAct, conv_out_size


def visual_feature_map_size(height: int, width: int) -> tuple[int, int]:
    """Spatial size of conv6's output for an (H, W) input (paper 256x512 -> 4x8)."""
    for _, k, s in VISUAL_LAYOUT:
        height, width = conv_out_size(height, k, s), conv_out_size(width, k, s)
    return height, width


class VisualEncoder(nn.Module):
    """(B*, 6, H, W) stacked frame pair in [0, 1] -> (B*, feature_dim)."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        super().__init__()
        vcfg = cfg["visual"]
        channels: list[int] = list(vcfg["channels"])
        assert len(channels) == len(VISUAL_LAYOUT), "visual.channels needs one width per conv"
        self.image_height = int(cfg["image_height"])
        self.image_width = int(cfg["image_width"])
        self.feature_dim = int(vcfg["feature_dim"])
        c_in = 6
        for (name, k, s), c_out in zip(VISUAL_LAYOUT, channels):
            # setattr keeps the FlowNetS names as direct children (visual.conv3_1...).
            self.add_module(name, ConvNormAct(c_in, c_out, k, s, float(vcfg["dropout"])))
            c_in = c_out
        fh, fw = visual_feature_map_size(self.image_height, self.image_width)
        self.flat_dim = c_in * fh * fw
        self.fc = nn.Linear(self.flat_dim, self.feature_dim)

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        if pair.shape[-3:] != (6, self.image_height, self.image_width):
            raise ValueError(f"visual encoder expects (B, 6, {self.image_height}, {self.image_width}), "
                             f"got {tuple(pair.shape)}")
        x = pair - 0.5
        for name, _, _ in VISUAL_LAYOUT:
            x = getattr(self, name)(x)
        return self.fc(torch.flatten(x, 1))
