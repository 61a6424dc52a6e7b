"""Motion prior: the learning-free pose of every pair from the sensors the model is fed.

The network does not have to rediscover strapdown integration. For every pair k it is
given a prior pose computed from its raw inputs, and the decoder's output is a learned
residual on top of it (the decoder head starts at zero, so an untrained model already
scores like the learning-free fusion and training can only start from there):

    rotation    "gyro": R_k = C exp(phi_1) ... exp(phi_10) C^T, phi_i the midpoint gyro rate
                of the selected IMU candidate times pair_dt / 10 (dap.geometry.integrate_gyro;
                C = R_CAM_IMU); its Euler angles are added to the decoder's (rx, ry, rz).
    translation "gnss_step": t_k = the pair's GNSS step in its first camera frame (input
                `gnss_cam`, computed outside the network by dap.geometry.GnssFrame from the
                stream's own orientation and a causally fitted ENU heading): the world
                positions then follow the GNSS track, as the learning-free fusion's do.
                Without that input a window is a stream of its own: its steps come from the
                window's selected gyro rotations from identity and its GNSS rows (a row with
                norm 0 is an outage), DAPPose.window_gnss_cam.
    translation "gnss_speed": t_k = s_k exp(phi_k / 2) e_z, i.e. a chord of length s_k
                along the camera's forward axis turned by half the prior rotation (a
                vehicle moving along its heading). s_k = |mean of the valid GNSS steps of
                pairs 0..k of the window| (causal, like the rest of the model); pairs
                without a fix (gnss rows that are exactly zero) are left out of the mean;
                s_k = 0 while none is valid.

prior.residual_scale (6 numbers, default all 1) multiplies the decoder's residual per
channel: [0, 0, 0, 1, 1, 1] keeps the gyro rotation as it is and learns the translation only
(a free rotation residual learned small per-pair biases that add up over a KITTI segment:
docs/RESULTS.md).

With DTA the rotation prior follows the DTA's selection: in "hard" mode the argmax
candidate's prior, in the soft modes the selection-weighted mean of the candidates'
prior rotation vectors, so the pose loss also tells DTA which candidate explains the
motion. The prior has no weights and is computed in float64, except for its two inverse
trigonometric steps (the angle in `rotation_log`, the Euler angles), which run in float32
because ONNX Runtime has no double Atan/Acos kernel; float32 atan2 of well-conditioned
arguments is accurate to an ulp, far below the model's own float32 error. The Rust twin is
rust/dap-runtime/src/model/motion_prior.rs and follows the same steps.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from dap import geometry

ROTATION_PRIORS = ("none", "gyro")
TRANSLATION_PRIORS = ("none", "gnss_speed", "gnss_step")


def prior_options(cfg: dict[str, Any]) -> tuple[str, str]:
    """(rotation, translation) prior names of a config; absent section = no prior (old models)."""
    section = cfg.get("prior") or {}
    return str(section.get("rotation", "none")), str(section.get("translation", "none"))


def rotation_log(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) float64 rotations -> (..., 3) float64 rotation vectors (angles < pi).

    theta = atan2(|vee| / 2, (trace - 1) / 2) (better conditioned than acos for the small
    angles of a 0.1 s pair), evaluated in float32 (see the module doc)."""
    vee = torch.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                       rot[..., 1, 0] - rot[..., 0, 1]], -1)
    sin = 0.5 * torch.linalg.vector_norm(vee, dim=-1)
    cos = 0.5 * (rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2] - 1.0)
    theta = torch.atan2(sin.to(torch.float32), cos.to(torch.float32)).to(torch.float64)
    small = theta < geometry.SMALL_ANGLE
    scale = torch.where(small, 0.5 + theta * theta / 12.0, theta / (2.0 * torch.where(small, torch.ones_like(sin), sin)))
    return scale[..., None] * vee


def candidate_rotvecs(imu: torch.Tensor, pair_dt: torch.Tensor) -> torch.Tensor:
    """(B, N, J, L, 6) candidate windows, (B, N) frame intervals -> (B, N, J, 3) float64
    camera-frame rotation vectors of the integrated gyro."""
    dt = pair_dt.to(torch.float64)[:, :, None].expand(imu.shape[:3])
    return rotation_log(geometry.integrate_gyro(imu, dt))


def selected_rotvecs(rotvecs: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """(B, N, J, 3) candidate rotation vectors, (B, N, J) selection weights (None: J = 1)
    -> (B, N, 3) the selection's rotation vectors; candidates the selection leaves out
    add exactly 0, whatever their contents."""
    if weights is None:
        return rotvecs[:, :, 0]
    w = weights.to(torch.float64)[..., None]
    return torch.where(w > 0, w * rotvecs, torch.zeros_like(rotvecs)).sum(dim=2)


def gnss_speed(gnss: torch.Tensor) -> torch.Tensor:
    """(B, N, 4) GNSS steps (dx, dy, dz, norm) -> (B, N) float64 causal mean step length."""
    steps = gnss[..., :3].to(torch.float64)
    valid = (gnss[..., 3] > 0).to(torch.float64)
    total = torch.cumsum(steps * valid[..., None], dim=1)
    count = torch.cumsum(valid, dim=1)
    mean = total / count.clamp(min=1.0)[..., None]
    return torch.linalg.vector_norm(mean, dim=-1)


# How the decoder's translation enters the pose: "direct", t_k = prior_k + r_k; or
# "differenced", the decoder gives a position correction c_k of frame k+1 (in camera k's
# frame) and t_k = prior_k + c_k - Rrel_{k-1}^T c_{k-1} (c_{-1} = 0; Rrel the pose's own
# rotation of pair k-1). The corrections then cancel along the trajectory: the world
# position after pair k is the prior's (the GNSS track) plus R_k c_k, so a learned
# correction smooths each step without adding up over a segment (MotionPrior.combine).
# "differenced_fixes": differenced only between consecutive pairs that both have a GNSS fix;
# a pair without a fix is the prior's held step (GnssFrame: the mean step of the last 30
# fixes) and the decoder's translation there is not used, and the first pair with a fix
# after an outage takes nothing back (the track restarts where the held steps ended, so
# nothing snaps back when the fixes return). Measured (docs/RESULTS.md, urban profile): the
# decoder's translation taken as a direct step on outage pairs made t_rel 21.6 % where the
# held step alone gives 12.6 %: the network does not bridge outages yet.
RESIDUAL_FORMS = ("direct", "differenced", "differenced_fixes")
DIFFERENCED_FORMS = ("differenced", "differenced_fixes")


def differenced_translation(pose: torch.Tensor, correction: torch.Tensor,
                            start: torch.Tensor | None = None,
                            fixes: torch.Tensor | None = None) -> torch.Tensor:
    """pose (B, N, 6) = residual + prior, correction (B, N, 3) the decoder's translation ->
    the pose with c_{k-1} taken back: t_k -= Rrel_{k-1}^T c_{k-1}, Rrel from pose's Euler
    angles; pair 0 takes back `start` (B, 3), the correction already applied to the window's
    first frame in its camera frame (training: the ground truth's, windows.track_corrections;
    a stream: the one it emitted, dap.evaluate.carry_corrections; default 0).

    fixes (B, N) bool ("differenced_fixes"): pair k takes back c_{k-1} only when pairs k-1
    and k both have a fix (pair 0: `start` only when it has one); default all."""
    rot = geometry.euler_to_matrix(pose[..., :-1, :3])  # pairs 0 .. N-2
    carried = (rot.transpose(-1, -2) @ correction[..., :-1, :, None])[..., 0]
    first = torch.zeros_like(carried[..., :1, :]) if start is None else start[..., None, :].to(carried.dtype)
    carried = torch.cat([first, carried], dim=-2)
    if fixes is not None:
        fixes = fixes.to(torch.bool)
        both = torch.cat([fixes[..., :1], fixes[..., 1:] & fixes[..., :-1]], dim=-1)
        carried = carried * both[..., None].to(carried.dtype)
    return torch.cat([pose[..., :3], pose[..., 3:] - carried], dim=-1)


class MotionPrior(nn.Module):
    """Prior pose (B, N, 6) = (rx, ry, rz, tx, ty, tz) from the raw IMU and GNSS inputs."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        super().__init__()
        self.rotation, self.translation = prior_options(cfg)
        scale = (cfg.get("prior") or {}).get("residual_scale", [1.0] * 6)
        if not (isinstance(scale, list) and len(scale) == 6 and all(isinstance(v, (int, float)) for v in scale)):
            raise ValueError(f"prior.residual_scale must be 6 numbers (rx ry rz tx ty tz), got {scale!r}")
        # Per output channel, what the decoder's residual counts: 0 keeps the prior as is.
        self.residual_scale: tuple[float, ...] = tuple(float(v) for v in scale)
        self.residual_form = str((cfg.get("prior") or {}).get("residual_form", "direct"))
        if self.residual_form not in RESIDUAL_FORMS:
            raise ValueError(f"prior.residual_form must be one of {RESIDUAL_FORMS}, got {self.residual_form!r}")
        if self.rotation not in ROTATION_PRIORS:
            raise ValueError(f"prior.rotation must be one of {ROTATION_PRIORS}, got {self.rotation!r}")
        if self.translation not in TRANSLATION_PRIORS:
            raise ValueError(f"prior.translation must be one of {TRANSLATION_PRIORS}, got {self.translation!r}")
        if cfg.get("modalities") != "VIG":
            # The VI variant of a config has no GNSS: its translation prior is off (the
            # decoder gives the translation), so one config serves both variants.
            self.translation = "none"

    @property
    def enabled(self) -> bool:
        return self.rotation != "none" or self.translation != "none"

    @property
    def differenced(self) -> bool:
        """The decoder's translation is a position correction (RESIDUAL_FORMS)."""
        return self.residual_form in DIFFERENCED_FORMS

    def combine(self, residual: torch.Tensor, prior: torch.Tensor,
                correction_start: torch.Tensor | None = None,
                gnss: torch.Tensor | None = None) -> torch.Tensor:
        """The pose (B, N, 6) from the decoder's (scaled) residual and this prior
        (correction_start: see differenced_translation; gnss (B, N, 4) the pairs' GNSS rows,
        a row of norm 0 is an outage: read by "differenced_fixes" only, which needs it)."""
        fixes = None
        if self.residual_form == "differenced_fixes":
            if gnss is None:
                raise ValueError('prior.residual_form "differenced_fixes" needs the GNSS rows')
            fixes = gnss[..., 3] > 0
            # an outage pair is the prior's held step alone (RESIDUAL_FORMS)
            residual = torch.cat([residual[..., :3], residual[..., 3:] * fixes[..., None].to(residual.dtype)], -1)
        pose = residual + prior
        if self.differenced:
            pose = differenced_translation(pose, residual[..., 3:], correction_start, fixes)
        return pose

    def forward(self, rotvecs: torch.Tensor | None, weights: torch.Tensor | None,
                gnss: torch.Tensor | None, gnss_cam: torch.Tensor | None = None) -> torch.Tensor:
        """rotvecs (B, N, J, 3) per-candidate gyro rotation vectors (or None when the
        rotation prior is off); weights (B, N, J) selection weights (one-hot when hard;
        None with J = 1); gnss (B, N, 4) or None; gnss_cam (B, N, 3) the GNSS steps in the
        pairs' camera frames ("gnss_step"). Returns (B, N, 6) float32."""
        if rotvecs is not None:
            b, n = rotvecs.shape[:2]
        elif gnss is not None:
            b, n = gnss.shape[:2]
        else:
            raise ValueError("the motion prior needs the IMU candidates or the GNSS input")
        phi = torch.zeros(b, n, 3, dtype=torch.float64, device=(rotvecs if rotvecs is not None else gnss).device)
        if self.rotation == "gyro":
            if rotvecs is None:
                raise ValueError("the gyro rotation prior needs the IMU candidates")
            phi = selected_rotvecs(rotvecs, weights)
        euler = geometry.matrix_to_euler(geometry.so3_exp(phi).to(torch.float32))
        trans = torch.zeros_like(phi)
        if self.translation == "gnss_speed":
            if gnss is None:
                raise ValueError("the gnss_speed translation prior needs the GNSS input")
            forward = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=phi.device)
            chord = geometry.so3_exp(0.5 * phi) @ forward
            trans = gnss_speed(gnss)[..., None] * chord
        elif self.translation == "gnss_step":
            if gnss_cam is None:
                raise ValueError("the gnss_step translation prior needs the camera-frame GNSS steps (gnss_cam)")
            trans = gnss_cam.to(torch.float64)
        if self.rotation == "none":
            euler = torch.zeros_like(euler)
        return torch.cat([euler, trans.to(torch.float32)], dim=-1)
