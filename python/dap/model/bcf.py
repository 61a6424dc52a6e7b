"""Bi-level Cross-modal Fusion (BCF), docs/DESIGN.md section 3.

Inputs over the N pairs of a window: F_V (visual), F_Iv (inertial aligned by dta_v),
F_Ig (inertial aligned by dta_g), F_G (GNSS). All attention is causal over the pair axis
(query k attends to keys <= k).

    X'    = self_x(proj_x(F_X))                    X in {v, i_v, i_g, g}; Linear -> d_model,
                                                   then one post-LN TransformerEncoderLayer
    level 1 (fusion block "cross_ab, mlp_ab, norm_ab"):
    F_VI  = block_vi (Q = V',  KV = Iv')
    F_GI  = block_gi (Q = G',  KV = Ig')
    level 2:
    F_GIV = F_GI + cross_giv(Q = F_GI, KV = F_VI)
    F_VIG = F_VI + cross_vig(Q = F_VI, KV = F_GI)
    F_fuse = norm_fuse(mlp_fuse([F_GIV, F_VIG]))   -> fused_dim

A fusion block is docs/DESIGN.md's LN(MLP(CrossAttn(Q, KV))) with the residual connections of a
standard transformer block, so the query modality survives the cross-attention:

    h   = Q + drop(cross(Q, KV, KV, causal))
    out = norm(h + drop(mlp(h)))                   mlp = fc1 -> ReLU -> drop -> fc2

(the level-2 cross-attentions keep the residual too; mlp_fuse changes the width, so it
has none). d_model is a config choice (paper: 256, documented in models/paper.json).

Ours-VI (modalities "VI"): there is no GNSS; the "G" branch is a second visual branch:
proj_g takes F_V (visual width) and F_Ig is the dta_v-aligned inertial sequence. Module
names are the same in both variants; only proj_g's input width differs.

Weight names: bcf.proj_v.*, bcf.self_v.{self_attn,linear1,linear2,norm1,norm2}.*,
bcf.cross_vi.{in_proj_weight,in_proj_bias,out_proj.*}, bcf.mlp_vi.fc1.*, bcf.mlp_vi.fc2.*,
bcf.norm_vi.*, same for _gi, bcf.cross_giv.*, bcf.cross_vig.*, bcf.mlp_fuse.*, bcf.norm_fuse.*.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .layers import MLP, attention, causal_mask, transformer_encoder_layer


class BiLevelCrossModalFusion(nn.Module):
    """(F_V, F_Iv, F_Ig, F_G) each (B, N, *) -> F_fuse (B, N, fused_dim)."""

    def __init__(self, visual_dim: int, inertial_dim: int, gnss_dim: int, cfg: dict[str, Any]) -> None:
        super().__init__()
        bcfg = cfg["bcf"]
        d, heads, ff, p = int(bcfg["d_model"]), int(bcfg["heads"]), int(bcfg["ff_dim"]), float(bcfg["dropout"])
        self.fused_dim = int(bcfg["fused_dim"])
        g_dim = visual_dim if cfg["modalities"] == "VI" else gnss_dim
        self.proj_v = nn.Linear(visual_dim, d)
        self.proj_i_v = nn.Linear(inertial_dim, d)
        self.proj_i_g = nn.Linear(inertial_dim, d)
        self.proj_g = nn.Linear(g_dim, d)
        self.self_v = transformer_encoder_layer(d, heads, ff, p)
        self.self_i_v = transformer_encoder_layer(d, heads, ff, p)
        self.self_i_g = transformer_encoder_layer(d, heads, ff, p)
        self.self_g = transformer_encoder_layer(d, heads, ff, p)
        # level 1
        self.cross_vi = attention(d, heads, p)
        self.mlp_vi = MLP(d, ff, d, p)
        self.norm_vi = nn.LayerNorm(d)
        self.cross_gi = attention(d, heads, p)
        self.mlp_gi = MLP(d, ff, d, p)
        self.norm_gi = nn.LayerNorm(d)
        # level 2
        self.cross_giv = attention(d, heads, p)
        self.cross_vig = attention(d, heads, p)
        self.mlp_fuse = MLP(2 * d, ff, self.fused_dim, p)
        self.norm_fuse = nn.LayerNorm(self.fused_dim)
        self.drop = nn.Dropout(p)

    def _cross(self, attn: nn.MultiheadAttention, q: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """q + drop(attn(q, kv, kv)) with a causal mask."""
        out, _ = attn(q, kv, kv, attn_mask=mask, need_weights=False)
        return q + self.drop(out)

    def _block(self, attn: nn.MultiheadAttention, mlp: MLP, norm: nn.LayerNorm,
               q: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self._cross(attn, q, kv, mask)
        return norm(h + self.drop(mlp(h)))

    def forward(self, f_v: torch.Tensor, f_i_v: torch.Tensor, f_i_g: torch.Tensor, f_g: torch.Tensor) -> torch.Tensor:
        n = f_v.shape[1]
        mask = causal_mask(n, f_v.device)
        v = self.self_v(self.proj_v(f_v), src_mask=mask)
        i_v = self.self_i_v(self.proj_i_v(f_i_v), src_mask=mask)
        i_g = self.self_i_g(self.proj_i_g(f_i_g), src_mask=mask)
        g = self.self_g(self.proj_g(f_g), src_mask=mask)
        f_vi = self._block(self.cross_vi, self.mlp_vi, self.norm_vi, v, i_v, mask)
        f_gi = self._block(self.cross_gi, self.mlp_gi, self.norm_gi, g, i_g, mask)
        f_giv = self._cross(self.cross_giv, f_gi, f_vi, mask)
        f_vig = self._cross(self.cross_vig, f_vi, f_gi, mask)
        return self.norm_fuse(self.mlp_fuse(torch.cat([f_giv, f_vig], dim=-1)))
