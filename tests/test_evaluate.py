"""Evaluation protocol: stride-1 causal sliding windows composed into a trajectory."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_kitti_sequence
from dap import geometry
from dap.config import load_config
from dap.data.kitti import load_sequence
from dap.data.windows import WindowDataset
from dap.evaluate import (
    constant_velocity_errors,
    evaluate_sequences,
    learning_free_errors,
    mean_motion,
    predict_sequence,
    predict_sequence_windowed,
)
from dap.metrics import kitti_errors
from dap.model import DAPPose


class ReplayModel(torch.nn.Module):
    """Returns the ground-truth relative poses of the window it is shown, in call order.

    Pairs other than the newest are corrupted in every window after the first: the protocol
    must only use each later window's newest pair, so the trajectory must stay exact.
    """

    def __init__(self, relative: np.ndarray, n_pairs: int, shift_index: int) -> None:
        super().__init__()
        self.relative = torch.tensor(relative, dtype=torch.float32)
        self.n_pairs = n_pairs
        self.shift_index = shift_index
        self.window = 0

    def forward(self, images, imu, gnss, imu_valid=None, pair_dt=None, gnss_cam=None):  # noqa: ANN001 - mimics DAPPose
        batch = images.shape[0]
        poses = torch.stack([self.relative[w : w + self.n_pairs] for w in range(self.window, self.window + batch)])
        poses[1 if self.window == 0 else 0 :, :-1] += 1.0
        self.window += batch
        shift = torch.full((batch, self.n_pairs), self.shift_index, dtype=torch.int64)
        return {"pose": poses, "shift_v": shift, "shift_g": shift}


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory):
    # ~8 m/s for 15 s: 120 m, long enough for the 100 m KITTI segments.
    root = make_kitti_sequence(tmp_path_factory.mktemp("eval-data"), "00", frames=150, seed=5)
    return load_sequence(root, "00")


def gt_relative(seq) -> np.ndarray:
    rel = geometry.relative_poses(seq.poses)
    return np.concatenate([geometry.matrix_to_euler(rel[:, :3, :3]), rel[:, :3, 3]], axis=1)


def test_sliding_window_uses_first_window_then_newest_pair(sequence) -> None:
    cfg = load_config("tiny")
    model = ReplayModel(gt_relative(sequence), cfg["seq_len"] - 1, shift_index=7 - cfg["offset_min"])
    pred = predict_sequence_windowed(model, sequence, cfg, delay=7, batch_size=4)
    assert pred["relative"].shape == (len(sequence.poses) - 1, 6)
    np.testing.assert_allclose(pred["poses"], sequence.poses, atol=1e-4)
    np.testing.assert_array_equal(pred["shift_v"], np.full(len(sequence.poses) - 1, 7.0))


def test_evaluate_writes_poses_and_plots(sequence, tmp_path: Path) -> None:
    cfg = load_config("tiny")
    model = ReplayModel(gt_relative(sequence), cfg["seq_len"] - 1, shift_index=-cfg["offset_min"])
    summary = evaluate_sequences(model, [sequence], cfg, delay=0, out_dir=tmp_path, progress=False, tag="_d0",
                                 windowed=True)
    row = summary["sequences"]["00"]
    assert row["t_rel"] < 1e-3 and row["r_rel"] < 1e-2
    assert row["shift_v_acc"] == 1.0
    for name in ("00_d0.txt", "00_d0_tum.txt", "00_d0.png"):
        assert (tmp_path / name).stat().st_size > 0
    kitti_rows = np.loadtxt(tmp_path / "00_d0.txt")
    assert kitti_rows.shape == (len(sequence.poses), 12)


def test_constant_velocity_baseline_against_a_hand_composition(sequence) -> None:
    # Exact on a straight line at constant speed (one step of 1 m along z, 200 frames).
    line = np.repeat(np.eye(4)[None], 200, axis=0)
    line[:, 2, 3] = np.arange(200.0)
    straight = dataclasses.replace(sequence, poses=line, times=np.arange(200) * 0.1)
    motion = mean_motion([straight])
    np.testing.assert_allclose(motion, [0, 0, 0, 0, 0, 1.0], atol=1e-12)
    cv = constant_velocity_errors([straight], motion)
    assert cv["mean_t_rel"] < 1e-9 and cv["mean_r_rel"] < 1e-9
    # On the fabricated sequence: the mean step repeated from the first pose, composed here
    # with plain matrix products, scored by the same metric.
    motion = mean_motion([sequence])
    step = geometry.euler_trans_to_pose(motion[None, :3], motion[None, 3:])[0]
    poses = [sequence.poses[0]]
    for _ in range(len(sequence.poses) - 1):
        poses.append(poses[-1] @ step)
    want = kitti_errors(sequence.poses, np.array(poses))
    cv = constant_velocity_errors([sequence], motion)
    assert cv["mean_t_rel"] == pytest.approx(want["t_rel"], rel=1e-9) and cv["mean_t_rel"] > 1.0
    assert cv["mean_r_rel"] == pytest.approx(want["r_rel"], rel=1e-9)


def test_cli_on_exported_weights_matches_the_pose_file_score(sequence, tmp_path: Path, capsys) -> None:
    """`dap.evaluate --weights` (the runtime's file) and `dap.metrics` agree on the same poses."""
    from dap.evaluate import main as evaluate_main
    from dap.export import main as export_main
    from dap.metrics import main as metrics_main

    assert export_main(["--config", "tiny", "--seed", "1", "--no-onnx", "--out", str(tmp_path / "exp")]) == 0
    out = tmp_path / "eval"
    assert evaluate_main(["--weights", str(tmp_path / "exp" / "model.safetensors"), "--data", str(sequence.root),
                          "--sequences", "00", "--imu-delay", "0.1", "--out", str(out), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())[0]
    assert metrics["delay_samples"] == 10
    capsys.readouterr()
    gt = tmp_path / "gt.txt"
    np.savetxt(gt, sequence.poses[:, :3, :].reshape(-1, 12))
    assert metrics_main(["--gt", str(gt), "--est", str(out / "00_delay10.txt")]) == 0
    printed = capsys.readouterr().out
    assert f"t_rel {metrics['sequences']['00']['t_rel']:.3f} %" in printed


def _small(cfg: dict, **changes) -> dict:
    """tiny at 32x64 with a narrower shift range (fast), plus the given top-level changes."""
    cfg = json.loads(json.dumps(cfg))
    cfg.update(image_height=32, image_width=64, offset_min=-6, offset_max=6, **changes)
    return cfg


def _short(sequence, frames: int = 40):
    return type(sequence)(**{**sequence.__dict__, "times": sequence.times[:frames], "poses": sequence.poses[:frames],
                             "imu": sequence.imu[:(frames - 1) * 10 + 1], "gnss_lla": sequence.gnss_lla[:frames],
                             "image_paths": sequence.image_paths[:frames]})


@pytest.mark.parametrize("variant", ["rotation_window", "cosine_window", "pair_dta", "no_dta", "no_prior", "vi",
                                     "gnss_step"])
def test_cached_evaluation_equals_the_windowed_protocol(sequence, variant: str) -> None:
    """Encoding each pair once per sequence gives the poses and shifts of running every
    window through the whole model (for the contexts a window holds: not "stream")."""
    cfg = load_config("tiny")
    cfg["prior"]["translation"] = "gnss_speed"  # the window context leaves per-pair choices open
    window_dta = {**cfg["dta"], "context": "window"}
    changes = {
        "rotation_window": {"dta": window_dta},
        "cosine_window": {"dta": {**window_dta, "score": "cosine"}},
        "pair_dta": {"dta": {**cfg["dta"], "context": "pair", "score": "cosine"}},
        "no_dta": {"use_dta": False},
        "no_prior": {"dta": window_dta, "prior": {"rotation": "none", "translation": "none"}},
        "vi": {"dta": window_dta, "modalities": "VI", "prior": {"rotation": "gyro", "translation": "none"}},
        # the camera-frame GNSS steps come from the per-pair choices: the windowed reference
        # is fed the cached path's steps
        "gnss_step": {"dta": {**cfg["dta"], "context": "pair"}, "prior": {**cfg["prior"], "translation": "gnss_step"}},
    }[variant]
    cfg = _small(cfg, **changes)
    torch.manual_seed(3)
    model = DAPPose(cfg).eval()
    # A non-zero residual head, so the decoder's part is compared too.
    torch.nn.init.normal_(model.decoder.head.weight, std=0.05)
    short = _short(sequence)
    fast = predict_sequence(model, short, cfg, delay=3, batch_size=5, progress=False)
    assert ("gnss_cam" in fast) == (variant == "gnss_step")
    ref = predict_sequence_windowed(model, short, cfg, delay=3, batch_size=4, gnss_cam=fast.get("gnss_cam"))
    np.testing.assert_allclose(fast["relative"], ref["relative"], atol=2e-6)
    for key in ("shift_v", "shift_g"):
        np.testing.assert_array_equal(np.nan_to_num(fast[key], nan=-99), np.nan_to_num(ref[key], nan=-99))


def test_stream_context_runs_over_the_whole_sequence(sequence) -> None:
    """dta.context "stream": every pair's choice sees the scores of all pairs before it, not
    just its window's: the 11-frame evaluation chooses what one window over the whole
    sequence chooses."""
    cfg = _small(load_config("tiny"))
    cfg["dta"]["memory_pairs"] = 15
    torch.manual_seed(4)
    model = DAPPose(cfg).eval()
    short = _short(sequence)
    fast = predict_sequence(model, short, cfg, delay=-2, batch_size=5, progress=False)
    whole = _small(load_config("tiny"), seq_len=short.num_frames)
    whole["dta"]["memory_pairs"] = 15
    one = WindowDataset.from_config([short], whole, stride=1, delay=-2)[0]
    long_model = DAPPose(whole).eval()
    long_model.load_state_dict(model.state_dict())
    with torch.no_grad():
        out = long_model(one["images"][None], one["imu"][None], one["gnss"][None], imu_valid=one["imu_valid"][None],
                    pair_dt=one["pair_dt"][None])
    np.testing.assert_array_equal(fast["shift_v"], out["shift_v"][0].numpy() + cfg["offset_min"])
    # and a window alone would have chosen differently somewhere (the test has teeth)
    ref = predict_sequence_windowed(model, short, cfg, delay=-2, batch_size=4)
    assert (ref["shift_v"] != fast["shift_v"]).any()


def test_untrained_model_with_the_prior_scores_like_the_learning_free_fusion(sequence) -> None:
    """The decoder starts as a zero residual: with DTA off the model is the gyro rotation
    plus the GNSS-speed chord, and its rotation equals the gyro baseline's."""
    cfg = _small(load_config("tiny"), use_dta=False)
    model = DAPPose(cfg).eval()
    pred = predict_sequence(model, sequence, cfg, delay=0, progress=False)
    baselines = learning_free_errors([sequence], cfg, delay=0)
    from dap.metrics import kitti_errors

    err = kitti_errors(sequence.poses, pred["poses"])
    assert err["r_rel"] == pytest.approx(baselines["gyro"]["mean_r_rel"], rel=1e-3)
