"""The learned fusion's parts: the composed-displacement loss, the GNSS outage augmentation,
the camera-frame GNSS encoder input and its config rules (models/tiny-fusion.json)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dap.config import ConfigError, copy_config, load_config, models_dir, validate_config
from dap.data.windows import drop_gnss
from dap.losses import total_loss, window_displacement_loss
from dap.model import DAPPose

FUSION = models_dir() / "tiny-fusion.json"


def _yaw(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_displacement_loss_by_hand() -> None:
    # Two pairs: 1 m forward, then a 90 degree turn, then 1 m forward in the new frame.
    gt_rot = torch.stack([_yaw(90.0), torch.eye(3)])[None]
    gt = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]])
    assert window_displacement_loss(gt, gt, gt_rot) == 0
    # The second step 0.5 m too long: position 1 exact, position 2 off by 0.5 m along the
    # first frame's x axis (the second frame's z): mean over 2 prefixes x 3 axes = 0.5 / 6.
    pred = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.5]]])
    assert window_displacement_loss(pred, gt, gt_rot).item() == pytest.approx(0.5 / 6)
    # An error on the first step is carried into every later position: 2 x 0.3 / 6.
    pred = torch.tensor([[[0.3, 0.0, 1.0], [0.0, 0.0, 1.0]]])
    assert window_displacement_loss(pred, gt, gt_rot).item() == pytest.approx(0.6 / 6)
    # Errors that cancel over the window cost less: 0.3 m too far on the first step, taken
    # back on the second (the turned frame's x axis is the first frame's -z): only prefix 1
    # is off, 0.3 / 6, against 2 x 0.3 / 6 when nothing takes it back.
    pred = torch.tensor([[[0.0, 0.0, 1.3], [0.0, 0.0, 1.0]]])
    cancel = torch.tensor([[[0.0, 0.0, 1.3], [0.3, 0.0, 1.0]]])
    assert window_displacement_loss(cancel, gt, gt_rot).item() == pytest.approx(0.3 / 6, abs=1e-7)
    assert window_displacement_loss(pred, gt, gt_rot).item() == pytest.approx(0.6 / 6)


def test_the_displacement_term_enters_the_total_loss_with_its_weight() -> None:
    b, n = 2, 10
    g = torch.Generator().manual_seed(0)
    batch = {"rel_trans": torch.randn(b, n, 3, generator=g), "rel_rot": torch.eye(3).expand(b, n, 3, 3).clone()}
    out = {"pose": torch.randn(b, n, 6, generator=g) * 0.01}
    base, parts = total_loss(out, batch, {"lambda_displacement": 0.0})
    assert "displacement" not in parts
    loss, parts = total_loss(out, batch, {"lambda_displacement": 2.0})
    want = window_displacement_loss(out["pose"][..., 3:], batch["rel_trans"], batch["rel_rot"])
    assert parts["displacement"] == pytest.approx(float(want))
    assert float(loss) == pytest.approx(float(base) + 2.0 * float(want), rel=1e-6)


def _batch(b: int = 64, n: int = 10) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    cam = torch.randn(b, n, 3, generator=g)
    rows = torch.randn(b, n, 3, generator=g)
    gnss = torch.cat([rows, rows.norm(dim=-1, keepdim=True)], -1)
    return {"gnss": gnss, "gnss_cam": cam, "gnss_valid": torch.ones(b, n, dtype=torch.bool)}


def test_gnss_dropout_makes_outages_the_way_a_stream_has_them() -> None:
    batch = _batch()
    out = drop_gnss(batch, 1.0, torch.Generator().manual_seed(3))
    assert torch.equal(batch["gnss"], _batch()["gnss"]), "the input batch is left as it was"
    n = batch["gnss"].shape[1]
    whole = held_whole = 0
    for w in range(batch["gnss"].shape[0]):
        lost = out["gnss"][w, :, 3] == 0
        assert lost.any(), "prob 1 drops fixes in every window"
        idx = torch.nonzero(lost).flatten()
        a, e = int(idx[0]), int(idx[-1]) + 1
        assert lost[a:e].all() and not lost[:a].any() and not lost[e:].any(), "one run of pairs"
        assert torch.equal(out["gnss_valid"][w], ~lost)
        assert torch.equal(out["gnss"][w, ~lost], batch["gnss"][w, ~lost])
        assert (out["gnss"][w, lost] == 0).all()
        assert torch.equal(out["gnss_cam"][w, ~lost], batch["gnss_cam"][w, ~lost])
        if a > 0:  # the mean of the steps before the run, as GnssFrame holds
            want = batch["gnss_cam"][w, :a].mean(0)
        elif e < n:
            want = batch["gnss_cam"][w, e]
        else:
            whole += 1
            held_whole += int(bool((out["gnss_cam"][w] != 0).any()))
            want = batch["gnss_cam"][w, 0] if (out["gnss_cam"][w] != 0).any() else torch.zeros(3)
        assert torch.equal(out["gnss_cam"][w, a:e], want.expand(e - a, 3)), w
    assert 0 < held_whole < whole, (held_whole, whole)
    # Deterministic from the generator; prob 0 changes nothing.
    again = drop_gnss(batch, 1.0, torch.Generator().manual_seed(3))
    assert all(torch.equal(out[k], again[k]) for k in out)
    assert drop_gnss(batch, 0.0, torch.Generator().manual_seed(3)) is batch


def test_dropout_rate_follows_the_probability() -> None:
    out = drop_gnss(_batch(b=2000), 0.3, torch.Generator().manual_seed(4))
    dropped = (out["gnss"][..., 3] == 0).any(dim=1).float().mean().item()
    assert abs(dropped - 0.3) < 0.04, dropped


def test_the_camera_frame_encoder_input() -> None:
    model = DAPPose(load_config(FUSION))
    assert model.gnss_in_camera_frame
    batch = _batch(b=2)
    batch["gnss"][0, 4:7] = 0  # an outage: the prior holds, the encoder sees zeros
    x = model.gnss_encoder_input(batch["gnss"], batch["gnss_cam"])
    assert x.shape == (2, 10, 4)
    assert (x[0, 4:7] == 0).all()
    np.testing.assert_allclose(x[..., :3][batch["gnss"][..., 3] > 0], batch["gnss_cam"][batch["gnss"][..., 3] > 0])
    np.testing.assert_allclose(x[..., 3], x[..., :3].norm(dim=-1), rtol=1e-6)
    with pytest.raises(ValueError, match="camera-frame"):
        model.gnss_encoder_input(batch["gnss"], None)
    # The ENU variant reads the rows as they are.
    enu = DAPPose(load_config("tiny"))
    assert not enu.gnss_in_camera_frame and enu.gnss_encoder_input(batch["gnss"], None) is batch["gnss"]


def test_the_encoder_input_changes_the_pose() -> None:
    """The GNSS branch is not inert: another camera-frame step changes the learned output."""
    torch.manual_seed(0)
    model = DAPPose(load_config(FUSION)).eval()
    with torch.no_grad():
        for p in model.decoder.parameters():
            p.normal_(0, 0.1)  # a trained decoder (the head starts at zero)
    b, n, j = 1, 10, 61
    images = torch.rand(b, n + 1, 3, 64, 128)
    imu = torch.randn(b, n, j, 11, 6) * 0.01
    gnss = _batch(b=b)["gnss"]
    cam = _batch(b=b)["gnss_cam"]
    with torch.no_grad():
        steps = torch.zeros(b, n)  # the stated step log-variances (the covariance head's; not the pose's)
        a = model(images, imu, gnss, gnss_cam=cam, align_mode="hard", gnss_cam_log_var=steps)["pose"]
        cam2 = cam.clone()
        cam2[0, 3] += 1.0
        c = model(images, imu, gnss, gnss_cam=cam2, align_mode="hard", gnss_cam_log_var=steps)["pose"]
    # the prior moves pair 3 by exactly the change; the learned part moves pairs 3.. too
    learned = (c - a)[..., 3:] - torch.nn.functional.one_hot(torch.tensor(3), n)[None, :, None] * torch.tensor([1.0, 0, 0])
    assert learned[0, 3:].abs().max() > 1e-4 and learned[0, :3].abs().max() < 1e-6  # causal


def test_camera_frame_needs_the_gnss_step_prior_and_no_gnss_side_dta() -> None:
    cfg = load_config(FUSION)
    validate_config(cfg)
    with pytest.raises(ConfigError, match="gnss.frame"):
        validate_config(copy_config(cfg, **{"gnss.frame": "body"}))
    with pytest.raises(ConfigError, match="gnss_step"):
        validate_config(copy_config(cfg, **{"prior.translation": "gnss_speed"}))
    with pytest.raises(ConfigError, match="rotation"):
        validate_config(copy_config(cfg, **{"dta.score": "cosine"}))


def test_differenced_corrections_cancel_along_the_track() -> None:
    """Composed over a window, the differenced form lands on the prior's positions plus the
    last correction (turned into the world): no error adds up however large c is."""
    from dap import geometry
    from dap.model.motion_prior import MotionPrior

    cfg = load_config(FUSION)
    assert cfg["prior"]["residual_form"] == "differenced_fixes"
    g = torch.Generator().manual_seed(5)
    n = 10
    prior = torch.cat([torch.randn(1, n, 3, generator=g) * 0.05, torch.randn(1, n, 3, generator=g)], -1)
    residual = torch.cat([torch.zeros(1, n, 3), torch.randn(1, n, 3, generator=g) * 2.0], -1)
    fixes = torch.ones(1, n, 4)  # every pair with a fix: "differenced_fixes" is "differenced"
    pose = MotionPrior(cfg).combine(residual, prior, gnss=fixes).double().numpy()[0]
    plain = MotionPrior(copy_config(cfg, **{"prior.residual_form": "differenced"})).combine(residual, prior)
    np.testing.assert_array_equal(pose, plain.double().numpy()[0])
    want = geometry.compose_poses(geometry.euler_trans_to_pose(prior.double().numpy()[0, :, :3],
                                                               prior.double().numpy()[0, :, 3:]))
    got = geometry.compose_poses(geometry.euler_trans_to_pose(pose[:, :3], pose[:, 3:]))
    for k in range(n):
        # frame k+1's position: the prior's plus R_k c_k (c in camera k's frame)
        shift = want[k][:3, :3] @ residual[0, k, 3:].double().numpy()
        np.testing.assert_allclose(got[k + 1][:3, 3], want[k + 1][:3, 3] + shift, atol=1e-5)
    # the direct form adds the corrections up instead
    direct = MotionPrior(copy_config(cfg, **{"prior.residual_form": "direct"})).combine(residual, prior)
    d = direct.double().numpy()[0]
    drift = geometry.compose_poses(geometry.euler_trans_to_pose(d[:, :3], d[:, 3:]))[-1][:3, 3] - want[-1][:3, 3]
    assert np.linalg.norm(drift) > 2.0


def test_differenced_fixes_hold_an_outage_and_restart_the_track() -> None:
    """"differenced_fixes": inside an outage each step is the prior's held step (the
    decoder's translation there is not used); the pair before the outage keeps its
    correction, and after it the corrections refer to the track from where the held steps
    ended: no snap back, nothing taken back across the outage. Without the GNSS rows the
    form refuses to guess."""
    from dap import geometry
    from dap.model.motion_prior import MotionPrior

    prior_module = MotionPrior(load_config(FUSION))
    g = torch.Generator().manual_seed(6)
    n, outage = 10, range(3, 6)
    prior = torch.cat([torch.randn(1, n, 3, generator=g) * 0.05, torch.randn(1, n, 3, generator=g)], -1)
    residual = torch.cat([torch.zeros(1, n, 3), torch.randn(1, n, 3, generator=g)], -1)
    gnss = torch.ones(1, n, 4)
    gnss[0, list(outage)] = 0.0
    pose = prior_module.combine(residual, prior, gnss=gnss).double()[0]
    c = residual[0, :, 3:].double()
    for k in outage:
        np.testing.assert_allclose(pose[k, 3:], prior[0, k, 3:].double(), atol=1e-6)
    np.testing.assert_allclose(pose[6, 3:], (prior[0, 6, 3:] + residual[0, 6, 3:]).double(), atol=1e-6)
    # frame 3 (end of pair 2, the last with a fix) carries c_2 through the outage
    got = geometry.compose_poses(geometry.euler_trans_to_pose(pose[:, :3].numpy(), pose[:, 3:].numpy()))
    p = prior[0].double().numpy()
    track = geometry.compose_poses(geometry.euler_trans_to_pose(p[:, :3], p[:, 3:]))
    np.testing.assert_allclose(got[6][:3, 3], track[6][:3, 3] + got[2][:3, :3] @ c[2].numpy(), atol=1e-5)
    # from pair 6 on, frame k+1 sits at frame 6's position + the prior's steps + R_k c_k
    for k in range(6, n):
        from_six = np.linalg.inv(track[6]) @ track[k + 1]
        want = got[6][:3, 3] + got[6][:3, :3] @ from_six[:3, 3] + got[k][:3, :3] @ c[k].numpy()
        np.testing.assert_allclose(got[k + 1][:3, 3], want, atol=1e-5)
    with pytest.raises(ValueError, match="GNSS rows"):
        prior_module.combine(residual, prior)


def test_track_corrections_make_the_prior_the_truth(kitti_root) -> None:
    """With the decoder giving exactly the carried fast correction c*_k = Rrel_k E_(k+1) and
    the window starting from E_s, every pair's step is the ground truth's up to the slow
    part's step (a few cm per pair at most here)."""
    from dap.data.kitti import load_sequence
    from dap.data.windows import WindowDataset, track_corrections
    from dap.model.motion_prior import MotionPrior

    cfg = load_config(FUSION)
    seq = load_sequence(kitti_root, "00")
    ds = WindowDataset.from_config([seq], cfg, stride=7, delay=0)
    seg = ds.segments[0]
    prior_module = MotionPrior(cfg)
    n = cfg["seq_len"] - 1
    for i in range(len(ds)):
        item = ds[i]
        f = int(item["frame_index"])
        corr = torch.from_numpy(seg.track_correction[f + 1:f + n + 1])
        c = (item["rel_rot"] @ corr[..., None])[..., 0]
        prior = torch.cat([item["rel_euler"], item["gnss_cam"]], -1)[None]
        pose = prior_module.combine(torch.cat([torch.zeros(n, 3), c], -1)[None], prior, item["correction_start"][None],
                                    item["gnss"][None])
        assert float((pose[0, :, 3:] - item["rel_trans"]).abs().max()) < 0.05
    # the fast part has no mean left over a stretch of the slow window's length
    fast = track_corrections(seq.poses, seg.gnss_cam)
    assert np.abs(fast).max() > 1e-3 and np.abs(fast.mean(axis=0)).max() < np.abs(fast).max() / 5


def test_a_stream_carries_the_emitted_correction() -> None:
    """carry_corrections: the emitted corrections cancel along the whole stream, however
    much the windows disagree about a pair's correction."""
    from dap import geometry
    from dap.evaluate import carry_corrections

    g = np.random.default_rng(0)
    w, n = 30, 10
    pairs = w + n - 1
    prior = np.concatenate([g.normal(0, 0.02, (pairs, 3)), g.normal(0, 1.0, (pairs, 3))], 1)
    corr_windows = g.normal(0, 1.0, (w, n, 3))  # every window its own corrections
    pose_windows = np.stack([prior[k:k + n] for k in range(w)])
    pose_windows = torch.from_numpy(pose_windows)
    from dap.model.motion_prior import differenced_translation
    residual = torch.from_numpy(corr_windows)
    pose_windows = differenced_translation(pose_windows + torch.cat([torch.zeros_like(residual), residual], -1),
                                           residual).numpy()
    relative = carry_corrections(pose_windows, corr_windows)
    emitted = np.concatenate([corr_windows[0], corr_windows[1:, -1]])
    want = geometry.compose_poses(geometry.euler_trans_to_pose(prior[:, :3], prior[:, 3:]))
    got = geometry.compose_poses(geometry.euler_trans_to_pose(relative[:, :3], relative[:, 3:]))
    for k in range(pairs):
        np.testing.assert_allclose(got[k + 1][:3, 3], want[k + 1][:3, 3] + want[k][:3, :3] @ emitted[k], atol=1e-9)


def test_gnss_noise_augmentation_moves_the_fixes_not_the_truth(kitti_root) -> None:
    """Extra noise on the fixes changes the steps and the carried correction so that the
    ground truth is still prior + c* - Rrel^T c*_(k-1), with c* the correction of the noisy
    track: the targets stay consistent, only the prior gets worse."""
    from torch.utils.data import DataLoader
    from dap.data.kitti import load_sequence
    from dap.data.windows import WindowDataset, add_gnss_noise
    from dap.model.motion_prior import MotionPrior

    cfg = load_config(FUSION)
    seq = load_sequence(kitti_root, "00")
    ds = WindowDataset.from_config([seq], cfg, stride=5, delay=0)
    seg = ds.segments[0]
    batch = next(iter(DataLoader(ds, batch_size=len(ds))))
    noisy = add_gnss_noise(batch, 1.0, [1.0, 2.0], torch.Generator().manual_seed(0))
    assert not torch.equal(noisy["gnss_cam"], batch["gnss_cam"])
    # the first fix is noisy too: the carried correction takes it back (absolute noise, the
    # same for every window that holds the frame, not relative to each window's start)
    assert (noisy["correction_start"] - batch["correction_start"]).abs().max() > 0.05
    n = cfg["seq_len"] - 1
    prior_module = MotionPrior(cfg)
    # recover the per-frame noise from the first frame's carried correction and the steps
    m0 = batch["correction_start"] - noisy["correction_start"]
    for w in range(len(ds)):
        f = int(batch["frame_index"][w])
        rot = batch["rel_rot"][w].double()
        frame = torch.eye(3, dtype=torch.float64)
        m = m0[w].double()
        corr = []
        for k in range(n):
            # noise of frame k+1 in camera k's frame: previous noise carried, plus the step change
            step = (noisy["gnss_cam"][w, k] - batch["gnss_cam"][w, k]).double()
            m_next = m + step  # camera k's frame
            e = torch.from_numpy(seg.track_correction[f + k + 1]).double()
            corr.append(rot[k] @ e - m_next)
            m = rot[k].T @ m_next  # into camera k+1's frame
            frame = frame @ rot[k]
        c = torch.stack(corr).float()
        prior = torch.cat([batch["rel_euler"][w], noisy["gnss_cam"][w]], -1)[None]
        pose = prior_module.combine(torch.cat([torch.zeros(n, 3), c], -1)[None], prior,
                                    noisy["correction_start"][w][None], batch["gnss"][w][None])
        assert float((pose[0, :, 3:] - batch["rel_trans"][w]).abs().max()) < 0.05


def test_init_from_weights_loads_an_export_of_the_same_architecture(tmp_path) -> None:
    """dap.train --init: the export's tensors, exactly; another architecture is one error line."""
    from dap.train import init_from_weights
    from dap.weights import save_weights

    src = DAPPose(load_config(FUSION))
    with torch.no_grad():
        for p in src.decoder.parameters():
            p.normal_()
    path = save_weights(src, tmp_path / "src.safetensors", "test")
    dst = DAPPose(load_config(FUSION))
    init_from_weights(dst, path)
    for (name, a), (_, b) in zip(src.state_dict().items(), dst.state_dict().items()):
        if not name.endswith("num_batches_tracked"):
            assert torch.equal(a, b), name
    with pytest.raises(SystemExit, match="not this architecture"):
        init_from_weights(DAPPose(load_config("paper")), path)
