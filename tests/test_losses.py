"""Tests of dap.losses: RPMG against an independent derivation, chordal, triplet, total loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from dap import geometry
from dap.losses import (
    DEFAULT_LOSS_CFG,
    RPMG9D,
    chordal_loss,
    nearest_on_fiber,
    rotation_angle,
    rpmg_9d,
    so3_exp,
    so3_hat,
    so3_log,
    symmetric_orthogonalization,
    total_loss,
    triplet_alignment_loss,
)

DT = torch.float64


def random_rotations(n: int, seed: int) -> torch.Tensor:
    return torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())


def hat_np(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def smooth_loss_np(r: np.ndarray, w: np.ndarray, target: np.ndarray) -> float:
    """A generic smooth loss of a 3x3 matrix (linear + quadratic + cubic terms)."""
    return float((w * r).sum() + ((r - target) ** 2).sum() + 0.3 * (r[0] ** 3).sum())


def smooth_loss_grad_np(r: np.ndarray, w: np.ndarray, target: np.ndarray) -> np.ndarray:
    g = w + 2.0 * (r - target)
    g[0] += 0.9 * r[0] ** 2
    return g


# ---------------------------------------------------------------- SO(3) helpers


def test_so3_exp_log_match_scipy_and_round_trip():
    rng = np.random.default_rng(0)
    axis = rng.normal(size=(200, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-9, 1e-6, 1e-4, 1e-2], rng.uniform(0, math.pi, 190),
                             [math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-9, math.pi, math.pi]])
    w = torch.from_numpy(axis * angles[:, None])
    rot = so3_exp(w)
    assert torch.allclose(rot, torch.from_numpy(Rotation.from_rotvec(w.numpy()).as_matrix()), atol=1e-12)
    w_back = so3_log(rot)
    # Compare as rotations: at exactly pi, w and -w are the same rotation.
    assert torch.allclose(so3_exp(w_back), rot, atol=1e-10)
    assert torch.allclose(w_back.norm(dim=-1), torch.from_numpy(angles), atol=1e-8)
    generic = torch.from_numpy(angles < math.pi - 1e-3)
    assert torch.allclose(w_back[generic], w[generic], atol=1e-10)


def test_so3_exp_gradient_finite_at_zero():
    w = torch.zeros(4, 3, dtype=DT, requires_grad=True)
    so3_exp(w).sum().backward()
    assert torch.isfinite(w.grad).all()


# ---------------------------------------------------------------- RPMG forward (c)


def test_forward_identity_on_so3_and_orthogonalises_perturbed():
    rot = random_rotations(16, seed=1)
    out = RPMG9D.apply(rot.reshape(-1, 9), 0.25, 0.01)
    assert out.shape == (16, 3, 3)
    assert torch.allclose(out, rot, atol=1e-12)

    gen = torch.Generator().manual_seed(2)
    noisy = rot + 0.1 * torch.randn(16, 3, 3, generator=gen, dtype=DT)
    out = rpmg_9d(noisy.reshape(-1, 9))
    eye = torch.eye(3, dtype=DT)
    assert torch.allclose(out @ out.transpose(-1, -2), eye.expand(16, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(out), torch.ones(16, dtype=DT), atol=1e-12)
    # Nearest rotation in Frobenius norm: polar factor, compared with scipy's SVD.
    for k in range(16):
        u, _, vt = np.linalg.svd(noisy[k].numpy())
        ref = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
        assert np.allclose(out[k].numpy(), ref, atol=1e-12)


def test_forward_fixes_reflections():
    # A reflection has det -1; the special-orthogonal projection flips the weakest axis.
    x = torch.diag(torch.tensor([1.0, 0.9, -0.5], dtype=DT))
    out = symmetric_orthogonalization(x.reshape(1, 9))[0]
    assert torch.allclose(out, torch.diag(torch.tensor([1.0, 1.0, 1.0], dtype=DT)), atol=1e-12)


# ---------------------------------------------------------------- RPMG backward (a)


def _rpmg_grad(x: torch.Tensor, grad_r: torch.Tensor, tau: float, lam: float, weight: float = 1.0):
    x = x.clone().requires_grad_(True)
    r = RPMG9D.apply(x, tau, lam, None, weight)
    r.backward(grad_r)
    return x.grad


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_backward_goal_is_riemannian_step_from_finite_differences(seed):
    """lam = 0, x on SO(3): grad_x == x - x_gp with R_g = R exp(-tau g), g from finite
    differences of L(R exp(hat(w))) along the three so(3) directions."""
    tau = 0.25
    rng = np.random.default_rng(seed)
    r0 = Rotation.random(random_state=seed).as_matrix()
    w_lin, target = rng.normal(size=(3, 3)), Rotation.random(random_state=seed + 10).as_matrix()

    eps = 1e-6
    g_fd = np.zeros(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        plus = smooth_loss_np(r0 @ expm(hat_np(e)), w_lin, target)
        minus = smooth_loss_np(r0 @ expm(hat_np(-e)), w_lin, target)
        g_fd[i] = (plus - minus) / (2 * eps)
    r_goal = r0 @ expm(hat_np(-tau * g_fd))
    s = r0 @ r_goal.T
    x_gp = 0.5 * (s + s.T) @ r_goal
    expected = r0 - x_gp

    grad_r = torch.from_numpy(smooth_loss_grad_np(r0, w_lin, target))[None]
    got = _rpmg_grad(torch.from_numpy(r0).reshape(1, 9), grad_r, tau, 0.0)
    assert np.allclose(got.numpy().reshape(3, 3), expected, atol=1e-7)


def test_backward_full_formula_off_manifold_with_regulariser_and_weight():
    """General x (scaled, non-orthogonal): grad = w * [x - x_gp + lam (x_gp - R_g)]."""
    tau, lam, weight = 0.25, 0.01, 3.0
    gen = torch.Generator().manual_seed(5)
    rot = random_rotations(8, seed=5)
    x = (2.0 * rot + 0.2 * torch.randn(8, 3, 3, generator=gen, dtype=DT)).reshape(8, 9)
    grad_r = torch.randn(8, 3, 3, generator=gen, dtype=DT)
    got = _rpmg_grad(x, grad_r, tau, lam, weight)

    for k in range(8):
        xk = x[k].numpy().reshape(3, 3)
        u, _, vt = np.linalg.svd(xk)
        r0 = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
        a = r0.T @ grad_r[k].numpy()
        g = np.array([a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1]])
        r_goal = r0 @ expm(hat_np(-tau * g))
        # x_gp: least squares over symmetric S of ||x - S R_g||, solved generically.
        basis = []
        for i in range(3):
            for j in range(i, 3):
                e = np.zeros((3, 3))
                e[i, j] = e[j, i] = 1.0
                basis.append((e @ r_goal).ravel())
        basis = np.stack(basis, 1)
        coef, *_ = np.linalg.lstsq(basis, xk.ravel(), rcond=None)
        x_gp = (basis @ coef).reshape(3, 3)
        expected = weight * (xk - x_gp + lam * (x_gp - r_goal))
        assert np.allclose(got[k].numpy().reshape(3, 3), expected, atol=1e-10)
        # The goal is on the fiber: projecting x_gp back gives R_g.
        u, _, vt = np.linalg.svd(x_gp)
        assert np.allclose(u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt, r_goal, atol=1e-8)


def test_backward_tau_minus_one_uses_ground_truth_goal():
    rot = random_rotations(3, seed=7)
    gt = random_rotations(3, seed=8)
    x = rot.reshape(3, 9).clone().requires_grad_(True)
    RPMG9D.apply(x, -1.0, 0.0, gt, 1.0).sum().backward()
    expected = rot - nearest_on_fiber(rot, gt)
    assert torch.allclose(x.grad.reshape(3, 3, 3), expected, atol=1e-12)


def test_zero_upstream_gradient_gives_zero_on_manifold():
    # No loss gradient: R_g = R0; x on SO(3) is on the fiber, so nothing moves.
    rot = random_rotations(4, seed=9)
    got = _rpmg_grad(rot.reshape(4, 9), torch.zeros(4, 3, 3, dtype=DT), 0.25, 0.01)
    assert torch.allclose(got, torch.zeros_like(got), atol=1e-12)


# ---------------------------------------------------------------- RPMG descent (b)


def test_descent_with_rpmg_reduces_geodesic_distance():
    gt = random_rotations(32, seed=11)
    gen = torch.Generator().manual_seed(12)
    # Start 60 degrees or so away from the target, off the manifold.
    start = gt @ so3_exp(torch.randn(32, 3, generator=gen, dtype=DT).clamp(-1.5, 1.5) * 0.6)
    x = (1.3 * start).reshape(32, 9).clone().requires_grad_(True)
    opt = torch.optim.SGD([x], lr=0.5)
    angles = []
    for _ in range(60):
        opt.zero_grad()
        r = rpmg_9d(x, 0.25, 0.01)
        angles.append(rotation_angle(r @ gt.transpose(-1, -2)).detach())
        # Summed L2, the loss the official tau = 1/4 is derived for: the goal R_g then
        # lands close to the target (L = 4 (1 - cos t), step tau * 4 sin t ~ t).
        torch.nn.functional.mse_loss(r.reshape(-1, 9), gt.reshape(-1, 9), reduction="sum").backward()
        opt.step()
    first, last = angles[0], angles[-1]
    assert float(last.mean()) < 0.1 * float(first.mean())
    assert bool((last < first).all())


def test_descent_through_euler_angles():
    gt_euler = torch.tensor([[0.05, -0.3, 0.8], [0.0, 0.0, 0.0], [-1.0, 0.4, 2.5]], dtype=DT)
    gt = geometry.euler_to_matrix(gt_euler)
    euler = torch.zeros(3, 3, dtype=DT, requires_grad=True)
    opt = torch.optim.SGD([euler], lr=0.5)
    start = rotation_angle(geometry.euler_to_matrix(euler.detach()) @ gt.transpose(-1, -2))
    for _ in range(100):
        opt.zero_grad()
        r = rpmg_9d(geometry.euler_to_matrix(euler).reshape(-1, 9))
        torch.nn.functional.mse_loss(r.reshape(-1, 9), gt.reshape(-1, 9), reduction="sum").backward()
        opt.step()
    end = rotation_angle(geometry.euler_to_matrix(euler.detach()) @ gt.transpose(-1, -2))
    assert bool((end[start > 0] < 0.05 * start[start > 0]).all())


# ---------------------------------------------------------------- robustness (d)


def test_batched_near_identity_and_near_pi_no_nan():
    axis = torch.tensor([0.2, -0.7, 0.4], dtype=torch.float32)
    axis = axis / axis.norm()
    angles = torch.tensor([0.0, 1e-7, 1e-4, 1.0, math.pi - 1e-3, math.pi - 1e-6, math.pi])
    rot = so3_exp(axis[None] * angles[:, None])
    x = rot.reshape(-1, 9).clone().requires_grad_(True)
    gt = so3_exp(-axis[None] * angles[:, None])  # the target can be near pi away too
    r = rpmg_9d(x)
    assert torch.isfinite(r).all()
    torch.nn.functional.l1_loss(r.reshape(-1, 9), gt.reshape(-1, 9)).backward()
    assert torch.isfinite(x.grad).all()
    # Through the Euler parameterisation (gimbal lock at ry = pi/2 included).
    euler = torch.tensor([[0.0, 0.0, 0.0], [1e-6, -1e-6, 1e-6], [3.1415, 0.0, 0.0], [0.0, math.pi / 2, 0.0],
                          [math.pi, 0.0, math.pi]], requires_grad=True)
    pr = geometry.euler_to_matrix(euler)
    out = rpmg_9d(pr.reshape(-1, 9))
    (out.sum() + chordal_loss(pr, torch.eye(3).expand(5, 3, 3))).backward()
    assert torch.isfinite(euler.grad).all()


def test_leading_batch_dims_are_kept():
    rot = random_rotations(6, seed=3).reshape(2, 3, 3, 3)
    x = rot.reshape(2, 3, 9).clone().requires_grad_(True)
    r = rpmg_9d(x)
    assert r.shape == (2, 3, 3, 3)
    r.sum().backward()
    assert x.grad.shape == (2, 3, 9)


# ---------------------------------------------------------------- chordal, triplet


def test_chordal_zero_iff_equal_and_closed_form():
    rot = random_rotations(5, seed=4)
    assert float(chordal_loss(rot, rot)) == pytest.approx(0.0, abs=1e-12)
    delta = so3_exp(torch.tensor([[0.0, 0.0, 0.3]], dtype=DT))
    value = float(chordal_loss(rot @ delta, rot))
    # ||R_gt D R_gt^T - I||^2 = 2 (3 - tr D) = 4 (1 - cos theta)
    assert value == pytest.approx(4.0 * (1.0 - math.cos(0.3)), rel=1e-12)
    assert value > 0


def test_triplet_zero_when_positive_wins_by_margin():
    sim = torch.tensor([[[0.1, 0.9, 0.6, -0.2]]])
    assert float(triplet_alignment_loss(sim, torch.tensor([[1]]), margin=0.2)) == 0.0


def test_triplet_hand_case_with_invalid_candidates():
    # pair 0: p = 1, s_p = 0.5; negatives 0.6 (+0.3), 0.2 (0: beaten by more than m), 0.45 (+0.15), 0.6 (+0.3)
    # pair 1: p = 0, s_p = 0.0; negatives 0.1 (+0.3), 0.9 invalid (ignored), -1 (0), 0.0 (+0.2)
    sim = torch.tensor([[[0.6, 0.5, 0.2, 0.45, 0.6], [0.0, 0.1, 0.9, -1.0, 0.0]]])
    valid = torch.ones(1, 2, 5, dtype=torch.bool)
    valid[0, 1, 2] = False
    shift = torch.tensor([[1, 0]])
    got = float(triplet_alignment_loss(sim, shift, valid, margin=0.2))
    expected = ((0.3 + 0.0 + 0.15 + 0.3) + (0.3 + 0.0 + 0.2)) / 2
    assert got == pytest.approx(expected, abs=1e-6)
    # -inf masked similarities give no NaN either.
    masked = sim.masked_fill(~valid, float("-inf")).requires_grad_(True)
    loss = triplet_alignment_loss(masked, shift, valid, margin=0.2)
    loss.backward()
    assert float(loss.detach()) == pytest.approx(expected, abs=1e-6)
    assert torch.isfinite(masked.grad).all()


# ---------------------------------------------------------------- total loss


def _batch(b: int = 2, n: int = 10, j: int = 7, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    gt_euler = 0.05 * torch.randn(b, n, 3, generator=gen)
    batch = {
        "rel_trans": torch.randn(b, n, 3, generator=gen),
        "rel_rot": geometry.euler_to_matrix(gt_euler),
        "rel_euler": gt_euler,
        "shift_index": torch.randint(0, j, (b, n), generator=gen),
        "imu_valid": torch.rand(b, n, j, generator=gen) > 0.2,
    }
    batch["imu_valid"].scatter_(-1, batch["shift_index"][..., None], True)
    return batch, gen


def test_total_loss_backward_and_parts():
    batch, gen = _batch()
    pose = torch.randn(2, 10, 6, generator=gen, requires_grad=True)
    sim_v = torch.randn(2, 10, 7, generator=gen, requires_grad=True)
    sim_g = torch.randn(2, 10, 7, generator=gen, requires_grad=True)
    cfg = {"lambda1": 10.0, "lambda2": 0.5, "alpha": 2.0, "margin": 0.2, "rpmg_tau": 0.25, "rpmg_lambda": 0.01}
    loss, parts = total_loss({"pose": pose, "sim_v": sim_v, "sim_g": sim_g}, batch, cfg)
    loss.backward()
    for t in (pose, sim_v, sim_g):
        assert t.grad is not None and torch.isfinite(t.grad).all()
    expected = parts["trans"] + 10.0 * (parts["rpmg"] + 2.0 * parts["chordal"]) + 0.5 * (parts["align_v"] + parts["align_g"])
    assert float(parts["total"]) == pytest.approx(float(expected), rel=1e-6)
    assert float(parts["rot"]) == pytest.approx(float(parts["rpmg"] + 2.0 * parts["chordal"]), rel=1e-6)
    assert float(parts["align"]) == pytest.approx(float(parts["align_v"] + parts["align_g"]), rel=1e-6)


def test_total_loss_perfect_prediction_and_missing_heads():
    batch, _ = _batch(seed=3)
    pose = torch.cat([batch["rel_euler"], batch["rel_trans"]], -1).requires_grad_(True)
    loss, parts = total_loss({"pose": pose}, batch, DEFAULT_LOSS_CFG)
    assert float(loss.detach()) == pytest.approx(0.0, abs=1e-5)
    assert float(parts["align"]) == 0.0 and "align_v" not in parts
    loss.backward()
    assert torch.isfinite(pose.grad).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device: GPU path not tested")
def test_gpu_matches_cpu():
    batch, gen = _batch(seed=4)
    pose = torch.randn(2, 10, 6, generator=gen)
    sim = torch.randn(2, 10, 7, generator=gen)
    grads = []
    for device in ("cpu", "cuda"):
        p = pose.to(device).requires_grad_(True)
        s = sim.to(device).requires_grad_(True)
        loss, _ = total_loss({"pose": p, "sim_v": s}, {k: v.to(device) for k, v in batch.items()}, DEFAULT_LOSS_CFG)
        loss.backward()
        grads.append((float(loss), p.grad.cpu(), s.grad.cpu()))
    assert grads[0][0] == pytest.approx(grads[1][0], rel=1e-4)
    assert torch.allclose(grads[0][1], grads[1][1], atol=1e-4)
    assert torch.allclose(grads[0][2], grads[1][2], atol=1e-5)


def test_hat_matches_cross_product():
    w = torch.tensor([0.3, -1.2, 2.0], dtype=DT)
    v = torch.tensor([1.0, 0.5, -0.7], dtype=DT)
    assert torch.allclose(so3_hat(w) @ v, torch.linalg.cross(w, v))
