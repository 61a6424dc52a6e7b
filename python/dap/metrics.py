"""Trajectory metrics (docs/DESIGN.md section 7), pose files and plots.

KITTI odometry devkit (devkit_odometry, cpp/evaluate_odometry.cpp), reproduced function by
function:
- trajectoryDistances: dist[0] = 0, dist[i] = dist[i-1] + |p_gt(i) - p_gt(i-1)|.
- lastFrameFromSegmentLength(dist, first, len): the first i >= first with
  dist[i] > dist[first] + len (strictly greater), else -1.
- calcSequenceErrors: for first = 0, 10, 20, ... and len in 100, 200, ..., 800 m with a
  last frame: E = inv(inv(res[first]) res[last]) @ (inv(gt[first]) gt[last]),
  r_err = acos(clamp(0.5 (E00 + E11 + E22 - 1), -1, 1)), t_err = |t_E|; the record is
  (first, r_err / len, t_err / len, len, speed = len / (0.1 (last - first + 1))).
- Averages pool segments: t_rel = mean(t_err / len) over all segments of a sequence
  (not a mean of per-length means), reported x 100 in %; r_rel = mean(r_err / len)
  x 180 / pi x 100 in deg / 100 m.

Averaging over sequences, both conventions are provided by `kitti_summary`:
- `mean_t_rel`, `mean_r_rel`: the mean of the per-sequence values. This is what deep VIO
  papers (VIFT, Visual-Selective-VIO, ...) report as the "average" row, and what
  DAP-Pose reports as "averaged over sequences".
- `pooled_t_rel`, `pooled_r_rel`: the devkit's own summary (`saveStats` over the
  concatenated error records of all sequences), i.e. the mean over all segments of all
  sequences; long sequences weigh more.

A sequence too short for any segment (< 100 m of ground-truth path, or the strict > never
met) has no defined error: t_rel = r_rel = nan with segments = 0 and a RuntimeWarning;
`kitti_summary` leaves such sequences out of the means (and says so in the warning).

Numerics: the devkit accumulates distances in float32. By default we use float64 (as the
Python ports used by the VIO literature do); `devkit_float32=True` reproduces the float32
distance accumulation and comparison, which can only matter for a segment end that falls
within float32 rounding of start + len.

Extras (not part of the devkit): ATE RMSE without alignment and after Umeyama SE(3) /
Sim(3) alignment, RPE over a fixed frame gap, DTA shift accuracy.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from dap import geometry
from dap.cli import add_debug_flag, command

SEGMENT_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP_SIZE = 10  # devkit: a segment starts every 10 frames (every second at 10 Hz)
FRAME_PERIOD_S = 0.1  # devkit: speed = len / (0.1 * num_frames)


# --------------------------------------------------------------------------------------
# Input handling
# --------------------------------------------------------------------------------------


def as_poses(poses: Any) -> np.ndarray:
    """(F, 4, 4), (F, 3, 4) or (F, 12) -> float64 (F, 4, 4) homogeneous poses."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim == 3 and arr.shape[1:] == (4, 4):
        return arr
    if (arr.ndim == 3 and arr.shape[1:] == (3, 4)) or (arr.ndim == 2 and arr.shape[1] == 12):
        return geometry.poses_from_kitti_rows(arr.reshape(-1, 12))
    raise ValueError(f"expected poses of shape (F, 4, 4), (F, 3, 4) or (F, 12), got {arr.shape}")


def _check_pair(gt: Any, est: Any) -> tuple[np.ndarray, np.ndarray]:
    gt, est = as_poses(gt), as_poses(est)
    if gt.shape != est.shape:
        # The devkit refuses mismatched files too ("ERROR: Couldn't read (all) poses").
        raise ValueError(f"ground truth has {gt.shape[0]} poses, estimate {est.shape[0]}")
    if gt.shape[0] == 0:
        raise ValueError("no poses")
    return gt, est


# --------------------------------------------------------------------------------------
# KITTI devkit
# --------------------------------------------------------------------------------------


def trajectory_distances(poses: Any, devkit_float32: bool = False) -> np.ndarray:
    """Cumulative path length along the positions of (F, 4, 4) poses (devkit
    trajectoryDistances); dist[0] = 0."""
    p = as_poses(poses)[:, :3, 3]
    if devkit_float32:
        # C++: float dx = double - double; dist[i] = dist[i-1] + sqrt(float) in float.
        steps = np.sqrt((np.diff(p, axis=0).astype(np.float32) ** 2).sum(1, dtype=np.float32))
        return np.concatenate([[np.float32(0)], np.cumsum(steps, dtype=np.float32)])
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def last_frame_from_segment_length(dist: np.ndarray, first: int, length: float) -> int:
    """The first frame i >= first with dist[i] > dist[first] + length (strict), else -1."""
    target = dist[first] + dist.dtype.type(length)
    # dist is non-decreasing, so a binary search finds the first strict exceedance
    # (side="right" skips every frame equal to the target).
    i = int(np.searchsorted(dist, target, side="right"))
    i = max(i, first)
    return i if i < len(dist) else -1


def rotation_error(pose_error: np.ndarray) -> float:
    """devkit rotationError: acos(clamp(0.5 (a + e + i - 1), -1, 1)) in radians."""
    d = 0.5 * (pose_error[0, 0] + pose_error[1, 1] + pose_error[2, 2] - 1.0)
    return float(math.acos(max(min(d, 1.0), -1.0)))


def translation_error(pose_error: np.ndarray) -> float:
    """devkit translationError: norm of the translation of the error pose, metres."""
    return float(np.linalg.norm(pose_error[:3, 3]))


def sequence_errors(gt: Any, est: Any, lengths: Sequence[float] = SEGMENT_LENGTHS, step_size: int = STEP_SIZE,
                    devkit_float32: bool = False) -> np.ndarray:
    """devkit calcSequenceErrors: (S, 5) records (first, r_err/len [rad/m], t_err/len [1],
    len [m], speed [m/s]), ordered by first frame, then by length."""
    gt, est = _check_pair(gt, est)
    dist = trajectory_distances(gt, devkit_float32)
    gt_inv = geometry.invert_pose(gt)
    est_inv = geometry.invert_pose(est)
    records: list[tuple[float, float, float, float, float]] = []
    for first in range(0, gt.shape[0], step_size):
        for length in lengths:
            last = last_frame_from_segment_length(dist, first, length)
            if last == -1:
                continue
            delta_gt = gt_inv[first] @ gt[last]
            delta_est = est_inv[first] @ est[last]
            pose_error = geometry.invert_pose(delta_est) @ delta_gt
            num_frames = float(last - first + 1)
            speed = length / (FRAME_PERIOD_S * num_frames)
            records.append((first, rotation_error(pose_error) / length, translation_error(pose_error) / length,
                            length, speed))
    return np.asarray(records, dtype=np.float64).reshape(-1, 5)


def _rel_from_records(records: np.ndarray) -> tuple[float, float]:
    """Pooled (t_rel %, r_rel deg/100 m) of devkit records; nan for none."""
    if records.shape[0] == 0:
        return math.nan, math.nan
    t_rel = float(records[:, 2].mean()) * 100.0
    r_rel = float(records[:, 1].mean()) * 180.0 / math.pi * 100.0
    return t_rel, r_rel


def kitti_errors(gt: Any, est: Any, lengths: Sequence[float] = SEGMENT_LENGTHS, step_size: int = STEP_SIZE,
                 devkit_float32: bool = False, extras: bool = True) -> dict[str, Any]:
    """KITTI odometry errors of one sequence.

    gt, est: (F, 4, 4) absolute poses (T_world_k), same F, est usually starting at gt[0].
    Returns
      t_rel      % (mean t_err / len over all segments x 100), nan without segments
      r_rel      deg / 100 m (mean r_err / len x 180 / pi x 100), nan without segments
      segments   number of segments
      per_length {len: {"t_rel", "r_rel", "segments"}} (nan where a length has none)
      records    (S, 5) devkit records (first, r_err/len, t_err/len, len, speed)
      path_length ground-truth path length, metres
    and, when extras, the keys of `trajectory_errors` (ATE / RPE).
    """
    gt, est = _check_pair(gt, est)
    records = sequence_errors(gt, est, lengths, step_size, devkit_float32)
    t_rel, r_rel = _rel_from_records(records)
    path_length = float(trajectory_distances(gt)[-1])
    if records.shape[0] == 0:
        warnings.warn(
            f"KITTI metrics undefined: ground-truth path of {path_length:.1f} m has no segment of "
            f"{lengths[0]:g} m (the end must exceed start + length); t_rel and r_rel are nan",
            RuntimeWarning, stacklevel=2)
    per_length: dict[float, dict[str, float]] = {}
    for length in lengths:
        sel = records[records[:, 3] == length]
        t_l, r_l = _rel_from_records(sel)
        per_length[length] = {"t_rel": t_l, "r_rel": r_l, "segments": int(sel.shape[0])}
    out: dict[str, Any] = {"t_rel": t_rel, "r_rel": r_rel, "segments": int(records.shape[0]),
                           "per_length": per_length, "records": records, "path_length": path_length}
    if extras:
        out.update(trajectory_errors(gt, est))
    return out


def kitti_summary(sequences: Mapping[str, tuple[Any, Any]], **kwargs: Any) -> dict[str, Any]:
    """KITTI errors of several sequences {name: (gt, est)}.

    Returns {"sequences": {name: kitti_errors(...)}, "mean_t_rel", "mean_r_rel" (mean of the
    per-sequence values, the VIO papers' "average"), "pooled_t_rel", "pooled_r_rel" (devkit:
    mean over all segments of all sequences), "segments"}. Sequences without segments are
    left out of both averages.
    """
    per_seq: dict[str, dict[str, Any]] = {}
    for name, (gt, est) in sequences.items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            per_seq[name] = kitti_errors(gt, est, **kwargs)
        if caught:
            warnings.warn(f"sequence {name}: no KITTI segments; left out of the averages", RuntimeWarning,
                          stacklevel=2)
    scored = [r for r in per_seq.values() if r["segments"] > 0]
    pooled = np.concatenate([r["records"] for r in scored]) if scored else np.zeros((0, 5))
    pooled_t, pooled_r = _rel_from_records(pooled)
    return {
        "sequences": per_seq,
        "mean_t_rel": float(np.mean([r["t_rel"] for r in scored])) if scored else math.nan,
        "mean_r_rel": float(np.mean([r["r_rel"] for r in scored])) if scored else math.nan,
        "pooled_t_rel": pooled_t,
        "pooled_r_rel": pooled_r,
        "segments": int(pooled.shape[0]),
    }


# --------------------------------------------------------------------------------------
# ATE / RPE / shift accuracy (extras)
# --------------------------------------------------------------------------------------


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (R, t, s) with dst ~ s R src + t for (F, 3) point sets (Umeyama 1991)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / src.shape[0]
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0  # no reflections
    rot = u @ sign @ vt
    var_s = (xs ** 2).sum() / src.shape[0]
    scale = float(np.trace(np.diag(d) @ sign) / var_s) if with_scale and var_s > 0 else 1.0
    trans = mu_d - scale * rot @ mu_s
    return rot, trans, scale


def ate_rmse(gt: Any, est: Any, align: str = "none") -> float:
    """RMSE of position differences, metres. align: "none" (both trajectories in the same
    world frame, as composed here), "se3" (Umeyama rotation + translation) or "sim3"
    (with scale)."""
    gt, est = _check_pair(gt, est)
    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]
    if align not in ("none", "se3", "sim3"):
        raise ValueError(f"align must be 'none', 'se3' or 'sim3', got {align!r}")
    if not (np.isfinite(gt).all() and np.isfinite(est).all()):
        # a diverged estimate scores nan (as every other metric), not an SVD LinAlgError
        return math.nan
    if align in ("se3", "sim3"):
        rot, trans, scale = umeyama_alignment(p_est, p_gt, with_scale=align == "sim3")
        p_est = scale * p_est @ rot.T + trans
    return float(np.sqrt(((p_gt - p_est) ** 2).sum(1).mean()))


def rpe(gt: Any, est: Any, delta: int = 1) -> dict[str, float]:
    """Relative pose error over a gap of `delta` frames (Sturm et al. 2012): with
    dT = inv(T_k) @ T_(k+delta) for every k = 0 .. F-1-delta, E_k = inv(dT_est) @ dT_gt;
    RMSE over k of |t_E| (metres; = |t_gt - t_est| of the two relative translations) and of
    angle(R_E) (degrees, the devkit's acos formula). nan with F <= delta."""
    gt, est = _check_pair(gt, est)
    if gt.shape[0] <= delta:
        return {"rpe_trans_rmse": math.nan, "rpe_rot_rmse_deg": math.nan}
    d_gt = geometry.invert_pose(gt[:-delta]) @ gt[delta:]
    d_est = geometry.invert_pose(est[:-delta]) @ est[delta:]
    err = geometry.invert_pose(d_est) @ d_gt
    t = np.linalg.norm(err[:, :3, 3], axis=1)
    r = np.degrees(geometry.rotation_angle(err[:, :3, :3]))
    return {"rpe_trans_rmse": float(np.sqrt((t ** 2).mean())), "rpe_rot_rmse_deg": float(np.sqrt((r ** 2).mean()))}


RPE_GAPS: tuple[int, ...] = (1, 10)  # frames: one frame interval and one second at 10 Hz


def rpe_errors(gt: Any, est: Any, gaps: Sequence[int] = RPE_GAPS) -> dict[str, float]:
    """Per-frame RPE columns of the evaluator: for every gap d, `rpe{d}_t` (translation
    RMSE, metres) and `rpe{d}_r` (rotation RMSE, degrees) of `rpe(gt, est, d)`."""
    out: dict[str, float] = {}
    for gap in gaps:
        r = rpe(gt, est, gap)
        out[f"rpe{gap}_t"] = r["rpe_trans_rmse"]
        out[f"rpe{gap}_r"] = r["rpe_rot_rmse_deg"]
    return out


def trajectory_errors(gt: Any, est: Any) -> dict[str, float]:
    """ATE RMSE (none / SE(3) / Sim(3) alignment) and frame-to-frame RPE."""
    out = {"ate_rmse": ate_rmse(gt, est, "none"), "ate_rmse_se3": ate_rmse(gt, est, "se3"),
           "ate_rmse_sim3": ate_rmse(gt, est, "sim3")}
    out.update(rpe(gt, est, 1))
    return out


def shift_accuracy(est_shift: Any, true_shift: Any, tol: float = 1) -> float:
    """Share of estimated DTA shifts within `tol` (inclusive) of the true shift.

    Accepts arrays or tensors that broadcast together (e.g. per-pair estimates against one
    true delay). NaN estimates (no estimate at that frame) are left out; nan if none remain.
    """
    est = np.asarray(_to_numpy(est_shift), dtype=np.float64)
    true = np.asarray(_to_numpy(true_shift), dtype=np.float64)
    est, true = np.broadcast_arrays(est, true)
    ok = np.isfinite(est)
    if not ok.any():
        return math.nan
    return float((np.abs(est[ok] - true[ok]) <= tol).mean())


def _to_numpy(x: Any) -> Any:
    if hasattr(x, "detach"):  # torch tensor, without importing torch here
        return x.detach().cpu().numpy()
    return x


# --------------------------------------------------------------------------------------
# Pose files
# --------------------------------------------------------------------------------------


def write_kitti_poses(path: str | Path, poses: Any) -> Path:
    """KITTI poses file: one pose per line, the 12 numbers of the 3x4 matrix, row-major."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = geometry.poses_to_kitti_rows(as_poses(poses))
    np.savetxt(path, rows, fmt="%.10e", delimiter=" ")
    return path


def _read_numbers(path: str | Path, columns: int) -> np.ndarray:
    """`columns` whitespace-separated finite numbers a line -> (lines, columns) float64.

    Lines starting with '#' and trailing blank lines are skipped; anything else that is not
    exactly `columns` finite numbers raises ValueError naming the file and 1-based line (a
    ragged or blank line inside would silently shift every later pose)."""
    return _read_numbered_rows(path, columns)[0]


def _read_numbered_rows(path: str | Path, columns: int) -> tuple[np.ndarray, list[int]]:
    """_read_numbers and the 1-based line number of every row."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    rows: list[list[float]] = []
    numbers: list[int] = []
    for i, line in enumerate(lines):
        if line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != columns:
            raise ValueError(f"{path}:{i + 1}: expected {columns} numbers, found {len(fields)}")
        try:
            row = [float(x) for x in fields]
        except ValueError:
            raise ValueError(f"{path}:{i + 1}: not a number in {line.strip()[:80]!r}") from None
        if not all(math.isfinite(v) for v in row):
            raise ValueError(f"{path}:{i + 1}: non-finite value in {line.strip()[:80]!r}")
        rows.append(row)
        numbers.append(i + 1)
    if not rows:
        raise ValueError(f"{path}: no poses (empty file)")
    return np.asarray(rows, dtype=np.float64), numbers


# Largest |R R^T - I| of a pose file's rotation block: the files carry 6-10 significant
# digits, and a product of thousands of float32 relative rotations drifts by ~1e-5.
ROTATION_TOLERANCE = 1e-3


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI poses file -> (F, 4, 4); ValueError naming the file and line when malformed.

    Every rotation block must be a rotation: orthonormal to ROTATION_TOLERANCE with
    determinant +1 (the KITTI errors of zero or scaled blocks would be meaningless: an
    all-zero estimate scores t_rel 0 %)."""
    rows, lines = _read_numbered_rows(path, 12)
    poses = geometry.poses_from_kitti_rows(rows)
    rot = poses[:, :3, :3]
    error = np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = np.flatnonzero((error > ROTATION_TOLERANCE) | (det <= 0))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{path}:{lines[i]}: the rotation block (numbers 1-3, 5-7, 9-11) is not a rotation: "
                         f"max |R R^T - I| = {error[i]:.3g} (tolerance {ROTATION_TOLERANCE:g}), det = {det[i]:.6g}; "
                         f"{bad.size} of {len(poses)} poses fail")
    return poses


def write_tum_poses(path: str | Path, times: Any, poses: Any) -> Path:
    """TUM trajectory file: `t x y z qx qy qz qw` per line (quaternion qw >= 0)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    poses = as_poses(poses)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if times.shape[0] != poses.shape[0]:
        raise ValueError(f"{times.shape[0]} timestamps for {poses.shape[0]} poses")
    quat = geometry.matrix_to_quaternion(poses[:, :3, :3])
    with open(path, "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, p, q in zip(times, poses[:, :3, 3], quat):
            fh.write(f"{t:.9f} " + " ".join(f"{v:.10e}" for v in (*p, *q)) + "\n")
    return path


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory file -> (times (F,), poses (F, 4, 4))."""
    data = _read_numbers(path, 8)
    norms = np.linalg.norm(data[:, 4:8], axis=1)
    if (norms < 1e-6).any():
        i = int(np.flatnonzero(norms < 1e-6)[0])
        raise ValueError(f"{path}: pose {i} has a zero quaternion")
    rot = Rotation.from_quat(data[:, 4:8]).as_matrix()  # scipy order is (x, y, z, w), as TUM
    return data[:, 0], geometry.make_pose(rot, data[:, 1:4])


# --------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------


def plot_trajectory(path_png: str | Path, gt: Any, est: Any, title: str = "") -> Path:
    """Top view (x right vs z forward of the camera-0 world frame; KITTI's ground plane is
    x-z) of ground truth and estimate, saved as PNG.

    Uses the object-oriented Agg canvas, so it never touches pyplot's global backend
    (works headless, and does not disturb an interactive session).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    gt, est = as_poses(gt), as_poses(est)
    fig = Figure(figsize=(6, 6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], "r-", label="ground truth")
    ax.plot(est[:, 0, 3], est[:, 2, 3], "b-", label="estimate")
    ax.plot(gt[0, 0, 3], gt[0, 2, 3], "ko", label="start")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    return save_figure(fig, ax, path_png, title)


def save_figure(fig: Any, ax: Any, path_png: str | Path, title: str = "") -> Path:
    """Title `ax` (when given) and write `fig` as PNG, making the folder."""
    if title:
        ax.set_title(title)
    path = Path(path_png)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


@command
def main(argv: list[str] | None = None) -> int:
    """`python -m dap.metrics --gt GT.txt --est EST.txt`: KITTI devkit errors of a pose file."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m dap.metrics", description=main.__doc__.split(": ")[1])
    parser.add_argument("--gt", required=True, type=Path, help="ground-truth poses, KITTI format (poses/XX.txt)")
    parser.add_argument("--est", required=True, type=Path, help="estimated poses, KITTI format (e.g. dap-pose run --output)")
    parser.add_argument("--plot", type=Path, default=None, help="also write a top-view trajectory PNG")
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    # a malformed file is a ValueError naming it: one line `error: ...` (dap.cli)
    gt, est = read_kitti_poses(args.gt), read_kitti_poses(args.est)
    if len(gt) != len(est):
        raise ValueError(f"{args.gt} has {len(gt)} poses, {args.est} has {len(est)}")
    if len(gt) < 2:
        raise ValueError(f"{args.gt}: {len(gt)} pose; the KITTI errors need a trajectory of several frames")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # said below, in one line
        errors = kitti_errors(gt, est)
    if errors["segments"] == 0:
        raise ValueError(
            f"{args.gt}: the ground-truth path ({errors['path_length']:.1f} m, {len(gt)} frames) has no "
            f"{SEGMENT_LENGTHS[0]:g} m segment, so t_rel and r_rel are undefined")
    print(f"{args.est}: t_rel {errors['t_rel']:.3f} %  r_rel {errors['r_rel']:.3f} deg/100m  "
          f"({errors['segments']} segments, {len(gt)} frames)")
    if args.plot is not None:
        plot_trajectory(args.plot, gt, est, title=f"{args.est.name}: t_rel {errors['t_rel']:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
