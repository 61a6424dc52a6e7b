"""Pose uncertainty (dap.uncertainty, the decoder's covariance head, the NLL loss): the
error convention, the SE(3) propagation against a Monte Carlo of sampled pair errors, the
calibration measures, and that the NLL cannot move the pose."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from dap import geometry, uncertainty
from dap.config import copy_config, load_config
from dap.losses import pose_error, pose_nll_loss, total_loss
from dap.model import DAPPose
from dap.model.decoder import LOG_VAR_MAX, LOG_VAR_MIN


def _random_steps(rng: np.random.Generator, pairs: int) -> np.ndarray:
    """(P, 4, 4) car-like relative poses: ~0.7 m forward, small turns."""
    phi = rng.normal(0, [0.002, 0.03, 0.002], (pairs, 3))
    t = np.stack([rng.normal(0, 0.02, pairs), rng.normal(0, 0.01, pairs), 0.7 + rng.normal(0, 0.1, pairs)], 1)
    return geometry.make_pose(geometry.so3_exp(phi), t)


def test_nll_on_hand_made_residuals() -> None:
    """0.5 (e^2 e^-s + s) per channel, averaged; smallest where s = log e^2."""
    e = torch.tensor([[0.5, -2.0, 0.0, 1.0, 0.1, 3.0]])
    s = torch.tensor([[0.0, math.log(4.0), -1.0, 2.0, -3.0, 0.5]])
    want = np.mean([0.5 * (ei ** 2 * math.exp(-si) + si) for ei, si in zip(e[0].tolist(), s[0].tolist())])
    assert float(pose_nll_loss(e, s)) == pytest.approx(want, rel=1e-6)
    grid = torch.linspace(-6, 4, 2001)
    values = [float(pose_nll_loss(torch.tensor([0.7]), g.reshape(1))) for g in grid]
    assert float(grid[int(np.argmin(values))]) == pytest.approx(math.log(0.49), abs=0.01)


def test_error_convention_is_the_right_perturbation() -> None:
    """T_true = T Exp(xi) to first order, numpy (evaluation) and torch (loss) alike."""
    rng = np.random.default_rng(1)
    est = _random_steps(rng, 50)
    xi = rng.normal(0, 1e-3, (50, 6))
    perturb = geometry.make_pose(geometry.so3_exp(xi[:, :3]), xi[:, 3:])
    true = est @ perturb
    errors = uncertainty.pair_errors(est, true)
    np.testing.assert_allclose(errors, xi, atol=2e-6)  # second-order terms of 1e-3 errors
    torch_err = pose_error(torch.from_numpy(est[:, :3, :3]), torch.from_numpy(est[:, :3, 3]),
                           torch.from_numpy(true[:, :3, :3]), torch.from_numpy(true[:, :3, 3])).numpy()
    # the loss's small-angle vee differs from the exact log by O(theta^3 / 6): ~5e-9 here
    np.testing.assert_allclose(torch_err, errors, atol=1e-8)


def test_propagation_matches_a_monte_carlo_of_pair_errors() -> None:
    """The first-order covariance of the composed pose after 60 pairs within 5 % of the
    sample covariance of 20,000 trajectories with errors drawn from the pair covariances."""
    rng = np.random.default_rng(2)
    pairs, draws = 60, 20000
    steps = _random_steps(rng, pairs)
    sigma = np.array([2e-3, 3e-3, 2e-3, 0.02, 0.01, 0.05])
    log_var = np.log(np.tile(sigma ** 2, (pairs, 1)) * rng.uniform(0.5, 2.0, (pairs, 6)))
    cov = uncertainty.diagonal_covariance(log_var)
    predicted = uncertainty.propagate(steps, cov)[-1]
    final = np.tile(np.eye(4), (draws, 1, 1))
    for k in range(pairs):
        xi = rng.normal(0, 1, (draws, 6)) * np.sqrt(np.exp(log_var[k]))
        final = final @ steps[k] @ geometry.make_pose(geometry.so3_exp(xi[:, :3]), xi[:, 3:])
    nominal = geometry.compose_poses(steps)[-1]
    errors = uncertainty.pair_errors(np.repeat(nominal[None], draws, 0), final)
    sample = np.cov(errors.T)
    scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    assert np.abs(np.diag(sample) / np.diag(predicted) - 1).max() < 0.05
    assert np.abs((sample - predicted) / scale).max() < 0.05
    # breaks the test: the pair covariances simply added up (no adjoint)
    naive = cov.sum(0)
    assert np.abs(np.diag(sample) / np.diag(naive) - 1).max() > 0.5


def test_calibration_of_the_true_covariance_and_of_a_wrong_one() -> None:
    rng = np.random.default_rng(3)
    log_var = rng.uniform(-12, 0, (20000, 6))
    errors = rng.normal(0, 1, log_var.shape) * np.exp(0.5 * log_var)
    good = uncertainty.calibration(errors, log_var)
    assert good["coverage_1sigma"] == pytest.approx(0.6827, abs=0.01)
    assert good["coverage_2sigma"] == pytest.approx(0.9545, abs=0.005)
    assert good["spearman_t"] > 0.5 and good["spearman_r"] > 0.5
    over = uncertainty.calibration(errors, log_var + math.log(4.0))  # sigma twice too large
    assert over["coverage_1sigma"] > 0.95
    flat = uncertainty.calibration(errors, np.zeros_like(log_var))
    assert math.isnan(flat["spearman_t"])
    from scipy.stats import chi2

    assert uncertainty.chi2_6(uncertainty.SIGMA_PROBABILITY[1]) == pytest.approx(7.04, abs=0.01)
    assert uncertainty.chi2_6(0.5) == pytest.approx(chi2.median(6))
    with pytest.raises(ValueError, match="must both be"):
        uncertainty.calibration(errors[:, :3], log_var[:, :3])


def test_the_nll_never_moves_the_pose() -> None:
    """The covariance head reads detached features: the NLL's gradient reaches only
    decoder.uncertainty, and the pose of a model with the head equals one without it."""
    cfg = load_config("tiny-fusion")
    assert cfg["decoder"]["covariance"] == "diagonal" and cfg["loss"]["lambda_nll"] > 0
    torch.manual_seed(0)
    model = DAPPose(cfg).eval()
    b, n = 2, cfg["seq_len"] - 1
    fused = torch.randn(b, n, cfg["bcf"]["fused_dim"], requires_grad=True)
    pose, log_var = model.decoder.forward_parts(fused, torch.randn(b, n))  # the stated step log-variances
    assert log_var.shape == (b, n, 6)
    assert float(log_var.detach().min()) >= LOG_VAR_MIN and float(log_var.detach().max()) <= LOG_VAR_MAX
    gt_rot = geometry.so3_exp(torch.randn(b, n, 3, dtype=torch.float64) * 0.01).float()
    batch = {"rel_trans": torch.randn(b, n, 3), "rel_rot": gt_rot}
    only_nll = {"lambda1": 0.0, "lambda2": 0.0, "lambda_nll": 1.0, "alpha": 0.0}
    loss, parts = total_loss({"pose": pose.detach(), "log_var": log_var}, batch, only_nll)
    assert "nll" in parts
    loss.backward()
    assert fused.grad is None or float(fused.grad.abs().max()) == 0.0
    for name, param in model.decoder.named_parameters():
        touched = param.grad is not None and float(param.grad.abs().max()) > 0
        assert touched == name.startswith("uncertainty"), name
    plain = DAPPose(copy_config(cfg, **{"decoder.covariance": "none", "decoder.covariance_input": "features"})).eval()
    state = {k: v for k, v in model.state_dict().items() if "uncertainty" not in k}
    plain.load_state_dict(state)
    with torch.no_grad():
        np.testing.assert_array_equal(plain.decoder(fused).numpy(), pose.detach().numpy())


def test_train_only_freezes_all_but_the_named_heads(tmp_path) -> None:
    """--init of a model without the head + --train-only decoder.uncertainty: the head is
    new, everything else the file's and frozen."""
    from dap.train import init_from_weights, trainable_prefixes
    from dap.weights import save_weights

    cfg = load_config("tiny-fusion")
    old = DAPPose(copy_config(cfg, **{"decoder.covariance": "none", "decoder.covariance_input": "features"})).eval()
    path = save_weights(old, tmp_path / "old.safetensors", "test")
    new = DAPPose(cfg)
    with pytest.raises(SystemExit, match="not this architecture"):
        init_from_weights(new, path)
    init_from_weights(new, path, ("decoder.uncertainty",))
    for name, value in old.state_dict().items():
        torch.testing.assert_close(new.state_dict()[name], value, rtol=0, atol=0)
    assert trainable_prefixes(copy_config(cfg, **{"train.train_only": ["decoder.uncertainty"]})) == ("decoder.uncertainty",)
    with pytest.raises(ValueError, match="train_only"):
        trainable_prefixes(copy_config(cfg, **{"train.train_only": "decoder"}))


def test_outage_sigma_and_the_plot(tmp_path) -> None:
    rng = np.random.default_rng(4)
    valid = np.ones(300, bool)
    valid[100:160] = False
    log_var = np.where(valid[:, None], -6.0, -1.0) + np.zeros((300, 6))
    errors = rng.normal(0, 1, (300, 6)) * np.exp(0.5 * log_var)
    s = uncertainty.outage_sigma(log_var, valid)
    assert s["sigma_t_outage"] == pytest.approx(math.sqrt(3 * math.exp(-1.0)))
    assert s["sigma_t_fix"] == pytest.approx(math.sqrt(3 * math.exp(-6.0)))
    path = uncertainty.plot_uncertainty(tmp_path / "u.png", errors, log_var, valid, title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_evaluator_reports_calibration_for_a_covariance_model(tmp_path) -> None:
    """dap.evaluate on a model with the head (the tiny_fuse fixture, random weights): per
    sequence the calibration keys and the error / sigma plot; the log-variances it reads
    are the forward's."""
    from conftest import make_kitti_sequence
    from dap.data.kitti import load_sequence
    from dap.evaluate import evaluate_sequences, predict_sequence
    from dap.export import load_exported
    from dap.golden import FIXTURES_DIR

    model, cfg = load_exported(FIXTURES_DIR / "model_tiny_fuse.safetensors")
    assert cfg["decoder"]["covariance"] == "diagonal"
    root = make_kitti_sequence(tmp_path / "data", "00", frames=30, height=cfg["image_height"], width=cfg["image_width"],
                               seed=3, gnss_outages=[8, 9, 10])
    seq = load_sequence(root, "00")
    pred = predict_sequence(model.eval(), seq, cfg, progress=False)
    assert pred["log_var"].shape == (29, 6) and np.isfinite(pred["log_var"]).all()
    summary = evaluate_sequences(model, [seq], cfg, out_dir=tmp_path / "out", progress=False)
    row = summary["sequences"]["00"]
    for key in ("cov_coverage_1sigma", "cov_coverage_2sigma", "cov_spearman_t", "cov_sigma_t_outage"):
        assert key in row and key.replace("cov_", "mean_cov_") in summary
    assert 0.0 <= row["cov_coverage_1sigma"] <= row["cov_coverage_2sigma"] <= 1.0
    assert (tmp_path / "out" / "00_uncertainty.png").exists()


def test_calibrate_covariance_script_scales_the_validation_errors_to_one(tmp_path) -> None:
    """scripts/calibrate_covariance.py: after it, the emitted pairs' mean e^2 / sigma^2 on
    the validation frames it used is 1 per channel, and the pose is unchanged."""
    import subprocess
    import sys

    from conftest import make_kitti_sequence
    from dap.data.kitti import load_sequence
    from dap.evaluate import predict_sequence
    from dap.export import load_exported
    from dap.golden import FIXTURES_DIR

    script = Path(__file__).resolve().parents[1] / "scripts" / "calibrate_covariance.py"
    weights = FIXTURES_DIR / "model_tiny_fuse.safetensors"
    _, cfg = load_exported(weights)
    root = make_kitti_sequence(tmp_path / "data", "00", frames=40, height=cfg["image_height"], width=cfg["image_width"],
                               seed=5, gnss_outages=[30])
    out = tmp_path / "cal.safetensors"
    proc = subprocess.run([sys.executable, str(script), "--weights", str(weights), "--data", str(root), "--sequences", "00",
                           "--val-fraction", "0.5", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    seq = load_sequence(root, "00")
    val = seq.frames_from(seq.num_frames - 20, cfg["imu_per_frame"])
    assert val.num_frames == 20 and len(val.imu) == 19 * cfg["imu_per_frame"] + 1
    np.testing.assert_array_equal(val.poses, seq.poses[-20:])
    before, _ = load_exported(weights)
    after, _ = load_exported(out)
    p0 = predict_sequence(before.eval(), val, cfg, progress=False)
    p1 = predict_sequence(after.eval(), val, cfg, progress=False)
    np.testing.assert_array_equal(p0["poses"], p1["poses"])
    e = uncertainty.pair_errors(geometry.relative_poses(p1["poses"]), geometry.relative_poses(val.poses))
    report = json.loads(proc.stdout[proc.stdout.index("{"):proc.stdout.rindex("}") + 1])
    ratio = np.mean(e * e * np.exp(-p1["log_var"]), axis=0)
    free = [c for c in range(6) if c not in report["clamped"]]
    assert free, report  # the translation channels of this random model are not clamped
    np.testing.assert_allclose(ratio[free], 1.0, rtol=1e-4)
    # a channel pushed into the clamp is named, and stays below what it asked for
    for c in report["clamped"]:
        assert (p1["log_var"][:, c] <= LOG_VAR_MIN).any() or (p1["log_var"][:, c] >= LOG_VAR_MAX).any()
        assert "reach the head's clamp" in proc.stderr
    assert not np.allclose(p0["log_var"], p1["log_var"])


def _step_head_model(seed: int = 0) -> tuple[DAPPose, dict]:
    cfg = copy_config(load_config("tiny-fusion"))
    cfg["decoder"]["covariance_input"] = "features+step_log_var"
    torch.manual_seed(seed)
    return DAPPose(cfg).eval(), cfg


def test_the_step_log_var_input_starts_as_the_head_without_it_then_adds_per_channel() -> None:
    """decoder.covariance_input "features+step_log_var": a zero-initialised Conv1d(1 -> 6)
    of the stated step log-variance is added before the clamp; the pose never reads it."""
    model, cfg = _step_head_model()
    plain_cfg = copy_config(cfg)
    plain_cfg["decoder"]["covariance_input"] = "features"
    plain = DAPPose(plain_cfg).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if "uncertainty_step" not in k})
    assert tuple(model.decoder.uncertainty_step.weight.shape) == (6, 1, 1)
    fused = torch.randn(2, 10, model.bcf.fused_dim)
    step = torch.linspace(-9.0, 0.0, 20).reshape(2, 10)
    with torch.no_grad():
        pose, log_var = model.decode_parts(fused, step)
        want_pose, want = plain.decode_parts(fused)
        assert torch.equal(pose, want_pose) and torch.equal(log_var, want)
        w = torch.tensor([0.5, 0.0, -1.0, 1.0, 2.0, 0.25])
        model.decoder.uncertainty_step.weight.copy_(w.reshape(6, 1, 1))
        model.decoder.uncertainty_step.bias.fill_(0.1)
        pose, log_var = model.decode_parts(fused, step)
    assert torch.equal(pose, want_pose)
    expected = (want + w * step.unsqueeze(-1) + 0.1).clamp(LOG_VAR_MIN, LOG_VAR_MAX)
    torch.testing.assert_close(log_var, expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="gnss_cam_log_var"):
        model.decode_parts(fused)
    with pytest.raises(ValueError, match="gnss_cam_log_var"):
        model.decode_parts(fused, step[:, :5])
    assert torch.equal(model.decode(fused), want_pose)  # the pose alone needs no step input


def test_the_step_log_var_input_needs_the_head_and_the_eskf_source() -> None:
    from dap.config import ConfigError, validate_config

    _, cfg = _step_head_model()
    for key, value, match in (("covariance", "none", "decoder.covariance 'diagonal'"),
                              ("camera_step", "gnss", "prior.camera_step 'eskf'"),
                              ("covariance_input", "features+anything", "must be 'features' or")):
        bad = copy_config(cfg)
        (bad["prior"] if key == "camera_step" else bad["decoder"])[key] = value
        with pytest.raises(ConfigError, match=match):
            validate_config(bad)
