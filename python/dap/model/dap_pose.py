"""DAP-Pose: visual + inertial + GNSS encoders, two DTAs, BCF and a causal pose decoder.

    images (B, S, 3, H, W) in [0, 1]   --pairs (k, k+1) on channels-->  visual   (B, N, D_V)
    imu    (B, N, J, 11, 6)            --every candidate window-->      inertial (B, N, J, D_I)
    gnss   (B, N, 4)                   --causal transformer-->          gnss     (B, N, D_G)
    dta_v(visual, inertial)  -> align_v (B, N, D_I), sim_v (B, N, J), shift_v (B, N)
    dta_g(gnss,   inertial)  -> align_g, sim_g, shift_g
    bcf(visual, align_v, align_g, gnss) -> fused (B, N, fused_dim)
    decoder(fused) + prior(imu, pair_dt, DTA selection, gnss) -> pose (B, N, 6) = (rx, ry, rz, tx, ty, tz)

The motion prior (motion_prior.py; config section "prior", absent = off) is the
learning-free pose from the gyro and GNSS; with it on, the decoder learns a residual.

Output dict (CONVENTIONS.md "Model outputs"): pose always; sim_v/sim_g the DTA's candidate
scores (cosine similarities with dta.score "cosine"; with "rotation", as shipped, negative
squared gyro-vs-visual rotation errors, the stream context applied) and shift_v/shift_g
argmax candidate indices (int64) when use_dta is on and
the branch exists. sim_* are NOT masked: the alignment loss must ignore invalid
candidates itself (imu_valid). shift_* are returned in training mode too (argmax of the
masked logits, handy for metrics); in eval mode they are the selections actually used.

Variants:
- use_dta False: no dta_v / dta_g modules; both branches use the shift-0 candidate
  (index -offset_min), and only that candidate is encoded. `imu` may then also be given
  with J = 1 (just the shift-0 window).
- modalities "VI" (Ours-VI): no gnss / dta_g modules; BCF's G branch takes the visual
  features (through its own proj_g) and the dta_v-aligned inertial sequence; the gnss
  argument is ignored and may be None.

return_intermediates=True adds: visual, inertial ((B, N, J, D_I), or (B, N, 1, D_I) with
use_dta off), gnss (VIG only), align_v, align_g (VIG only), fused. These are what the
Rust parity suite and the stream runtime compare.

Causality: pose of pair k depends only on frames <= k+1, imu[:, :k+1], gnss[:, :k+1]
(all sequence attention masked, decoder left-padded, DTA per pair). BatchNorm in eval
mode keeps that; in training mode batch statistics couple all samples, as usual.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from dap import geometry

from ..config import STEP_LOG_VAR_INPUT, load_config, n_candidates, validate_config, zero_shift_index
from ..ins import WINDOW_STEP_LOG_VAR
from ..timing import nominal_pair_dt
from .bcf import BiLevelCrossModalFusion
from .decoder import PoseDecoder
from .dta import Alignment, DeepTemporalAlignment
from .gnss import GnssEncoder
from .inertial import InertialEncoder
from .motion_prior import MotionPrior, candidate_rotvecs, selected_rotvecs
from .visual import VisualEncoder


class DAPPose(nn.Module):
    def __init__(self, cfg: dict[str, Any]) -> None:
        super().__init__()
        validate_config(cfg)
        self.config: dict[str, Any] = copy.deepcopy(cfg)
        self.use_dta = bool(cfg["use_dta"])
        self.modalities = str(cfg["modalities"])
        self.has_gnss = self.modalities == "VIG"
        self.num_candidates = n_candidates(cfg)
        self.zero_index = zero_shift_index(cfg)

        self.visual = VisualEncoder(cfg)
        self.inertial = InertialEncoder(cfg)
        d_v, d_i = self.visual.feature_dim, self.inertial.feature_dim
        d_g = int(cfg["gnss"]["feature_dim"])
        if self.has_gnss:
            self.gnss = GnssEncoder(cfg)
        # dta.score "rotation": one DTA, scored by the visual rotation against the gyro
        self.dta_score = str(cfg["dta"].get("score", "cosine"))
        self.has_dta_g = self.use_dta and self.has_gnss and self.dta_score == "cosine"
        if self.use_dta:
            self.dta_v = DeepTemporalAlignment(d_v, d_i, cfg)
            if self.has_dta_g:
                self.dta_g = DeepTemporalAlignment(d_g, d_i, cfg)
        self.bcf = BiLevelCrossModalFusion(d_v, d_i, d_g, cfg)
        self.decoder = PoseDecoder(self.bcf.fused_dim, cfg)
        self.prior = MotionPrior(cfg)
        if self.prior.translation == "gnss_step":
            # The stream's orientation that turns GNSS steps into camera frames is composed
            # from the rotation prior of each pair's own candidate choice (dap.evaluate).
            if self.prior.rotation != "gyro":
                raise ValueError("prior.translation 'gnss_step' needs prior.rotation 'gyro'")
            if self.use_dta and str(cfg["dta"].get("context", "pair")) == "window":
                raise ValueError("prior.translation 'gnss_step' needs per-pair DTA choices: dta.context 'pair' or 'stream'")
        if self.prior.enabled:
            # The decoder starts as a zero residual: the untrained model is the prior.
            nn.init.zeros_(self.decoder.head.weight)
            nn.init.zeros_(self.decoder.head.bias)

    @classmethod
    def from_config(cls, name_or_path: str) -> "DAPPose":
        """DAPPose.from_config("tiny") or a path to a config JSON."""
        return cls(load_config(name_or_path))

    # --- stages, usable one by one (parity tests, stream runtime) ----------------------

    def encode_visual(self, images: torch.Tensor) -> torch.Tensor:
        """(B, S, 3, H, W) frames in [0, 1] -> (B, S-1, D_V); pair k = [frame k RGB, frame k+1 RGB]."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, S, 3, H, W), got {tuple(images.shape)}")
        b, s = images.shape[:2]
        pairs = torch.cat([images[:, :-1], images[:, 1:]], dim=2)  # (B, N, 6, H, W)
        feats = self.visual(pairs.reshape(b * (s - 1), *pairs.shape[2:]))
        return feats.reshape(b, s - 1, -1)

    def encode_visual_pairs(self, pairs: torch.Tensor) -> torch.Tensor:
        """(B, N, 6, H, W) pre-stacked pairs -> (B, N, D_V) (a stream encodes one new pair at a time)."""
        b, n = pairs.shape[:2]
        return self.visual(pairs.reshape(b * n, *pairs.shape[2:])).reshape(b, n, -1)

    def encode_inertial(self, imu: torch.Tensor) -> torch.Tensor:
        """(B, N, J, 11, 6) candidate windows -> (B, N, J, D_I)."""
        if imu.dim() != 5:
            raise ValueError(f"imu must be (B, N, J, L, 6), got {tuple(imu.shape)}")
        return self.inertial(imu)

    def encode_gnss(self, gnss: torch.Tensor) -> torch.Tensor:
        """(B, N, 4) -> (B, N, D_G) (VIG only)."""
        if not self.has_gnss:
            raise RuntimeError("this model has no GNSS branch (modalities 'VI')")
        return self.gnss(gnss)

    @property
    def gnss_in_camera_frame(self) -> bool:
        """The GNSS encoder reads camera-frame steps (config gnss.frame "camera")."""
        return self.has_gnss and self.config["gnss"].get("frame", "enu") == "camera"

    def gnss_encoder_input(self, gnss: torch.Tensor, gnss_cam: torch.Tensor | None) -> torch.Tensor:
        """What encode_gnss reads (B, N, 4): the GNSS rows as given (gnss.frame "enu"), or
        (cx, cy, cz, |c|) of the camera-frame steps gnss_cam, zero on pairs without a fix
        (rows with norm 0), where the prior holds an older step (gnss.frame "camera")."""
        if not self.gnss_in_camera_frame:
            return gnss
        if gnss_cam is None:
            raise ValueError("gnss.frame 'camera' needs the camera-frame GNSS steps")
        valid = (gnss[..., 3:4] > 0).to(gnss_cam.dtype)
        cam = gnss_cam * valid
        return torch.cat([cam, torch.linalg.vector_norm(cam, dim=-1, keepdim=True)], dim=-1)

    def shift0_imu(self, imu: torch.Tensor) -> torch.Tensor:
        """The shift-0 candidate windows (B, N, 1, L, 6) (imu with J candidates or J = 1)."""
        j = imu.shape[2]
        if j == 1:
            return imu
        if j != self.num_candidates:
            raise ValueError(f"imu has {j} candidates, config expects {self.num_candidates} (or 1)")
        return imu[:, :, self.zero_index:self.zero_index + 1]

    def align(self, f_v: torch.Tensor, f_i: torch.Tensor, f_g: torch.Tensor | None,
              imu_valid: torch.Tensor | None = None, mode: str | None = None,
              pair_sim_v: torch.Tensor | None = None, rotvecs: torch.Tensor | None = None,
              context_sim_v: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """DTA on both branches: -> align_v, align_g, and (use_dta) sim_*, shift_*.

        f_i is (B, N, J, D_I) with use_dta, else (B, N, 1, D_I). mode: see dta.py.
        pair_sim_v: dta_v's per-pair similarities when already computed (a stream / the
        cached evaluator scores each pair once); context_sim_v: with the context applied
        (a stream's scores carried across windows). rotvecs: the candidates' gyro
        rotation vectors (B, N, J, 3) (dta.score "rotation").
        In the VI variant, and with one rotation-scored DTA, align_g is align_v.
        """
        out: dict[str, torch.Tensor] = {}
        if not self.use_dta:
            out["align_v"] = f_i[:, :, 0]
            out["align_g"] = out["align_v"]
            return out
        if f_i.shape[2] != self.num_candidates:
            raise ValueError(f"inertial features have {f_i.shape[2]} candidates, expected {self.num_candidates}")
        av: Alignment = self.dta_v(f_v, f_i, imu_valid, mode, pair_sim=pair_sim_v, rotvecs=rotvecs,
                                   context_sim=context_sim_v)
        out.update(align_v=av.aligned, sim_v=av.sim, shift_v=av.shift, weights_v=av.weights)
        if self.has_dta_g:
            assert f_g is not None
            ag: Alignment = self.dta_g(f_g, f_i, imu_valid, mode)
            out.update(align_g=ag.aligned, sim_g=ag.sim, shift_g=ag.shift)
        else:
            out["align_g"] = av.aligned
        return out

    def fuse(self, f_v: torch.Tensor, align_v: torch.Tensor, align_g: torch.Tensor,
             f_g: torch.Tensor | None) -> torch.Tensor:
        """BCF -> (B, N, fused_dim). In the VI variant the G branch gets f_v."""
        return self.bcf(f_v, align_v, align_g, f_g if self.has_gnss else f_v)

    def decode(self, fused: torch.Tensor) -> torch.Tensor:
        """(B, N, fused_dim) -> (B, N, 6); with the prior on, the residual (scaled per
        channel by prior.residual_scale)."""
        return self._residual_scaled(self.decoder(fused))

    def _residual_scaled(self, out: torch.Tensor) -> torch.Tensor:
        if self.prior.enabled and self.prior.residual_scale != (1.0,) * 6:
            out = out * torch.tensor(self.prior.residual_scale, dtype=out.dtype, device=out.device)
        return out

    def decode_parts(self, fused: torch.Tensor,
                     gnss_cam_log_var: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """decode's output and the decoder's log-variances (B, N, 6) of the final pose's
        error (decoder.covariance "diagonal"; else None). gnss_cam_log_var (B, N): the camera
        steps' stated log-variances, which decoder.covariance_input "features+step_log_var"
        reads."""
        out, log_var = self.decoder.forward_parts(fused, gnss_cam_log_var)
        return self._residual_scaled(out), log_var

    def default_pair_dt(self, b: int, n: int, device: torch.device | str = "cpu") -> torch.Tensor:
        """Nominal frame intervals (B, N): imu_per_frame IMU samples (dap.timing.nominal_pair_dt)."""
        return torch.full((b, n), nominal_pair_dt(self.config["imu_per_frame"]), dtype=torch.float32, device=device)

    @property
    def needs_rotvecs(self) -> bool:
        """The candidates' gyro rotation vectors are used (rotation prior or rotation DTA)."""
        return self.prior.rotation != "none" or (self.use_dta and self.dta_score == "rotation")

    def prior_rotvecs(self, imu: torch.Tensor, pair_dt: torch.Tensor) -> torch.Tensor | None:
        """Per-candidate gyro rotation vectors (B, N, J or 1, 3) float64, or None when
        neither the rotation prior nor a rotation DTA uses them (a stream computes them
        once per pair)."""
        if not self.needs_rotvecs:
            return None
        return candidate_rotvecs(imu if self.use_dta else self.shift0_imu(imu), pair_dt)

    def prior_from_rotvecs(self, rotvecs: torch.Tensor | None, weights: torch.Tensor | None,
                           gnss: torch.Tensor | None, gnss_cam: torch.Tensor | None = None) -> torch.Tensor:
        """Motion prior (B, N, 6) from prior_rotvecs, the dta_v selection weights (B, N, J)
        (None without DTA: the shift-0 candidate), the GNSS input and (prior translation
        "gnss_step") the camera-frame GNSS steps."""
        if self.prior.rotation == "none":
            rotvecs = None
        return self.prior(rotvecs, weights if self.use_dta else None, gnss if self.has_gnss else None, gnss_cam)

    def prior_pose(self, imu: torch.Tensor, pair_dt: torch.Tensor, weights: torch.Tensor | None,
                   gnss: torch.Tensor | None, gnss_cam: torch.Tensor | None = None) -> torch.Tensor:
        """Motion prior (B, N, 6) from the raw inputs (imu as given to forward)."""
        return self.prior_from_rotvecs(self.prior_rotvecs(imu, pair_dt), weights, gnss, gnss_cam)

    def window_gnss_cam(self, rotvecs: torch.Tensor, weights: torch.Tensor | None, gnss: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) camera-frame GNSS steps of windows that are streams of their own
        (dap.geometry.GnssFrame from identity at the window's first frame), oriented by the
        rotation prior's selected rotations; a GNSS row with norm 0 is an outage. No
        gradient flows through them (an input, as the evaluator's are)."""
        with torch.no_grad():
            phi = selected_rotvecs(rotvecs, weights if self.use_dta else None)
            rotations = geometry.so3_exp(phi.to(torch.float64)).cpu().numpy()
            rows = gnss.detach().to(torch.float64).cpu().numpy()
            cam = np.stack([geometry.gnss_camera_steps(rotations[b], rows[b, :, :3], rows[b, :, 3] > 0)
                            for b in range(rows.shape[0])])
        return torch.from_numpy(cam.astype(np.float32)).to(gnss.device)

    # --- the whole model ----------------------------------------------------------------

    def forward(self, images: torch.Tensor, imu: torch.Tensor, gnss: torch.Tensor | None = None,
                imu_valid: torch.Tensor | None = None, align_mode: str | None = None,
                return_intermediates: bool = False, pair_dt: torch.Tensor | None = None,
                gnss_cam: torch.Tensor | None = None,
                correction_start: torch.Tensor | None = None,
                gnss_cam_log_var: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """images (B, S, 3, H, W), imu (B, N, J, 11, 6), gnss (B, N, 4), imu_valid (B, N, J) bool,
        pair_dt (B, N) frame intervals in seconds (default imu_per_frame x 10 ms; used by the prior),
        gnss_cam (B, N, 3) the GNSS steps in the pairs' camera frames (prior translation "gnss_step").
        correction_start (B, 3): the differenced prior.residual_forms only, the correction the
        window's first frame already carries (training feeds the ground truth's; default 0).
        gnss_cam_log_var (B, N): the log-variances the stream filter states for gnss_cam
        (decoder.covariance_input "features+step_log_var" only, where it is required with a
        given gnss_cam; without both, dap.ins.WINDOW_STEP_LOG_VAR for the window's own steps).

        align_mode: None = gumbel when training, hard argmax in eval; or "gumbel" |
        "softmax" | "hard" explicitly.
        """
        f_v = self.encode_visual(images)
        b, n = f_v.shape[:2]
        if imu.shape[:2] != (b, n):
            raise ValueError(f"imu leading dims {tuple(imu.shape[:2])} != (B, N) = {(b, n)}")
        if self.use_dta:
            f_i = self.encode_inertial(imu)
        else:
            f_i = self.encode_inertial(self.shift0_imu(imu))
        f_g = None
        if self.has_gnss:
            if gnss is None:
                raise ValueError("gnss is required for modalities 'VIG'")
            if gnss.shape[:2] != (b, n):
                raise ValueError(f"gnss leading dims {tuple(gnss.shape[:2])} != (B, N) = {(b, n)}")
            if not self.gnss_in_camera_frame:
                f_g = self.encode_gnss(gnss)
        if imu_valid is not None and self.use_dta:
            imu_valid = imu_valid.to(torch.bool)
            if imu_valid.shape != f_i.shape[:3]:
                raise ValueError(f"imu_valid must be {tuple(f_i.shape[:3])}, got {tuple(imu_valid.shape)}")
        if pair_dt is None:
            pair_dt = self.default_pair_dt(b, n, imu.device)
        rotvecs = self.prior_rotvecs(imu, pair_dt)
        al = self.align(f_v, f_i, f_g, imu_valid if self.use_dta else None, align_mode, rotvecs=rotvecs)
        if self.decoder.reads_step_log_var and gnss_cam_log_var is None:
            if gnss_cam is not None:
                raise ValueError("decoder.covariance_input 'features+step_log_var' needs gnss_cam_log_var "
                                 "with the given gnss_cam")
            # a window that is a stream of its own: GnssFrame's raw differenced fixes below
            gnss_cam_log_var = torch.full((b, n), WINDOW_STEP_LOG_VAR, dtype=torch.float32, device=imu.device)
        if self.prior.enabled and gnss_cam is None and self.prior.translation == "gnss_step":
            gnss_cam = self.window_gnss_cam(rotvecs, al.get("weights_v"), gnss)
        if self.gnss_in_camera_frame:
            # no GNSS-side DTA here (config check), so the alignment did not need f_g
            f_g = self.encode_gnss(self.gnss_encoder_input(gnss, gnss_cam))
        fused = self.fuse(f_v, al["align_v"], al["align_g"], f_g)
        pose, log_var = self.decode_parts(fused, gnss_cam_log_var)
        prior = None
        if self.prior.enabled:
            prior = self.prior_from_rotvecs(rotvecs, al.get("weights_v"), gnss, gnss_cam)
            correction = pose[..., 3:]
            pose = self.prior.combine(pose, prior, correction_start, gnss)
        out: dict[str, torch.Tensor] = {"pose": pose}
        if log_var is not None:
            out["log_var"] = log_var
        if prior is not None and self.prior.differenced:
            # the decoder's position corrections: a stream carries the emitted one across
            # windows (dap.evaluate.carry_corrections, the Rust stream engine)
            out["correction"] = correction
        if self.use_dta and self.dta_score == "rotation":
            out["visual_rotation"] = self.dta_v.visual_rotation(f_v)
            if self.training and self.dta_v.reversed_pairs:
                # Each pair played backwards too (target: the inverse rotation), so the head
                # learns the motion between the frames, not what the scene ahead foretells
                # (a head that anticipates a turn from the road ahead leads the gyro in
                # time, and the DTA would read that lead as an IMU offset).
                reversed_pairs = torch.cat([images[:, 1:], images[:, :-1]], dim=2)
                out["visual_rotation_reversed"] = self.dta_v.visual_rotation(self.encode_visual_pairs(reversed_pairs))
        for key in ("sim_v", "sim_g", "shift_v", "shift_g"):
            if key in al:
                out[key] = al[key]
        if return_intermediates:
            out["visual"] = f_v
            out["inertial"] = f_i
            if f_g is not None:
                out["gnss"] = f_g
            out["align_v"] = al["align_v"]
            if self.has_gnss:
                out["align_g"] = al["align_g"]
            out["fused"] = fused
            if prior is not None:
                out["prior"] = prior
        return out


def needs_pair_dt(cfg: dict[str, Any]) -> bool:
    """The model reads the frame intervals (input `pair_dt`): its motion prior or a
    rotation-scored DTA integrates the gyro over them."""
    rotation_dta = bool(cfg["use_dta"]) and cfg["dta"].get("score", "cosine") == "rotation"
    return MotionPrior(cfg).enabled or rotation_dta


def needs_gnss_cam_log_var(cfg: dict[str, Any]) -> bool:
    """The model reads the camera steps' stated log-variances (input `gnss_cam_log_var`):
    decoder.covariance_input "features+step_log_var"."""
    return (cfg["decoder"].get("covariance", "none") == "diagonal"
            and cfg["decoder"].get("covariance_input", "features") == STEP_LOG_VAR_INPUT)


def needs_gnss_cam(cfg: dict[str, Any]) -> bool:
    """The model reads the camera-frame GNSS steps (input `gnss_cam`): prior translation
    "gnss_step" in a VIG model."""
    return MotionPrior(cfg).translation == "gnss_step"


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (buffers such as BN running stats not included)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
