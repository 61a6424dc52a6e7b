"""Training losses of DAP-Pose (docs/DESIGN.md section 4).

    L_total = L_trans + lambda1 * L_rot + lambda2 * L_align
    L_trans = mean |dp - dp_gt|                                 (L1)
    L_rot   = L_RPMG + alpha * mean ||dR dR_gt^T - I||_F^2       (RPMG-L1 + chordal)
    L_align = mean over (b, k) of sum_{j != p, valid} max(s_j - s_p + m, 0)

Reductions (chosen to match VIFT, whose loss DAP-Pose extends):
- L_trans: `F.l1_loss` with mean reduction, i.e. the mean over batch, pairs *and* the three
  components (B * N * 3 numbers).
- L_RPMG: L1 between the RPMG layer's output matrix and dR_gt, mean over B * N * 9 entries
  (VIFT: `l1_loss(RPMG(etr(euler)).view(-1, 9), etr(gt).view(-1, 9))`).
- chordal: squared Frobenius norm per pair, mean over the B * N pairs.
- L_align: hinge sum over the negatives of one pair, mean over the B * N pairs, then
  *summed* over the DTA heads that are present (`sim_v`, `sim_g`): each head is trained
  as strongly as it would be alone, and the VI variant (one head) keeps the same scale.

RPMG (Chen et al., "Projective Manifold Gradient Layer for Deep Rotation Regression",
CVPR 2022; official code github.com/JYChen18/RPMG, utils/rpmg.py + utils/tools.py) is a
custom autograd function: the forward maps a 9-D vector to SO(3) by SVD (symmetric
orthogonalisation), the backward does not differentiate the SVD but replaces the gradient
by the regularised projective manifold gradient, see `RPMG9D`.

Note on weights: RPMG's backward output does not scale with the incoming gradient's
magnitude; the upstream gradient only sets the size of the Riemannian step to the goal
rotation. So lambda1 (like VIFT's `angle_weight`) acts on the RPMG term as a step-size
multiplier (tau_eff = tau * lambda1 / (B*N*9) for the mean-reduced L1), and directly on
the chordal term. Use `rpmg_weight` in the loss config to scale the returned gradient
itself (the official code's `weight` argument).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F

from dap import geometry
from dap.model.dta import ROTATION_HEAD_SCALE

# Defaults for the `loss` section of a config. docs/DESIGN.md fixes tau = 1/4 and
# lambda = 0.01 (the RPMG paper / VIFT values). The DAP-Pose paper's lambda1, lambda2,
# alpha and margin are not known to us: lambda1 = 100 is VIFT's angle weight for its RPMG
# rotation loss (RPMGPoseLoss, angle_weight=100), the others are our choices.
DEFAULT_LOSS_CFG: dict[str, float] = {
    "lambda1": 100.0,
    "lambda2": 1.0,
    "alpha": 1.0,
    "margin": 0.2,
    "rpmg_tau": 0.25,
    "rpmg_lambda": 0.01,
    "rpmg_weight": 1.0,
    # weight of the rotation-scored DTA's head (visual_rotation_loss, centiradians)
    "lambda_visual_rotation": 1.0,
    # weight of the composed-displacement term (window_displacement_loss); 0 = the paper's losses
    "lambda_displacement": 0.0,
    # weight of the pose uncertainty's Gaussian NLL (pose_nll_loss; decoder.covariance)
    "lambda_nll": 0.0,
}


# --------------------------------------------------------------------------------------
# SO(3) helpers (pure torch, batched over leading dims, any device)
# --------------------------------------------------------------------------------------


def so3_hat(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) vectors -> (..., 3, 3) skew matrices with hat(w) @ v = w x v."""
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    zero = torch.zeros_like(wx)
    rows = [
        torch.stack([zero, -wz, wy], -1),
        torch.stack([wz, zero, -wx], -1),
        torch.stack([-wy, wx, zero], -1),
    ]
    return torch.stack(rows, -2)


def so3_vee(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3) = (m21, m02, m10); the inverse of so3_hat on skew matrices."""
    return torch.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], -1)


def _small_angle_eps(dtype: torch.dtype) -> float:
    # Below this angle the Taylor series are exact to machine precision
    # (the first dropped term is ~theta^4 relative).
    return 1e-3 if dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-5


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) axis-angle -> (..., 3, 3) rotation exp(hat(w)).

    Uses series for sin(t)/t and (1 - cos t)/t^2 near t = 0, so it is finite and smooth
    (also under autograd) at w = 0. Unlike the official RPMG `Rodrigues`, which divides by
    |w| + 0.001, this is exact for all angles.
    """
    theta2 = (w * w).sum(-1)
    small = theta2 < _small_angle_eps(w.dtype) ** 2
    # Safe values keep the unused branch of torch.where finite (NaN there would poison
    # the gradient even though it is not selected).
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    k = so3_hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def rotation_angle(rot: torch.Tensor) -> torch.Tensor:
    """Geodesic angle in [0, pi] of (..., 3, 3) rotations (trace formula, clamped)."""
    trace = rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2]
    return torch.acos(((trace - 1.0) * 0.5).clamp(-1.0, 1.0))


def so3_log(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 3) axis-angle w with |w| in [0, pi] and exp(w) = rot.

    theta = atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2). Three regimes, blended with torch.where:
    - theta ~ 0: w = vee(R - R^T) / 2 * theta / sin(theta), series 1 + theta^2 / 6;
    - generic: the same formula;
    - theta > 2 pi / 3: vee(R - R^T) = 2 sin(theta) n loses the axis as sin -> 0, so the
      axis is read from the symmetric part, sym(R) = cos I + (1 - cos) n n^T: take the
      column of n n^T with the largest diagonal, normalise it, and fix its sign with
      vee(R - R^T) (either sign is correct at exactly pi).
    Meant for evaluation and tests; gradients are finite but not tuned near pi.
    """
    trace = rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2]
    cos = ((trace - 1.0) * 0.5).clamp(-1.0, 1.0)
    v = so3_vee(rot - rot.transpose(-1, -2))  # = 2 sin(theta) n
    # atan2 instead of acos: acos loses half the digits near 0 and pi.
    half_norm_v = 0.5 * (v * v).sum(-1).clamp_min(torch.finfo(rot.dtype).tiny).sqrt()
    theta = torch.atan2(half_norm_v, cos)

    # Generic / small-angle branch.
    sin = torch.sin(theta)
    small = theta < _small_angle_eps(rot.dtype)
    sin_safe = torch.where(small, torch.ones_like(sin), sin)
    factor = torch.where(small, 0.5 + theta * theta / 12.0, 0.5 * theta / sin_safe)
    w_generic = factor[..., None] * v

    # Near-pi branch.
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
    sym = 0.5 * (rot + rot.transpose(-1, -2))
    one_minus_cos = (1.0 - cos).clamp_min(1e-6)
    nnt = (sym - cos[..., None, None] * eye) / one_minus_cos[..., None, None]
    diag = torch.diagonal(nnt, dim1=-2, dim2=-1)
    k = diag.argmax(-1)
    col = torch.gather(nnt, -1, k[..., None, None].expand(*nnt.shape[:-1], 1))[..., 0]
    n = col / col.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sign = torch.where((n * v).sum(-1) < 0, -torch.ones_like(theta), torch.ones_like(theta))
    w_pi = (sign * theta)[..., None] * n

    near_pi = cos < -0.5
    return torch.where(near_pi[..., None], w_pi, w_generic)


def symmetric_orthogonalization(x: torch.Tensor) -> torch.Tensor:
    """(..., 9) or (..., 3, 3) -> (..., 3, 3): the special-orthogonal matrix nearest to x.

    SVD x = U S V^T, R = U diag(1, 1, det(U V^T)) V^T (Levinson et al. 2020; RPMG
    `tools.symmetric_orthogonalization`). Half precision is computed in float32, since
    SVD kernels do not support it. No autograd through the SVD is needed here: RPMG9D
    defines its own backward.
    """
    m = x.reshape(*x.shape[:-1], 3, 3) if x.shape[-1] == 9 else x
    work = m.float() if m.dtype in (torch.float16, torch.bfloat16) else m
    u, _, vh = torch.linalg.svd(work)
    det = torch.linalg.det(u @ vh)
    # Flip the last singular direction where U V^T is a reflection.
    vh = torch.cat([vh[..., :2, :], vh[..., 2:, :] * det[..., None, None]], dim=-2)
    return (u @ vh).to(m.dtype)


def nearest_on_fiber(x: torch.Tensor, r_goal: torch.Tensor) -> torch.Tensor:
    """Projection of x (B, 3, 3) onto {S @ R_g : S symmetric}, the linear hull of the fiber
    of the SVD map over R_g (all x with SVDorth(x) = R_g are S @ R_g with S SPD).

    argmin_S ||x - S R_g||_F = sym(x R_g^T), so the point is sym(x R_g^T) @ R_g
    (RPMG `tools.compute_SVD_nearest_Mnlsew`).
    """
    a = x @ r_goal.transpose(-1, -2)
    return 0.5 * (a + a.transpose(-1, -2)) @ r_goal


def riemannian_gradient(grad_r: torch.Tensor, r0: torch.Tensor) -> torch.Tensor:
    """Euclidean gradient dL/dR (B, 3, 3) at R0 -> (B, 3) body-frame Riemannian gradient.

    g_i = <dL/dR, R0 hat(e_i)>_F = dL/dw_i of L(R0 exp(hat(w))) at w = 0 (the official
    code builds Jx, Jy, Jz explicitly; with A = R0^T dL/dR this is vee(A - A^T)).
    """
    a = r0.transpose(-1, -2) @ grad_r
    return so3_vee(a - a.transpose(-1, -2))


class RPMG9D(torch.autograd.Function):
    """Regularised Projective Manifold Gradient layer for the 9-D (SVD) representation.

    `RPMG9D.apply(x, tau, lam, r_gt=None, weight=1.0)`, x (B, 9) -> R (B, 3, 3).
    (autograd Functions take positional arguments only; `rpmg_9d` is the keyword wrapper.)

    Forward: R0 = SVDorth(x) (symmetric orthogonalisation with det fix).

    Backward, given G = dL/dR at R0 (Chen et al. CVPR 2022, Sec. 4; the 9-D branch of
    class `RPMG` in the official utils/rpmg.py, implemented here line for line):
      1. Riemannian gradient in the tangent space at R0 (body frame):
             g = vee(A - A^T), A = R0^T G         (g_i = <G, R0 hat(e_i)>)
      2. one Riemannian gradient-descent step gives the goal rotation
             R_g = R0 exp(-tau * hat(g))          (tau = -1: R_g = r_gt, the official
                                                   "use the ground truth as goal" mode)
      3. inverse projection: the point of the fiber's linear hull {S R_g, S = S^T}
         closest to x,   x_gp = sym(x R_g^T) R_g
      4. regularised projective manifold gradient passed to x:
             grad_x = weight * [ (x - x_gp) + lam * (x_gp - R_g) ]
    The first term moves x towards the fiber over R_g (the projective manifold gradient);
    the lam term pulls x_gp towards R_g itself, which keeps |x| from shrinking or growing
    without bound (the paper's regularisation, lambda = 0.01).
    No device-specific code: runs on CPU and CUDA.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, tau: float, lam: float, r_gt: torch.Tensor | None = None,
                weight: float = 1.0) -> torch.Tensor:
        if x.shape[-1] != 9:
            raise ValueError(f"RPMG9D expects (..., 9) inputs, got {tuple(x.shape)}")
        r0 = symmetric_orthogonalization(x)
        if float(tau) == -1.0 and r_gt is None:
            raise ValueError("RPMG9D: tau = -1 uses r_gt as the goal rotation; pass r_gt")
        ctx.tau, ctx.lam, ctx.weight = float(tau), float(lam), float(weight)
        ctx.has_gt = r_gt is not None
        if r_gt is not None:
            ctx.save_for_backward(x, r0, r_gt.reshape(r0.shape).to(r0.dtype))
        else:
            ctx.save_for_backward(x, r0)
        return r0

    @staticmethod
    def backward(ctx, grad_r: torch.Tensor):
        if ctx.has_gt:
            x, r0, r_gt = ctx.saved_tensors
        else:
            (x, r0), r_gt = ctx.saved_tensors, None
        batch_shape = x.shape[:-1]
        xm = x.reshape(-1, 3, 3)
        r0 = r0.reshape(-1, 3, 3)
        g_r = grad_r.reshape(-1, 3, 3).to(r0.dtype)

        if ctx.tau == -1.0:
            r_goal = r_gt.reshape(-1, 3, 3)
        else:
            g = riemannian_gradient(g_r, r0)
            r_goal = r0 @ so3_exp(-ctx.tau * g)

        x_gp = nearest_on_fiber(xm.to(r0.dtype), r_goal)
        grad_x = (xm - x_gp) + ctx.lam * (x_gp - r_goal)
        grad_x = (ctx.weight * grad_x).reshape(*batch_shape, 9).to(x.dtype)
        return grad_x, None, None, None, None


def rpmg_9d(x: torch.Tensor, tau: float = 0.25, lam: float = 0.01, r_gt: torch.Tensor | None = None,
            weight: float = 1.0) -> torch.Tensor:
    """(B, 9) -> (B, 3, 3) through the RPMG layer (keyword-friendly wrapper of RPMG9D)."""
    return RPMG9D.apply(x, tau, lam, r_gt, weight)


# --------------------------------------------------------------------------------------
# Loss terms
# --------------------------------------------------------------------------------------


def translation_loss(pred_trans: torch.Tensor, gt_trans: torch.Tensor) -> torch.Tensor:
    """L1 |dp - dp_gt|, mean over every element (batch, pairs, xyz)."""
    return F.l1_loss(pred_trans, gt_trans.to(pred_trans.dtype))


def window_displacement_loss(pred_trans: torch.Tensor, gt_trans: torch.Tensor, gt_rot: torch.Tensor) -> torch.Tensor:
    """L1 of the composed displacements: position k = sum_{i<k} R_0..R_{i-1} t_i of every
    pair prefix of the window in its first camera frame (rotations: the ground truth, so
    only the translations are judged), mean over (batch, prefix, xyz).

    What t_rel measures is translations composed over spans; a per-pair L1 alone lets a
    residual trade a smaller per-pair error for errors that add up along the window."""
    rot = gt_rot.to(pred_trans.dtype)
    gt = gt_trans.to(pred_trans.dtype)
    frame = torch.eye(3, dtype=pred_trans.dtype, device=pred_trans.device).expand(*pred_trans.shape[:-2], 3, 3)
    pred_pos = torch.zeros_like(pred_trans[..., 0, :])
    gt_pos = torch.zeros_like(pred_pos)
    errors = []
    for k in range(pred_trans.shape[-2]):
        pred_pos = pred_pos + (frame @ pred_trans[..., k, :, None])[..., 0]
        gt_pos = gt_pos + (frame @ gt[..., k, :, None])[..., 0]
        errors.append((pred_pos - gt_pos).abs())
        frame = frame @ rot[..., k, :, :]
    return torch.stack(errors, dim=-2).mean()


def chordal_loss(pred_rot: torch.Tensor, gt_rot: torch.Tensor) -> torch.Tensor:
    """||dR dR_gt^T - I||_F^2 per pair, mean over pairs; = 4 (1 - cos angle), zero iff equal."""
    eye = torch.eye(3, dtype=pred_rot.dtype, device=pred_rot.device)
    diff = pred_rot @ gt_rot.to(pred_rot.dtype).transpose(-1, -2) - eye
    return (diff * diff).sum((-2, -1)).mean()


def rpmg_l1_loss(pred_rot: torch.Tensor, gt_rot: torch.Tensor, tau: float = 0.25, lam: float = 0.01,
                 weight: float = 1.0) -> torch.Tensor:
    """VIFT's rotation loss: L1(RPMG(pred as 9-D), gt), mean over the B*N*9 entries."""
    x = pred_rot.reshape(-1, 9)
    gt = gt_rot.to(pred_rot.dtype).reshape(-1, 9)
    r = rpmg_9d(x, tau, lam, None, weight).reshape(-1, 9)
    return F.l1_loss(r, gt)


def rotation_loss(pred_euler: torch.Tensor, gt_rot: torch.Tensor, alpha: float = 1.0, tau: float = 0.25,
                  lam: float = 0.01, weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """L_rot = L_RPMG + alpha * chordal for predicted Euler angles (..., 3) and gt (..., 3, 3).

    Returns (L_rot, L_RPMG, chordal).
    """
    pred_rot = geometry.euler_to_matrix(pred_euler)
    l_rpmg = rpmg_l1_loss(pred_rot, gt_rot, tau, lam, weight)
    l_chord = chordal_loss(pred_rot, gt_rot)
    return l_rpmg + alpha * l_chord, l_rpmg, l_chord


def triplet_alignment_loss(sim: torch.Tensor, shift_index: torch.Tensor, valid: torch.Tensor | None = None,
                           margin: float = 0.2) -> torch.Tensor:
    """Triplet loss of one DTA head.

    sim (B, N, J) similarities, shift_index (B, N) index p of the positive candidate,
    valid (B, N, J) bool (False candidates are not used as negatives; the positive is
    always valid by construction). Per pair: sum_{j != p, valid_j} max(s_j - s_p + m, 0);
    the result is the mean over the B * N pairs.
    """
    p = shift_index.long()
    s_pos = torch.gather(sim, -1, p[..., None])  # (B, N, 1)
    hinge = F.relu(sim - s_pos + margin)
    negative = torch.ones_like(hinge, dtype=torch.bool)
    negative.scatter_(-1, p[..., None], False)
    if valid is not None:
        negative = negative & valid.to(torch.bool)
    # where (not multiply): invalid similarities may be masked to -inf by the model.
    hinge = torch.where(negative, hinge, torch.zeros_like(hinge))
    return hinge.sum(-1).mean()


def visual_rotation_loss(visual_rotation: torch.Tensor, gt_rot: torch.Tensor) -> torch.Tensor:
    """The rotation-scored DTA's target head (dta.py): mean L1, in centiradians
    (ROTATION_HEAD_SCALE), between its (B, N, 3) rotation vectors and the ground-truth
    relative rotations (B, N, 3, 3) (their so3_log)."""
    target = so3_log(gt_rot.to(torch.float64)).to(visual_rotation.dtype)
    return (ROTATION_HEAD_SCALE * (visual_rotation - target)).abs().mean()


def pose_error(pred_rot: torch.Tensor, pred_trans: torch.Tensor, gt_rot: torch.Tensor,
               gt_trans: torch.Tensor) -> torch.Tensor:
    """(..., 6) error of a relative pose, the vector its predicted covariance describes
    (dap.uncertainty: T_gt = T_pred Exp(xi)): (rx, ry, rz) = the rotation vector of
    R_pred^T R_gt (small-angle vee of its skew part, accurate to O(theta^3): per-pair errors
    are milliradians), (tx, ty, tz) = R_pred^T (t_gt - t_pred)."""
    d = pred_rot.transpose(-1, -2) @ gt_rot.to(pred_rot.dtype)
    rho = (pred_rot.transpose(-1, -2) @ (gt_trans.to(pred_trans.dtype) - pred_trans)[..., None])[..., 0]
    return torch.cat([so3_vee(0.5 * (d - d.transpose(-1, -2))), rho], -1)


def pose_nll_loss(error: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """Gaussian negative log-likelihood of pose errors (..., 6) under a diagonal covariance
    exp(log_var), per channel: 0.5 * (e^2 exp(-s) + s), averaged (the constant
    0.5 log(2 pi) left out)."""
    return (0.5 * (error.square() * torch.exp(-log_var) + log_var)).mean()


def _cfg(cfg_loss: dict[str, Any] | None) -> dict[str, float]:
    merged = dict(DEFAULT_LOSS_CFG)
    if cfg_loss:
        merged.update({k: v for k, v in cfg_loss.items() if not str(k).startswith("_")})
    return merged


def total_loss(outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
               cfg_loss: dict[str, Any] | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_total = L_trans + lambda1 * L_rot + lambda2 * L_align (+ lambda_displacement * L_disp,
    + lambda_visual_rotation * L_vrot, + lambda_nll * L_nll with a `log_var` output).

    outputs: `pose` (B, N, 6) = (rx, ry, rz, tx, ty, tz); optional `sim_v`, `sim_g` (B, N, J).
    batch: `rel_trans` (B, N, 3), `rel_rot` (B, N, 3, 3), `shift_index` (B, N),
    `imu_valid` (B, N, J) (optional: all candidates valid when absent).
    cfg_loss: lambda1, lambda2, alpha, margin, rpmg_tau, rpmg_lambda (+ optional
    rpmg_weight); missing keys take DEFAULT_LOSS_CFG.

    Returns (loss, parts). parts holds detached 0-d tensors (no host sync per step):
    total, trans, rot, rpmg, chordal, align (0 when no DTA head is present), align_v /
    align_g for the heads present, and rot_err_deg (mean geodesic error of dR, degrees).
    """
    cfg = _cfg(cfg_loss)
    pose = outputs["pose"]
    gt_trans = batch["rel_trans"].to(pose.device)
    gt_rot = batch["rel_rot"].to(pose.device)

    l_trans = translation_loss(pose[..., 3:], gt_trans)
    pred_rot = geometry.euler_to_matrix(pose[..., :3])
    l_rpmg = rpmg_l1_loss(pred_rot, gt_rot, cfg["rpmg_tau"], cfg["rpmg_lambda"], cfg["rpmg_weight"])
    l_chord = chordal_loss(pred_rot, gt_rot)
    l_rot = l_rpmg + cfg["alpha"] * l_chord

    parts: dict[str, torch.Tensor] = {}
    l_align = pose.new_zeros(())
    vrot = outputs.get("visual_rotation")
    for head in ("sim_v", "sim_g"):
        sim = outputs.get(head)
        if sim is None or (head == "sim_v" and vrot is not None):
            # a rotation-scored DTA learns its target directly (visual_rotation_loss): its
            # scores are squared errors, not similarities a margin applies to
            continue
        valid = batch.get("imu_valid")
        term = triplet_alignment_loss(sim, batch["shift_index"].to(sim.device),
                                      None if valid is None else valid.to(sim.device), cfg["margin"])
        parts["align_" + head[-1]] = term.detach()
        l_align = l_align + term

    loss = l_trans + cfg["lambda1"] * l_rot + cfg["lambda2"] * l_align
    if cfg["lambda_displacement"] > 0:
        l_disp = window_displacement_loss(pose[..., 3:], gt_trans, gt_rot)
        parts["displacement"] = l_disp.detach()
        loss = loss + cfg["lambda_displacement"] * l_disp
    if vrot is not None:
        l_vrot = visual_rotation_loss(vrot, gt_rot)
        reversed_rot = outputs.get("visual_rotation_reversed")
        if reversed_rot is not None:
            # a pair played backwards turns by the inverse rotation: -log(R)
            l_vrot = 0.5 * (l_vrot + visual_rotation_loss(-reversed_rot, gt_rot))
        parts["visual_rotation"] = l_vrot.detach()
        loss = loss + cfg["lambda_visual_rotation"] * l_vrot
    log_var = outputs.get("log_var")
    if log_var is not None and cfg["lambda_nll"] > 0:
        # the pose's error as it is: the NLL teaches the uncertainty, never the pose
        error = pose_error(pred_rot.detach(), pose[..., 3:].detach(), gt_rot, gt_trans)
        l_nll = pose_nll_loss(error.to(log_var.dtype), log_var)
        parts["nll"] = l_nll.detach()
        loss = loss + cfg["lambda_nll"] * l_nll
    with torch.no_grad():
        err = rotation_angle(pred_rot @ gt_rot.to(pred_rot.dtype).transpose(-1, -2)).mean() * (180.0 / math.pi)
    parts.update(total=loss.detach(), trans=l_trans.detach(), rot=l_rot.detach(), rpmg=l_rpmg.detach(),
                 chordal=l_chord.detach(), align=l_align.detach(), rot_err_deg=err)
    return loss, parts
