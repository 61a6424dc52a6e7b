"""GNSS encoder: per-pair GNSS displacements -> causal transformer features (docs/DESIGN.md section 3).

Input (B, N, 4): (dx, dy, dz, norm) of consecutive GNSS positions in ENU metres (about a
metre per pair at driving speed, so no input scaling). An outage pair is all zeros (see
CONVENTIONS.md); the model sees that as "no motion information", which is what it is.

    x = input_proj(gnss) + PE[:N]         (Linear 4 -> d_g, Vaswani sin/cos encoding)
    x = dropout(x)
    x = encoder(x, causal mask)           (nn.TransformerEncoder, post-LN, ReLU)

The position encoding is a fixed function, registered as a *non-persistent* buffer `pe`
(not in state_dict, so not in the safetensors file); the Rust side computes it:
    pe[n, 2i]   = sin(n * exp(-ln(10000) * 2i / d))
    pe[n, 2i+1] = cos(n * exp(-ln(10000) * 2i / d))
Position n is the pair index inside the window (0 .. N-1).

Weight names: gnss.input_proj.*, gnss.encoder.layers.{l}.self_attn.in_proj_weight, ...
(standard nn.TransformerEncoderLayer names), no final norm.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .layers import causal_mask, sinusoidal_position_encoding, transformer_encoder_layer

MAX_POSITIONS = 512  # longest sequence the buffer covers (windows have N = 10 pairs)


class GnssEncoder(nn.Module):
    """(B, N, 4) GNSS displacements -> (B, N, feature_dim), causal over N."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        super().__init__()
        gcfg = cfg["gnss"]
        self.feature_dim = int(gcfg["feature_dim"])
        self.input_proj = nn.Linear(4, self.feature_dim)
        self.register_buffer("pe", sinusoidal_position_encoding(MAX_POSITIONS, self.feature_dim), persistent=False)
        self.drop = nn.Dropout(float(gcfg["dropout"]))
        layer = transformer_encoder_layer(self.feature_dim, int(gcfg["heads"]), int(gcfg["ff_dim"]), float(gcfg["dropout"]))
        # enable_nested_tensor=False: no padding masks here, and the nested-tensor path
        # would only add a warning and a code path the Rust/ONNX versions don't have.
        self.encoder = nn.TransformerEncoder(layer, num_layers=int(gcfg["layers"]), enable_nested_tensor=False)

    def forward(self, gnss: torch.Tensor) -> torch.Tensor:
        if gnss.dim() != 3 or gnss.shape[-1] != 4:
            raise ValueError(f"gnss encoder expects (B, N, 4), got {tuple(gnss.shape)}")
        n = gnss.shape[1]
        x = self.input_proj(gnss) + self.pe[:n].unsqueeze(0)
        x = self.drop(x)
        return self.encoder(x, mask=causal_mask(n, gnss.device))
