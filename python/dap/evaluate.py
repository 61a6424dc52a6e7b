"""Evaluate a checkpoint: `python -m dap.evaluate --checkpoint RUN/best.pt --data DIR`.

Protocol (DESIGN.md section 7): stride-1 causal sliding windows over whole sequences; the
first window contributes its N poses, every later window only its newest pair. The
relative poses are composed into a trajectory and scored with the KITTI devkit metrics.
The DTA shift accuracy is the share of pairs whose estimated shift is within one IMU
sample of the injected delay.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from dap import geometry, uncertainty
from dap.baselines import BASELINE_LABELS, baseline_relative_poses, measure_imu_lag
from dap.cli import UserError, add_debug_flag, command
from dap.data.kitti import KittiSequence, load_sequence
from dap.data.windows import WindowDataset, gnss_pairs, sequence_camera_steps
from dap.ins import camera_step_source
from dap.model import needs_gnss_cam_log_var
from dap.model.dta import _guard_valid, stream_context
from dap.timing import IMU_RATE_HZ  # delays are counted in 10 ms IMU samples (docs/DESIGN.md section 2)

from dap.metrics import kitti_errors, plot_trajectory, rpe_errors, shift_accuracy, write_kitti_poses, write_tum_poses

# Per-frame columns beside the KITTI segment metrics (dap.metrics.rpe_errors): RPE over 1
# and 10 frames, translation RMSE (m) and rotation RMSE (deg).
RPE_KEYS = ("rpe1_t", "rpe1_r", "rpe10_t", "rpe10_r")


def pose_errors(gt: np.ndarray, est: np.ndarray) -> dict[str, float]:
    """t_rel (%), r_rel (deg/100 m) and the RPE columns of one sequence."""
    err = kitti_errors(gt, est, extras=False)
    return {"t_rel": float(err["t_rel"]), "r_rel": float(err["r_rel"]), **rpe_errors(gt, est)}


# The predicted covariance's calibration per sequence (dap.uncertainty.calibration), for
# models with decoder.covariance.
COVARIANCE_KEYS = ("cov_coverage_1sigma", "cov_coverage_2sigma", "cov_spearman_t", "cov_spearman_r", "cov_nll",
                   "cov_sigma_t_fix", "cov_sigma_t_outage")


def mean_errors(per_seq: dict[str, dict[str, float]]) -> dict[str, float]:
    """mean_t_rel, mean_r_rel and mean_<rpe key>: means of the per-sequence values (NaN ones,
    e.g. sequences under 100 m for t_rel, left out)."""
    out = {}
    for key in ("t_rel", "r_rel", *RPE_KEYS, *COVARIANCE_KEYS):
        if key in COVARIANCE_KEYS and not any(key in r for r in per_seq.values()):
            continue
        values = [r[key] for r in per_seq.values() if key in r and not math.isnan(r[key])]
        out[f"mean_{key}"] = float(np.mean(values)) if values else math.nan
    return out


def _shifts_in_samples(parts: list[np.ndarray], cfg: dict[str, Any], pairs: int) -> np.ndarray:
    """Per-window (W, N) candidate indices -> (F-1,) shifts in samples (NaN if no branch)."""
    if not parts:
        return np.full(pairs, np.nan)
    windows = np.concatenate(parts)
    return np.concatenate([windows[0], windows[1:, -1]]).astype(np.float64) + cfg["offset_min"]


def carry_corrections(pose_windows: np.ndarray, correction_windows: np.ndarray,
                      gnss_valid: np.ndarray | None = None, both_fixes: bool = False) -> np.ndarray:
    """The emitted relative poses (P, 6) of a stream whose model has the "differenced"
    residual (motion_prior.RESIDUAL_FORMS), from per-window poses (W, N, 6) and the
    decoder's corrections (W, N, 3).

    Inside a window pair k's step takes back c_(k-1) of the same window; a stream takes
    back the correction it emitted for pair k-1 instead (in the previous window), so the
    emitted corrections cancel exactly along the whole stream, not only inside a window:
    t_k += Rrel_(k-1)^T (c_(k-1)^(this window) - c_(k-1)^(emitted)). The Rust stream
    engine carries the same correction from window to window.

    Only for pairs with a GNSS fix (gnss_valid (P,), default all): in an outage the window's
    own step stands (there is no GNSS track to stay on, the network's step bridges it), and
    what it adds up to becomes part of the track the corrections refer to afterwards, so
    nothing snaps back when the fixes return. both_fixes ("differenced_fixes"): only for
    pairs whose previous pair has a fix too, as inside the window
    (motion_prior.differenced_translation)."""
    n = pose_windows.shape[1]
    relative = np.concatenate([pose_windows[0], pose_windows[1:, -1]]).astype(np.float64)
    emitted = np.concatenate([correction_windows[0], correction_windows[1:, -1]]).astype(np.float64)
    if len(pose_windows) > 1 and n >= 2:
        later = np.arange(n, len(relative))  # pairs emitted by windows 1..W-1 (their newest)
        rot = geometry.euler_to_matrix(relative[later - 1, :3])
        delta = correction_windows[1:, -2].astype(np.float64) - emitted[later - 1]
        if gnss_valid is not None:
            valid = np.asarray(gnss_valid, dtype=bool)
            carry = valid[later] & valid[later - 1] if both_fixes else valid[later]
            delta = delta * carry[:, None]
        relative[later, 3:] += np.einsum("pji,pj->pi", rot, delta)
    return relative.astype(pose_windows.dtype)


def _finish(seq: KittiSequence, pose_windows: np.ndarray, shift_parts: dict[str, list[np.ndarray]],
            cfg: dict[str, Any], delay: int, correction_windows: np.ndarray | None = None,
            gnss_valid: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-window (W, N, 6) poses and (W, N) shifts -> the protocol's per-pair outputs."""
    # First window: all N pairs; every later window: only its newest pair.
    if correction_windows is not None:
        both_fixes = (cfg.get("prior") or {}).get("residual_form") == "differenced_fixes"
        relative = carry_corrections(pose_windows, correction_windows, gnss_valid, both_fixes)
    else:
        relative = np.concatenate([pose_windows[0], pose_windows[1:, -1]])
    shifts = {key: _shifts_in_samples(parts, cfg, len(relative)) for key, parts in shift_parts.items()}
    result: dict[str, np.ndarray] = {"relative": relative, **shifts}
    result["true_shift"] = np.full(len(relative), float(delay))
    rel_poses = geometry.euler_trans_to_pose(relative[:, :3], relative[:, 3:])
    result["poses"] = geometry.compose_poses(rel_poses, start=seq.poses[0])
    assert len(relative) == len(seq.poses) - 1
    return result


@torch.inference_mode()
def predict_sequence(
    model: torch.nn.Module,
    seq: KittiSequence,
    cfg: dict[str, Any],
    delay: int = 0,
    batch_size: int = 64,
    device: str = "cpu",
    progress: bool = True,
    visual_cache: dict[str, torch.Tensor] | None = None,
) -> dict[str, np.ndarray]:
    """The sliding-window protocol, encoding every frame pair and its IMU candidates once.

    visual_cache: per sequence name, this model's visual features of every pair; they do
    not depend on the IMU delay, so an evaluation at several delays encodes the images once.

    A pair's visual feature and its candidates' inertial features are the same in each of
    the N windows that hold it (as in the Rust stream engine), so they are computed once
    per sequence and delay and gathered per window; the GNSS encoder, DTA, BCF, decoder
    and prior then run per window. Same outputs as `predict_sequence_windowed` (tested).

    Returns `relative` (F-1, 6) network outputs, `shift_v`/`shift_g` (F-1,) estimated shifts
    in samples (NaN where the branch has none), `true_shift` (F-1,), `poses` (F, 4, 4).
    """
    model.eval()
    dataset = WindowDataset.from_config([seq], cfg, stride=1, delay=delay, cache_images=False)
    n = cfg["seq_len"] - 1
    pairs = seq.num_frames - 1
    windows = pairs - n + 1
    if windows < 1:
        raise ValueError(f"sequence {seq.name} has {seq.num_frames} frames, fewer than a window of {n + 1}")
    segment = dataset.segments[0]
    bar = tqdm(total=pairs + windows, desc=f"eval {seq.name}", disable=not progress, leave=False)

    # Visual features of every pair, a chunk of frames at a time (bounded memory).
    if visual_cache is not None and seq.name in visual_cache:
        f_v_all = visual_cache[seq.name]
        bar.update(pairs)
    else:
        f_v = []
        cache = dataset._caches[0]
        for first in range(0, pairs, batch_size):
            frames = np.arange(first, min(first + batch_size, pairs) + 1)
            images = torch.from_numpy(cache.get(frames).transpose(0, 3, 1, 2).astype(np.float32) / 255.0)
            stacked = torch.cat([images[:-1], images[1:]], dim=1)[None].to(device)  # (1, P_chunk, 6, H, W)
            f_v.append(model.encode_visual_pairs(stacked)[0])
            bar.update(len(frames) - 1)
        f_v_all = torch.cat(f_v)  # (P, D_V)
        if visual_cache is not None:
            visual_cache[seq.name] = f_v_all

    imu_np, valid_np = dataset.pair_candidates(0, delay)
    imu_all = torch.from_numpy(imu_np).to(device)  # (P, J, L, 6)
    valid_all = torch.from_numpy(valid_np).to(device)
    if not model.use_dta:
        imu_all = imu_all[:, model.zero_index:model.zero_index + 1]
    f_i_all = torch.cat([model.encode_inertial(imu_all[i:i + 256][None])[0] for i in range(0, pairs, 256)])
    gnss_all = torch.from_numpy(segment.gnss).to(device)
    dt_all = torch.from_numpy(segment.pair_dt).to(device)
    rotvecs_all = model.prior_rotvecs(imu_all[None], dt_all[None])
    sim_v_all = context_v_all = None
    if model.use_dta:
        sim_v_all = torch.cat([
            model.dta_v.pair_similarity(f_v_all[None, i:i + 256], f_i_all[None, i:i + 256], valid_all[None, i:i + 256],
                                        None if rotvecs_all is None else rotvecs_all[:, i:i + 256])[0]
            for i in range(0, pairs, 256)
        ])
        if model.dta_v.context == "stream":
            # the stream's scores run over the whole sequence, not restarted per window
            context_v_all = stream_context(sim_v_all[None], valid_all[None], model.dta_v.memory_pairs)[0][0]

    gnss_cam_all = gnss_cam_log_var_all = None
    if model.prior.translation == "gnss_step":
        choice = pair_choices(model, sim_v_all, context_v_all, valid_all)
        cam, cam_log_var = sequence_gnss_cam(seq, segment, rotvecs_all[0], choice, cfg, imu_np)
        gnss_cam_all = torch.from_numpy(cam).to(device)
        gnss_cam_log_var_all = torch.from_numpy(cam_log_var).to(device)

    outputs: list[np.ndarray] = []
    differenced = model.prior.enabled and model.prior.differenced
    corrections: list[np.ndarray] = []
    log_vars: list[np.ndarray] = []
    shift_parts: dict[str, list[np.ndarray]] = {"shift_v": [], "shift_g": []}
    margin_parts: dict[str, list[np.ndarray]] = {"margin_v": [], "margin_g": []}
    for first in range(0, windows, batch_size):
        starts = torch.arange(first, min(first + batch_size, windows), device=device)
        idx = starts[:, None] + torch.arange(n, device=device)[None]  # (B, N) pair indices
        f_v_w, f_i_w = f_v_all[idx], f_i_all[idx]
        gnss_w = gnss_all[idx]
        gnss_cam_w = None if gnss_cam_all is None else gnss_cam_all[idx]
        f_g = model.encode_gnss(model.gnss_encoder_input(gnss_w, gnss_cam_w)) if model.has_gnss else None
        al = model.align(f_v_w, f_i_w, f_g, valid_all[idx] if model.use_dta else None,
                         pair_sim_v=None if sim_v_all is None else sim_v_all[idx],
                         context_sim_v=None if context_v_all is None else context_v_all[idx])
        cam_log_var_w = None if gnss_cam_log_var_all is None else gnss_cam_log_var_all[idx]
        pose, log_var = model.decode_parts(model.fuse(f_v_w, al["align_v"], al["align_g"], f_g), cam_log_var_w)
        if log_var is not None:
            log_vars.append(log_var.float().cpu().numpy())
        if differenced:
            corrections.append(pose[..., 3:].float().cpu().numpy())
        if model.prior.enabled:
            rotvecs = None if rotvecs_all is None else rotvecs_all[0][idx]
            pose = model.prior.combine(pose, model.prior_from_rotvecs(rotvecs, al.get("weights_v"), gnss_w, gnss_cam_w),
                                       gnss=gnss_w)
        outputs.append(pose.float().cpu().numpy())
        for key in shift_parts:
            if key in al:
                shift_parts[key].append(al[key].cpu().numpy())
        for branch in ("v", "g"):
            if f"sim_{branch}" in al:
                margin_parts[f"margin_{branch}"].append(selection_margins(al[f"sim_{branch}"], valid_all[idx]))
        bar.update(len(starts))
    bar.close()
    result = _finish(seq, np.concatenate(outputs), shift_parts, cfg, delay,
                     np.concatenate(corrections) if differenced else None, segment.gnss[:, 3] > 0)
    if log_vars:
        # each emitted pair's predicted log-variances (decoder.covariance), as its pose
        windows_lv = np.concatenate(log_vars)
        result["log_var"] = np.concatenate([windows_lv[0], windows_lv[1:, -1]]).astype(np.float64)
    for key, parts in margin_parts.items():
        if parts:
            # how far each emitted pair's choice led the runner-up (near ties may flip between runtimes)
            w = np.concatenate(parts)
            result[key] = np.concatenate([w[0], w[1:, -1]])
    if gnss_cam_all is not None:
        result["gnss_cam"] = gnss_cam_all.cpu().numpy()
    return result


def selection_margins(scores: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
    """(B, N, J) the scores a selection saw -> (B, N) best minus second-best valid score
    (inf with one valid candidate)."""
    ok = _guard_valid(valid)
    masked = scores.masked_fill(~ok, float("-inf"))
    top = masked.topk(min(2, scores.shape[-1]), dim=-1).values
    if top.shape[-1] < 2:
        return np.full(scores.shape[:2], np.inf)
    gap = top[..., 0] - top[..., 1]
    return torch.where(torch.isinf(top[..., 1]), torch.full_like(gap, float("inf")), gap).cpu().numpy()


def pair_choices(model: torch.nn.Module, sim_v_all: torch.Tensor | None, context_v_all: torch.Tensor | None,
                 valid_all: torch.Tensor) -> torch.Tensor:
    """(P,) the candidate each pair's prior uses, where that does not depend on the window:
    index 0 of the encoded candidates without DTA (the shift-0 window), else the masked
    argmax of the pair's own (context "pair") or the stream's (context "stream") scores."""
    if not model.use_dta:
        return torch.zeros(valid_all.shape[0], dtype=torch.int64, device=valid_all.device)
    scores = context_v_all if model.dta_v.context == "stream" else sim_v_all
    if model.dta_v.context == "window" or scores is None:
        raise ValueError("per-pair choices need dta.context 'pair' or 'stream'")
    return model.dta_v.choose(scores, valid_all)


def sequence_gnss_cam(seq: KittiSequence, segment: Any, rotvecs: torch.Tensor, choice: torch.Tensor,
                      cfg: dict[str, Any] | None = None,
                      imu: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) float32 camera-frame steps of a whole sequence (the "gnss_step" prior's input),
    and (P,) float32 the log-variances their source states (NaN for "gnss"):
    the stream's orientation is composed from each pair's chosen gyro rotation (rotvecs
    (P, J, 3) float64), started at the sequence's first ground-truth pose as the evaluated
    trajectory is. prior.camera_step "gnss": the differenced fixes (dap.geometry.GnssFrame);
    "eskf": the stream's own GNSS/INS filter fed each pair's chosen IMU candidate of `imu`
    (P, J, L, 6) (dap.ins.EskfFrame)."""
    phi = rotvecs.gather(1, choice[:, None, None].expand(-1, 1, 3))[:, 0]
    rotations = geometry.so3_exp(phi.to(torch.float64)).cpu().numpy()
    pairs = len(rotations)
    source = camera_step_source(cfg)
    chosen = None
    if source == "eskf":
        if imu is None:
            raise ValueError('prior.camera_step "eskf" needs the pairs\' IMU candidates')
        chosen = imu[np.arange(pairs), choice.cpu().numpy()]  # (P, L, 6): the candidate each pair's prior uses
    return sequence_camera_steps(seq, source, rotations, segment.gnss[:pairs, :3].astype(np.float64),
                                 segment.gnss_valid[:pairs], chosen, segment.pair_dt[:pairs])


@torch.inference_mode()
def predict_sequence_windowed(
    model: torch.nn.Module,
    seq: KittiSequence,
    cfg: dict[str, Any],
    delay: int = 0,
    batch_size: int = 16,
    device: str = "cpu",
    gnss_cam: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Reference for `predict_sequence`: the same protocol, every window run from its raw
    inputs through the whole model (slow: each pair is encoded N times). With
    dta.context "stream" each window is its own stream here (forward sees one window),
    so only the other contexts give `predict_sequence`'s outputs. gnss_cam (P, 3): the
    camera-frame GNSS steps to feed (default: the windows' own, oriented by the ground
    truth as in training)."""
    model.eval()
    dataset = WindowDataset.from_config([seq], cfg, stride=1, delay=delay)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    outputs: list[np.ndarray] = []
    corrections: list[np.ndarray] = []
    shift_parts: dict[str, list[np.ndarray]] = {"shift_v": [], "shift_g": []}
    n = cfg["seq_len"] - 1
    for batch in loader:
        cam = batch["gnss_cam"]
        if gnss_cam is not None:
            idx = batch["frame_index"][:, None] + torch.arange(n)[None]
            cam = torch.from_numpy(gnss_cam)[idx]
        extra = {"gnss_cam_log_var": batch["gnss_cam_log_var"].to(device)} if needs_gnss_cam_log_var(cfg) else {}
        out = model(batch["images"].to(device), batch["imu"].to(device), batch["gnss"].to(device),
                    imu_valid=batch["imu_valid"].to(device), pair_dt=batch["pair_dt"].to(device), gnss_cam=cam.to(device),
                    **extra)
        outputs.append(out["pose"].float().cpu().numpy())
        if "correction" in out:
            corrections.append(out["correction"].float().cpu().numpy())
        for key in shift_parts:
            if key in out:
                shift_parts[key].append(out[key].cpu().numpy())
    return _finish(seq, np.concatenate(outputs), shift_parts, cfg, delay,
                   np.concatenate(corrections) if corrections else None, dataset.segments[0].gnss[:, 3] > 0)


def model_uses_dta(model: torch.nn.Module) -> bool:
    return bool(getattr(model, "use_dta", False))


STREAM_MEDIAN_FRAMES = 50  # dap-pose run's running median window (stream/offset.rs)


def shift_metrics(shifts: np.ndarray, delay: int, times: np.ndarray, key: str) -> dict[str, float]:
    """Per-frame DTA shift accuracy (within 1 and 3 samples), mean absolute error, the
    sequence median, and the stream-level estimate dap-pose run reports (median of the last
    50 per-frame shifts) after 10, 30 and 60 s of the sequence (NaN when it is shorter)."""
    err = np.abs(shifts - delay)
    out = {
        f"{key}_acc": float(shift_accuracy(shifts, delay, tol=1)),
        f"{key}_acc3": float(shift_accuracy(shifts, delay, tol=3)),
        f"{key}_mae": float(np.mean(err)),
        f"{key}_median": float(np.median(shifts)),
    }
    for seconds in (10, 30, 60):
        # pair k is known once frame k+1 has arrived
        known = int(np.searchsorted(times[1:] - times[0], seconds, side="right"))
        out[f"{key}_stream_{seconds}s"] = (
            float(np.median(shifts[max(0, known - STREAM_MEDIAN_FRAMES):known])) if known >= 1 and seconds <= times[-1] - times[0] else math.nan
        )
    return out


def evaluate_sequences(
    model: torch.nn.Module,
    sequences: list[KittiSequence],
    cfg: dict[str, Any],
    delay: int = 0,
    out_dir: Path | None = None,
    device: str = "cpu",
    progress: bool = True,
    tag: str = "",
    windowed: bool = False,
    visual_cache: dict[str, torch.Tensor] | None = None,
) -> dict[str, Any]:
    """Metrics per sequence and averaged; writes poses and plots under out_dir when given.

    windowed: run every window through model.forward (predict_sequence_windowed) instead of
    the cached stages (for models that only offer forward)."""
    per_seq: dict[str, dict[str, float]] = {}
    for seq in sequences:
        if windowed:
            pred = predict_sequence_windowed(model, seq, cfg, delay=delay, device=device)
        else:
            pred = predict_sequence(model, seq, cfg, delay=delay, device=device, progress=progress,
                                    visual_cache=visual_cache)
        row: dict[str, Any] = {**pose_errors(seq.poses, pred["poses"]), "frames": len(seq.poses)}
        if "log_var" in pred:
            errors = uncertainty.pair_errors(geometry.relative_poses(pred["poses"]), geometry.relative_poses(seq.poses))
            row.update({f"cov_{k}": v for k, v in uncertainty.calibration(errors, pred["log_var"]).items()})
            _, gnss_valid = gnss_pairs(seq)
            row.update({f"cov_{k}": v for k, v in uncertainty.outage_sigma(pred["log_var"], gnss_valid).items()})
            if out_dir is not None:
                uncertainty.plot_uncertainty(out_dir / f"{seq.name}{tag}_uncertainty.png", errors, pred["log_var"],
                                             gnss_valid, title=f"seq {seq.name}{tag}: pair translation error and predicted sigma")
        lag = measure_imu_lag(seq) if model_uses_dta(model) else 0
        row["imu_lag"] = lag
        for key in ("shift_v", "shift_g"):
            if not np.all(np.isnan(pred[key])):
                # Judged against the IMU's real offset: the injected delay plus the data
                # set's own lag (from this sequence's ground truth; reporting only).
                row.update(shift_metrics(pred[key], delay + lag, seq.times, key))
        per_seq[seq.name] = row
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            stem = f"{seq.name}{tag}"
            write_kitti_poses(out_dir / f"{stem}.txt", pred["poses"])
            write_tum_poses(out_dir / f"{stem}_tum.txt", seq.times, pred["poses"])
            plot_trajectory(
                out_dir / f"{stem}.png",
                seq.poses,
                pred["poses"],
                title=f"seq {seq.name}{tag}: t_rel {row['t_rel']:.2f} %, r_rel {row['r_rel']:.2f} deg/100m",
            )
    summary = {
        "delay_samples": delay,
        "sequences": per_seq,
        # Mean of per-sequence values (as VIO papers report); sequences under 100 m have no
        # KITTI segment (NaN) and are left out.
        **mean_errors(per_seq),
    }
    return summary


def constant_velocity_errors(sequences: list[KittiSequence], train_mean_motion: np.ndarray) -> dict[str, float]:
    """Baseline with no sensors: every relative pose is the mean training-set motion."""
    per_seq = {}
    for seq in sequences:
        rel = np.repeat(train_mean_motion[None], len(seq.poses) - 1, axis=0)
        poses = geometry.compose_poses(geometry.euler_trans_to_pose(rel[:, :3], rel[:, 3:]), start=seq.poses[0])
        per_seq[seq.name] = pose_errors(seq.poses, poses)
    out = mean_errors(per_seq)
    # as before: a plain mean (NaN when a sequence has no segment)
    out["mean_t_rel"] = float(np.mean([r["t_rel"] for r in per_seq.values()]))
    out["mean_r_rel"] = float(np.mean([r["r_rel"] for r in per_seq.values()]))
    return out


def mean_motion(sequences: list[KittiSequence]) -> np.ndarray:
    """Mean relative pose (Euler angles + translation) over the given sequences."""
    rel = np.concatenate([geometry.relative_poses(s.poses) for s in sequences])
    euler = geometry.matrix_to_euler(rel[:, :3, :3])
    return np.concatenate([euler.mean(0), rel[:, :3, 3].mean(0)])


def add_baselines(
    summary: dict[str, Any],
    cfg: dict[str, Any],
    test_seqs: list[KittiSequence],
    train_seqs: list[KittiSequence],
    seed: int,
    device: str = "cpu",
    visual_cache: dict[str, torch.Tensor] | None = None,
) -> None:
    """Score an untrained model (seeded init), the constant-velocity baseline and the
    learning-free fusion alongside. visual_cache: the untrained model's visual features
    (the same seeded init at every delay)."""
    from dap.model import DAPPose

    torch.manual_seed(seed)
    untrained = DAPPose(cfg).to(device).eval()
    summary["untrained"] = evaluate_sequences(untrained, test_seqs, cfg, delay=summary["delay_samples"],
                                              device=device, progress=False, visual_cache=visual_cache)
    summary["constant_velocity"] = constant_velocity_errors(test_seqs, mean_motion(train_seqs))
    summary.update(learning_free_errors(test_seqs, cfg, summary["delay_samples"]))


def learning_free_errors(sequences: list[KittiSequence], cfg: dict[str, Any], delay: int) -> dict[str, Any]:
    """KITTI metrics of the learning-free baselines (dap.baselines) at the same delay."""
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for seq in sequences:
        for name, rel in baseline_relative_poses(seq, cfg, delay).items():
            rows.setdefault(name, {})[seq.name] = pose_errors(seq.poses, geometry.compose_poses(rel, start=seq.poses[0]))
    return {
        name: {"label": BASELINE_LABELS[name], "sequences": per_seq, **mean_errors(per_seq)}
        for name, per_seq in rows.items()
    }


def _rpe_text(row: dict[str, Any], prefix: str = "") -> str:
    """'  RPE(1) 0.045 m 0.050 deg  RPE(10) ...' from a row's (mean_) RPE keys; '' without them."""
    parts = []
    for gap in (1, 10):
        t, r = row.get(f"{prefix}rpe{gap}_t"), row.get(f"{prefix}rpe{gap}_r")
        if t is not None and r is not None:
            parts.append(f"RPE({gap}) {t:.3f} m {r:.3f} deg")
    return "".join(f"  {p}" for p in parts)


def format_baselines(summary: dict[str, Any], keys: tuple[str, ...] = tuple(BASELINE_LABELS)) -> str:
    """The labelled rows `keys` of a summary (default: the learning-free ones; or of
    learning_free_errors' dict): label, then the means and the per-sequence t_rel / r_rel."""
    lines = []
    for key in keys:
        if key in summary:
            b = summary[key]
            per = "  ".join(f"{name} {r['t_rel']:.2f}/{r['r_rel']:.2f}" for name, r in b["sequences"].items())
            lines.append(f"  {b['label']}:")
            lines.append(f"  {'':28s} t_rel {b['mean_t_rel']:7.3f} %  r_rel {b['mean_r_rel']:7.3f} deg/100m"
                         f"{_rpe_text(b, 'mean_')}  ({per})")
    return "\n".join(lines)


def format_summary(summary: dict[str, Any]) -> str:
    lines = [f"IMU delay {summary['delay_samples']} samples"]
    for name, row in summary["sequences"].items():
        extra = "".join(
            f"  {k} {row[k]:.3f}" for k in ("shift_v_acc", "shift_g_acc") if k in row and not math.isnan(row[k])
        )
        extra += "".join(
            f"  {b} offset@30s {row[f'{b}_stream_30s']:+.1f}" for b in ("shift_v", "shift_g")
            if f"{b}_stream_30s" in row and not math.isnan(row[f"{b}_stream_30s"])
        )
        lines.append(f"  seq {name}: t_rel {row['t_rel']:7.3f} %  r_rel {row['r_rel']:7.3f} deg/100m"
                     f"{_rpe_text(row)}{extra}")
        if "cov_coverage_1sigma" in row:
            lines.append(f"    covariance: {row['cov_coverage_1sigma'] * 100:.1f} % / {row['cov_coverage_2sigma'] * 100:.1f} %"
                         f" of pairs inside 1 / 2 sigma (68.3 / 95.4 when calibrated), Spearman(sigma, error)"
                         f" t {row['cov_spearman_t']:.2f} r {row['cov_spearman_r']:.2f}, median sigma_t"
                         f" {row.get('cov_sigma_t_fix', math.nan):.3f} m with a fix,"
                         f" {row.get('cov_sigma_t_outage', math.nan):.3f} m in outages")
    lines.append(f"  mean:   t_rel {summary['mean_t_rel']:7.3f} %  r_rel {summary['mean_r_rel']:7.3f} deg/100m"
                 f"{_rpe_text(summary, 'mean_')}")
    for key, label in (("untrained", "untrained model"), ("constant_velocity", "constant-velocity baseline")):
        if key in summary:
            b = summary[key]
            lines.append(f"  {label + ':':28s} t_rel {b['mean_t_rel']:7.3f} %  r_rel {b['mean_r_rel']:7.3f} deg/100m"
                         f"{_rpe_text(b, 'mean_')}")
    baselines = format_baselines(summary, (*BASELINE_LABELS, "prior_only"))
    if baselines:
        lines.append(baselines)
    return "\n".join(lines)


def has_learned_output(model: torch.nn.Module) -> bool:
    """The decoder's output counts (a motion prior with a non-zero residual scale)."""
    return bool(model.prior.enabled and any(v != 0 for v in model.prior.residual_scale))


def prior_only_model(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of `model` whose pose is its motion prior alone (residual scale 0)."""
    off = copy.deepcopy(model)
    off.prior.residual_scale = (0.0,) * 6
    return off


@command
def main(argv: list[str] | None = None) -> int:
    from dap.checkpoint import load_checkpoint_model

    parser = argparse.ArgumentParser(prog="python -m dap.evaluate", description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path, help="a .pt checkpoint written by dap.train")
    source.add_argument("--weights", type=Path, help="a model.safetensors written by dap.export (the runtime's input)")
    parser.add_argument("--data", required=True, type=Path, help="KITTI-layout data root")
    parser.add_argument("--sequences", nargs="+", default=None, help="sequences to evaluate (default: the run's test split)")
    parser.add_argument("--imu-delay", nargs="+", type=float, default=[0.0], help="IMU delays in seconds, e.g. 0 0.1 0.2")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: next to the checkpoint)")
    parser.add_argument("--baselines", action="store_true",
                        help="also score an untrained model, the constant-velocity baseline (mean training motion) "
                             "and the learning-free gyro / gyro + GNSS fusion / GNSS/INS ESKF (streamed, and given "
                             "the true offset) at every delay")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quiet", action="store_true")
    add_debug_flag(parser)
    args = parser.parse_args(argv)

    # a bad checkpoint, weights file or data set ends in one line `error: ...` (dap.cli)
    if not args.data.is_dir():
        raise UserError(f"--data {args.data}: {'not a directory' if args.data.exists() else 'no such directory'}")
    if args.checkpoint is not None:
        model, cfg, run_info = load_checkpoint_model(args.checkpoint, device=args.device)
    else:
        from dap.export import load_exported

        model, cfg = load_exported(args.weights)
        model, run_info = model.to(args.device).eval(), {}
    names = args.sequences or run_info.get("test_sequences")
    if not names:
        parser.error("no --sequences given and the checkpoint records no test split")
    sequences = [load_sequence(args.data, name) for name in names]
    out_dir = args.out or (args.checkpoint or args.weights).parent / "eval"
    results = []
    # the images do not depend on the delay: each model encodes them once
    visual_cache: dict[str, torch.Tensor] = {}
    untrained_cache: dict[str, torch.Tensor] = {}
    for delay_s in args.imu_delay:
        delay = int(round(delay_s * IMU_RATE_HZ))
        if not cfg["offset_min"] <= delay <= cfg["offset_max"]:
            parser.error(f"--imu-delay {delay_s} s = {delay} samples is outside the model's shift range")
        start = time.time()
        summary = evaluate_sequences(
            model, sequences, cfg, delay=delay, out_dir=out_dir, device=args.device,
            progress=not args.quiet, tag=f"_delay{delay}", visual_cache=visual_cache,
        )
        summary["delay_seconds"] = delay_s
        summary["seconds"] = time.time() - start
        if args.baselines:
            train_names = run_info.get("train_sequences") or []
            train_seqs = [load_sequence(args.data, n) for n in train_names] or sequences
            add_baselines(summary, cfg, sequences, train_seqs, run_info.get("seed", 0), args.device,
                          visual_cache=untrained_cache)
            if has_learned_output(model):
                # the same model with its learned output switched off: what the network adds
                prior_only = evaluate_sequences(prior_only_model(model), sequences, cfg, delay=delay,
                                                device=args.device, progress=False, visual_cache=visual_cache)
                summary["prior_only"] = {"label": "the same model, learned output off (prior alone)",
                                         **{k: v for k, v in prior_only.items() if k != "delay_samples"}}
        print(format_summary(summary), flush=True)
        results.append(summary)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {out_dir}/metrics.json, poses (KITTI + TUM) and trajectory plots")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
