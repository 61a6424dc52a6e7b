"""GNSS encoder: per-pair GNSS displacements -> causal transformer features (DESIGN.md 3).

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

import math
from typing import Any

import torch
from torch import nn

MAX_POSITIONS = 512  # longest sequence the buffer covers (windows have N = 10 pairs)


def causal_mask(n: int, device: torch.device | None = None) -> torch.Tensor:
    """(n, n) bool attention mask, True = may NOT attend: query k sees keys <= k only."""
    return torch.ones(n, n, dtype=torch.bool, device=device).triu(diagonal=1)


def sinusoidal_position_encoding(length: int, dim: int) -> torch.Tensor:
    """(length, dim) Vaswani et al. sin/cos table (float32)."""
    position = torch.arange(length, dtype=torch.float32).unsqueeze(1)
    div_term = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(length, dim, dtype=torch.float32)
    pe[:, 0::2] = torch.sin(position * div_term)
    pe[:, 1::2] = torch.cos(position * div_term)
    return pe


def transformer_encoder_layer(d_model: int, heads: int, ff_dim: int, dropout: float) -> nn.TransformerEncoderLayer:
    """The one encoder-layer flavour used everywhere: batch_first, post-LN, ReLU, eps 1e-5."""
    return nn.TransformerEncoderLayer(
        d_model, heads, dim_feedforward=ff_dim, dropout=dropout, activation="relu",
        layer_norm_eps=1e-5, batch_first=True, norm_first=False,
    )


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
