"""Deep Temporal Alignment (DTA): pick the IMU window that matches a target feature.

For every frame pair k the inertial encoder gives J candidate features F_I(k, j), one per
candidate shift (CONVENTIONS.md: index i = shift offset_min + i). DTA scores them against
a target feature of the same pair (visual for `dta_v`, GNSS for `dta_g`):

    q   = target_proj(F_tgt(k))                      (1, D_l)   query: one token per pair
    m_j = ref_proj(F_I(k, j))                        (J, D_l)   memory: the J candidates
    F_out = decoder(q, m, memory_key_padding_mask = ~valid)      nn.TransformerDecoder
    sim_j = cos(F_out, m_j)                          (J,)       raw similarity (loss)
    logit_j = sim_j / tau, or -1e9 where the candidate is invalid

and then selects:

    "gumbel"  (training default): P = gumbel_softmax(logit), i.e. softmax(logit + g),
              g ~ Gumbel(0, 1) (F.gumbel_softmax with its own temperature 1, hard=False);
              F_align = sum_j P_j F_I(k, j)  (un-projected features)
    "softmax" (deterministic soft selection, for tests / evaluation of the soft path):
              P = softmax(logit)
    "hard"    (eval default, ONNX, Rust): i* = argmax_j logit_j, F_align = F_I(k, i*);
              ties go to the lowest index (torch.argmax / ONNX ArgMax return the first
              maximum).

Every pair is aligned independently (query length 1, memory = that pair's candidates),
so DTA is trivially causal over the pair axis. The memory carries no position encoding:
the decoder summarises the candidate set, and the per-candidate similarity is what
orders them. Cosine: a / max(|a|, 1e-8) . b / max(|b|, 1e-8) (F.normalize, eps 1e-8).

If a row of `valid` is all False (never the case for windows built per CONVENTIONS.md,
where the true shift is always valid) it is treated as all True, so nothing becomes NaN.

Weight names: dta_v.target_proj.*, dta_v.ref_proj.*, dta_v.decoder.layers.{l}.{self_attn,
multihead_attn, linear1, linear2, norm1, norm2, norm3}.* (standard names), no final norm.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from .layers import transformer_decoder_layer

MASK_VALUE = -1e9  # logit of an invalid candidate: exp() underflows to exactly 0
COS_EPS = 1e-8
ALIGN_MODES = ("gumbel", "softmax", "hard")


class Alignment(NamedTuple):
    aligned: torch.Tensor  # (B, N, D_I) selected / mixed inertial feature
    sim: torch.Tensor      # (B, N, J) raw cosine similarity (unmasked; mask in the loss)
    shift: torch.Tensor    # (B, N) int64 argmax of the masked logits (candidate index)
    weights: torch.Tensor  # (B, N, J) selection weights: one-hot (hard) or the soft P


CONTEXTS = ("pair", "window")


def cosine_similarity(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cosine along the last dim with the eps convention above (broadcasting)."""
    return (F.normalize(a, dim=-1, eps=COS_EPS) * F.normalize(b, dim=-1, eps=COS_EPS)).sum(-1)


class DeepTemporalAlignment(nn.Module):
    """Score J candidate inertial features against a target feature per pair; select one."""

    def __init__(self, target_dim: int, ref_dim: int, cfg: dict[str, Any]) -> None:
        super().__init__()
        dcfg = cfg["dta"]
        latent = int(dcfg["latent_dim"])
        self.tau = float(dcfg["tau"])
        self.context = str(dcfg.get("context", "pair"))
        if self.context not in CONTEXTS:
            raise ValueError(f"dta.context must be one of {CONTEXTS}, got {self.context!r}")
        self.target_proj = nn.Linear(target_dim, latent)
        self.ref_proj = nn.Linear(ref_dim, latent)
        layer = transformer_decoder_layer(latent, int(dcfg["heads"]), int(dcfg["ff_dim"]), float(dcfg["dropout"]))
        self.decoder = nn.TransformerDecoder(layer, num_layers=int(dcfg["layers"]))

    def similarity(self, target: torch.Tensor, refs: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """(B, N, D_t), (B, N, J, D_I), (B, N, J) bool -> similarity (B, N, J), with the
        window context applied when dta.context is "window"."""
        sim = self.pair_similarity(target, refs, valid)
        return window_context(sim, valid) if self.context == "window" else sim

    def pair_similarity(self, target: torch.Tensor, refs: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """Each pair scored alone: (B, N, D_t), (B, N, J, D_I), (B, N, J) -> (B, N, J) cosines
        (a pair's value is the same in every window that holds it)."""
        b, n, j, _ = refs.shape
        q = self.target_proj(target).reshape(b * n, 1, -1)
        mem = self.ref_proj(refs).reshape(b * n, j, -1)
        pad = None
        if valid is not None:
            pad = ~_guard_valid(valid).reshape(b * n, j)
        out = self.decoder(q, mem, memory_key_padding_mask=pad)  # (B*N, 1, D_l)
        return cosine_similarity(out, mem).reshape(b, n, j)

    def select(self, sim: torch.Tensor, refs: torch.Tensor, valid: torch.Tensor | None, mode: str) -> Alignment:
        """Turn similarities into an aligned feature (see module doc for the modes)."""
        logits = sim / self.tau
        if valid is not None:
            logits = logits.masked_fill(~_guard_valid(valid), MASK_VALUE)
        shift = torch.argmax(logits, dim=-1)  # first maximum on ties
        if mode == "hard":
            idx = shift[..., None, None].expand(-1, -1, 1, refs.shape[-1])
            aligned = torch.gather(refs, 2, idx).squeeze(2)
            p = torch.nn.functional.one_hot(shift, refs.shape[2]).to(refs.dtype)
        elif mode in ("gumbel", "softmax"):
            if mode == "gumbel":
                p = F.gumbel_softmax(logits, tau=1.0, hard=False, dim=-1)
            else:
                p = torch.softmax(logits, dim=-1)
            aligned = torch.einsum("bnj,bnjd->bnd", p, refs)
        else:
            raise ValueError(f"unknown alignment mode {mode!r}; expected one of {ALIGN_MODES}")
        return Alignment(aligned, sim, shift, p)

    def forward(self, target: torch.Tensor, refs: torch.Tensor, valid: torch.Tensor | None = None,
                mode: str | None = None, pair_sim: torch.Tensor | None = None) -> Alignment:
        """target (B, N, D_t), refs (B, N, J, D_I), valid (B, N, J) bool or None.

        mode None = "gumbel" in training, "hard" in eval. pair_sim: precomputed
        pair_similarity (B, N, J) (then target is not used).
        """
        if mode is None:
            mode = "gumbel" if self.training else "hard"
        if pair_sim is None:
            sim = self.similarity(target, refs, valid)
        else:
            sim = window_context(pair_sim, valid) if self.context == "window" else pair_sim
        return self.select(sim, refs, valid, mode)


def window_context(sim: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """(B, N, J) per-pair similarities -> their causal running mean over the pairs.

    The IMU delay is one constant for a whole window, while one 0.1 s pair under smooth
    motion hardly tells nearby shifts apart; averaging pairs 0..k gives pair k the
    evidence of the window so far (still causal: pair k sees pairs <= k only). With
    `valid` (B, N, J) a candidate's mean runs over the pairs where it is valid only (an
    invalid window's contents are edge-clamped filler and must not count); 0 where it
    has not been valid yet.
    """
    if valid is None:
        count = torch.arange(1, sim.shape[1] + 1, dtype=sim.dtype, device=sim.device)
        return torch.cumsum(sim, dim=1) / count[None, :, None]
    ok = _guard_valid(valid).to(sim.dtype)
    total = torch.cumsum(sim * ok, dim=1)
    count = torch.cumsum(ok, dim=1)
    return total / count.clamp(min=1.0)


def _guard_valid(valid: torch.Tensor) -> torch.Tensor:
    """Rows with no valid candidate become all-valid (avoids NaN; never happens in data)."""
    return valid | ~valid.any(dim=-1, keepdim=True)
