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

dta.score "rotation" (this project's DTA; "cosine" above is the paper's): the target is a
physical quantity instead of a learned embedding. A small head regresses the pair's
camera-frame rotation vector from its visual feature,

    v_k   = rotation_head(F_V(k)) / ROTATION_HEAD_SCALE            (3,) radians
    sim_j = -|ROTATION_HEAD_SCALE (g_kj - v_k)|^2                  g_kj: candidate j's
                                                                   integrated gyro (motion_prior)

(a log-likelihood up to scale: the squared error in centiradians), supervised by the
ground-truth relative rotation (losses.visual_rotation_loss). One pair barely separates
nearby shifts under smooth motion, but a constant offset is visible in every turn, so
the scores are accumulated over time (dta.context). No dta_g with this score: the GNSS
carries no rotation at the scale of a pair, and one selection serves both branches.
Weight names: dta_v.rotation_head.{0,2}.{weight,bias} (Linear, ReLU, Linear).

dta.context "stream": the score of a candidate at pair k is the decayed running mean of
its pair scores over every pair of the stream so far (weight (1 - 1/memory_pairs)^age;
stream_context). One forward call over a window treats the window as the whole stream;
the evaluator and the Rust stream engine carry the sums from one window to the next.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from .layers import transformer_decoder_layer

MASK_VALUE = -1e9  # logit of an invalid candidate: exp() underflows to exactly 0
# The rotation head predicts centiradians: per-pair rotations are O(0.01) rad, so its
# outputs and the squared-error scores are O(1).
ROTATION_HEAD_SCALE = 100.0
COS_EPS = 1e-8
ALIGN_MODES = ("gumbel", "softmax", "hard")


class Alignment(NamedTuple):
    aligned: torch.Tensor  # (B, N, D_I) selected / mixed inertial feature
    sim: torch.Tensor      # (B, N, J) pair scores, unmasked (mask in the loss): cosine similarities
    #                        (dta.score 'cosine') or -|100 (g - v)|^2 ('rotation'); see the module doc for the context
    shift: torch.Tensor    # (B, N) int64 argmax of the masked logits (candidate index)
    weights: torch.Tensor  # (B, N, J) selection weights: one-hot (hard) or the soft P


CONTEXTS = ("pair", "window", "stream")
SCORES = ("cosine", "rotation")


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
        self.score = str(dcfg.get("score", "cosine"))
        self.memory_pairs = int(dcfg.get("memory_pairs", 0))
        # training only: the rotation head also learns every pair played backwards
        self.reversed_pairs = bool(dcfg.get("reversed_pairs", False))
        if self.context not in CONTEXTS:
            raise ValueError(f"dta.context must be one of {CONTEXTS}, got {self.context!r}")
        if self.score not in SCORES:
            raise ValueError(f"dta.score must be one of {SCORES}, got {self.score!r}")
        if self.context == "stream" and self.memory_pairs < 1:
            raise ValueError("dta.context 'stream' needs dta.memory_pairs >= 1")
        if self.score == "rotation":
            self.rotation_head = nn.Sequential(nn.Linear(target_dim, latent), nn.ReLU(), nn.Linear(latent, 3))
            return
        self.target_proj = nn.Linear(target_dim, latent)
        self.ref_proj = nn.Linear(ref_dim, latent)
        layer = transformer_decoder_layer(latent, int(dcfg["heads"]), int(dcfg["ff_dim"]), float(dcfg["dropout"]))
        self.decoder = nn.TransformerDecoder(layer, num_layers=int(dcfg["layers"]))

    def similarity(self, target: torch.Tensor, refs: torch.Tensor, valid: torch.Tensor | None,
                   rotvecs: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, D_t), (B, N, J, D_I), (B, N, J) bool -> similarity (B, N, J), with the
        context applied (the window is the whole stream here)."""
        return self.apply_context(self.pair_similarity(target, refs, valid, rotvecs), valid)

    def apply_context(self, sim: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """Per-pair scores -> the scores the selection uses (dta.context)."""
        if self.context == "window":
            return window_context(sim, valid)
        if self.context == "stream":
            return stream_context(sim, valid, self.memory_pairs)[0]
        return sim

    def visual_rotation(self, target: torch.Tensor) -> torch.Tensor:
        """(B, N, D_V) visual features -> (B, N, 3) the rotation head's camera-frame rotation
        vectors in radians (dta.score "rotation")."""
        return self.rotation_head(target) / ROTATION_HEAD_SCALE

    def pair_similarity(self, target: torch.Tensor, refs: torch.Tensor, valid: torch.Tensor | None,
                        rotvecs: torch.Tensor | None = None) -> torch.Tensor:
        """Each pair scored alone: (B, N, D_t), (B, N, J, D_I), (B, N, J) -> (B, N, J) scores
        (a pair's value is the same in every window that holds it). rotvecs (B, N, J, 3)
        float64: the candidates' integrated gyro, needed by dta.score "rotation"."""
        if self.score == "rotation":
            if rotvecs is None:
                raise ValueError("dta.score 'rotation' needs the candidates' gyro rotation vectors")
            return rotation_scores(self.visual_rotation(target), rotvecs)
        b, n, j, _ = refs.shape
        q = self.target_proj(target).reshape(b * n, 1, -1)
        mem = self.ref_proj(refs).reshape(b * n, j, -1)
        pad = None
        if valid is not None:
            pad = ~_guard_valid(valid).reshape(b * n, j)
        out = self.decoder(q, mem, memory_key_padding_mask=pad)  # (B*N, 1, D_l)
        return cosine_similarity(out, mem).reshape(b, n, j)

    def logits(self, sim: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """Selection logits: sim / tau, MASK_VALUE where a candidate is invalid."""
        logits = sim / self.tau
        if valid is not None:
            logits = logits.masked_fill(~_guard_valid(valid), MASK_VALUE)
        return logits

    def choose(self, sim: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        """The hard choice: argmax of the masked logits (first maximum on ties), int64."""
        return torch.argmax(self.logits(sim, valid), dim=-1)

    def select(self, sim: torch.Tensor, refs: torch.Tensor, valid: torch.Tensor | None, mode: str) -> Alignment:
        """Turn similarities into an aligned feature (see module doc for the modes)."""
        logits = self.logits(sim, valid)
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
                mode: str | None = None, pair_sim: torch.Tensor | None = None,
                rotvecs: torch.Tensor | None = None, context_sim: torch.Tensor | None = None) -> Alignment:
        """target (B, N, D_t), refs (B, N, J, D_I), valid (B, N, J) bool or None.

        mode None = "gumbel" in training, "hard" in eval. pair_sim: precomputed
        pair_similarity (B, N, J) (then target is not used); context_sim: precomputed
        scores with the context already applied (a stream's, carried across windows).
        rotvecs: candidate gyro rotation vectors (dta.score "rotation").
        """
        if mode is None:
            mode = "gumbel" if self.training else "hard"
        if context_sim is not None:
            sim = context_sim
        elif pair_sim is None:
            sim = self.similarity(target, refs, valid, rotvecs)
        else:
            sim = self.apply_context(pair_sim, valid)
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


def rotation_scores(visual_rotation: torch.Tensor, rotvecs: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) visual rotation vectors, (B, N, J, 3) float64 candidate gyro rotation
    vectors -> (B, N, J) float32 scores -|ROTATION_HEAD_SCALE (g - v)|^2 (float64 inside)."""
    diff = ROTATION_HEAD_SCALE * (rotvecs - visual_rotation.to(torch.float64)[:, :, None])
    return -(diff * diff).sum(-1).to(torch.float32)


def stream_context(sim: torch.Tensor, valid: torch.Tensor | None, memory_pairs: int,
                   state: tuple[torch.Tensor, torch.Tensor] | None = None
                   ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """(B, N, J) per-pair scores -> their decayed causal running mean over the stream.

    With g = 1 - 1/memory_pairs, per candidate: S_k = g S_(k-1) + ok_k s_k,
    C_k = g C_(k-1) + ok_k, score_k = S_k / C_k (0 while C_k = 0), in float64, rounded to
    float32. ok_k: the candidate is valid at pair k (guarded like the logits). A constant
    IMU offset is then judged on the last ~memory_pairs pairs of the whole drive, and an
    offset that drifts is followed. `state` (S, C), each (B, J) float64, continues a
    stream; the returned state continues after pair N-1.
    """
    b, n, j = sim.shape
    gamma = 1.0 - 1.0 / float(memory_pairs)
    ok = torch.ones_like(sim, dtype=torch.float64) if valid is None else _guard_valid(valid).to(torch.float64)
    s64 = sim.to(torch.float64) * ok
    if state is None:
        total = torch.zeros(b, j, dtype=torch.float64, device=sim.device)
        count = torch.zeros(b, j, dtype=torch.float64, device=sim.device)
    else:
        total, count = state
    out = []
    for k in range(n):
        total = gamma * total + s64[:, k]
        count = gamma * count + ok[:, k]
        out.append(torch.where(count > 0, total / torch.where(count > 0, count, torch.ones_like(count)),
                               torch.zeros_like(total)))
    return torch.stack(out, 1).to(torch.float32), (total, count)


def _guard_valid(valid: torch.Tensor) -> torch.Tensor:
    """Rows with no valid candidate become all-valid (avoids NaN; never happens in data)."""
    return valid | ~valid.any(dim=-1, keepdim=True)
