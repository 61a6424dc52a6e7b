"""Blocks shared by the paper modules (the Python side of rust/dap-runtime/src/ops/).

Every paper module (visual, inertial, gnss, dta, bcf, decoder) builds from these, so one
flavour of each layer exists and the Rust runtime implements exactly that flavour:

    ConvNormAct                 Conv (1-D or 2-D, "same" padding) -> BatchNorm -> LeakyReLU -> Dropout
    MLP                         fc1 -> ReLU -> Dropout -> fc2
    transformer_encoder_layer   batch_first, post-LN, ReLU, LayerNorm eps 1e-5
    transformer_decoder_layer   the same flavour, with cross-attention
    attention                   nn.MultiheadAttention, batch_first
    causal_mask                 query k attends to keys <= k
    sinusoidal_position_encoding  Vaswani sin/cos table
    conv_out_size               output length of a "same"-padded conv

Attribute names inside the blocks (conv, bn, act, drop; fc1, fc2) are part of the weights
file's tensor names (docs/EXPORT.md): do not rename them.
"""

from __future__ import annotations

import math

import torch
from torch import nn

BN_EPS = 1e-5      # nn.BatchNorm default; written down for the Rust side
LN_EPS = 1e-5      # nn.LayerNorm / transformer-layer default
LEAKY_SLOPE = 0.1  # every LeakyReLU of the model (FlowNetS, the IMU CNN, the pose decoder)
ACTIVATION = "relu"  # transformer feed-forward activation


def conv_out_size(size: int, kernel: int, stride: int) -> int:
    """Output length of a conv with padding (kernel - 1) // 2 (floor division, as PyTorch)."""
    pad = (kernel - 1) // 2
    return (size + 2 * pad - kernel) // stride + 1


class ConvNormAct(nn.Module):
    """Conv (padding (k - 1) // 2) -> BatchNorm -> LeakyReLU(0.1) -> Dropout, 1-D or 2-D.

    The visual encoder's convs have no bias (BatchNorm follows); the inertial encoder's
    keep theirs, as in VIFT / Visual-Selective-VIO, so the weights files carry it.
    """

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int = 1, dropout: float = 0.0,
                 dims: int = 2, bias: bool = False) -> None:
        super().__init__()
        if dims not in (1, 2):
            raise ValueError(f"ConvNormAct supports 1-D and 2-D convs, got dims={dims}")
        conv = nn.Conv2d if dims == 2 else nn.Conv1d
        norm = nn.BatchNorm2d if dims == 2 else nn.BatchNorm1d
        self.conv = conv(c_in, c_out, kernel, stride=stride, padding=(kernel - 1) // 2, bias=bias)
        self.bn = norm(c_out, eps=BN_EPS)
        self.act = nn.LeakyReLU(LEAKY_SLOPE)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.act(self.bn(self.conv(x))))


class MLP(nn.Module):
    """fc1 -> ReLU -> Dropout -> fc2."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.act = nn.ReLU()
        self.drop = nn.Dropout(dropout)
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.drop(self.act(self.fc1(x))))


def transformer_encoder_layer(d_model: int, heads: int, ff_dim: int, dropout: float) -> nn.TransformerEncoderLayer:
    """The one encoder-layer flavour used everywhere: batch_first, post-LN, ReLU, eps 1e-5."""
    return nn.TransformerEncoderLayer(
        d_model, heads, dim_feedforward=ff_dim, dropout=dropout, activation=ACTIVATION,
        layer_norm_eps=LN_EPS, batch_first=True, norm_first=False,
    )


def transformer_decoder_layer(d_model: int, heads: int, ff_dim: int, dropout: float) -> nn.TransformerDecoderLayer:
    """The decoder-layer flavour (DTA): batch_first, post-LN, ReLU, eps 1e-5."""
    return nn.TransformerDecoderLayer(
        d_model, heads, dim_feedforward=ff_dim, dropout=dropout, activation=ACTIVATION,
        layer_norm_eps=LN_EPS, batch_first=True, norm_first=False,
    )


def attention(d_model: int, heads: int, dropout: float) -> nn.MultiheadAttention:
    """Multi-head attention on (B, L, D) tensors (BCF's cross-attentions)."""
    return nn.MultiheadAttention(d_model, heads, dropout=dropout, batch_first=True)


def causal_mask(n: int, device: torch.device | None = None) -> torch.Tensor:
    """(n, n) bool attention mask, True = may NOT attend: query k sees keys <= k only."""
    return torch.ones(n, n, dtype=torch.bool, device=device).triu(diagonal=1)


def sinusoidal_position_encoding(length: int, dim: int) -> torch.Tensor:
    """(length, dim) Vaswani et al. sin/cos table (float32):

    pe[n, 2i] = sin(n * exp(-ln(10000) * 2i / dim)), pe[n, 2i+1] = cos(same).
    """
    position = torch.arange(length, dtype=torch.float32).unsqueeze(1)
    div_term = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(length, dim, dtype=torch.float32)
    pe[:, 0::2] = torch.sin(position * div_term)
    pe[:, 1::2] = torch.cos(position * div_term)
    return pe
