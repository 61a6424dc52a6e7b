"""Synthetic and semi-real sensor data sets in the KITTI layout: `python -m dap.data.generate`.

Writes, per sequence XX (docs/DESIGN.md section 5):

    sequences/XX/image_2/%06d.png   RGB 8-bit PNG, one per frame
    sequences/XX/times.txt          seconds, one per image (~10 Hz)
    poses/XX.txt                    3x4 row-major: camera of frame i -> camera 0 of frame 0
    imus/XX.mat                     key imu_data_interp, float64 ((F-1)*10+1, 6), 100 Hz
    gnss/XX.txt                     `lat lon alt status sigma_h sigma_v` per image
                                    (docs/CONVENTIONS.md "Generator"; status 1 fix,
                                    0 outage, 2 no report at this frame)
    summary.json                    seed, all options (the GNSS profile and its effective
                                    parameters under "gnss"), per-sequence statistics, timings

Two sources of motion:
- procedural (default): random vehicle drives (`dap.data.trajectory`) with a simulated
  IMU (`dap.data.imu_sim`), frames 0.1 s apart and IMU samples 0.01 s apart;
- `--from-kitti DIR`: the real KITTI ground-truth poses, timestamps and IMU are copied
  unchanged (the IMU file byte for byte unless truncated by `--max-frames`), and only
  the images and GNSS are synthesised along the real trajectory (a "semi-real" set).
Images come from `dap.data.render`, GNSS from `dap.data.gnss_sim` (see there for the world
to ENU rotation and the geodetic origin).

Everything is deterministic from `--seed`: each sequence derives its own seed from the
global seed and its name, and every random stream (trajectory, IMU noise, world, GNSS,
image noise) from that. Same options -> byte-identical data files (summary.json differs
only in its "timing" block).
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import scipy.io
from tqdm import tqdm

from dap.cli import add_debug_flag, command
from dap.data.gnss_sim import (
    FIX_RATES_HZ,
    PROFILES,
    STATUS_FIX,
    STATUS_NO_REPORT,
    STATUS_OUTAGE,
    GnssConfig,
    format_gnss,
    profile_config,
    simulate_gnss_track,
)
from dap.data.imu_sim import ImuNoiseConfig, add_imu_noise, ideal_imu
from dap.data.render import CameraIntrinsics, Renderer, WorldConfig, build_world
from dap.data.trajectory import TrajectoryConfig, camera_poses_world, vehicle_trajectory
from dap.geometry import poses_from_kitti_rows, poses_to_kitti_rows
from dap.timing import IMU_PER_FRAME

GENERATOR_VERSION = 2  # 2: gnss/XX.txt states each fix's status and accuracy (6 columns)
IMU_KEY = "imu_data_interp"
DEFAULT_PROCEDURAL_SEQUENCES = ("00", "01", "02")

# Stream ids mixed into the per-sequence seed, one per random process.
_STREAM_TRAJECTORY, _STREAM_IMU, _STREAM_GNSS, _STREAM_WORLD = 1, 2, 3, 4


@dataclass
class SequenceData:
    """Motion and timing of one sequence, before images and GNSS are added."""

    name: str
    times: np.ndarray  # (F,) s
    poses: np.ndarray  # (F, 4, 4) camera -> world (camera 0 of frame 0)
    imu: np.ndarray  # ((F-1)*10+1, 6)
    source: str  # "procedural" or the KITTI folder
    imu_model: dict = field(default_factory=dict)
    # For KITTI sources: files to copy byte for byte when the sequence is not truncated.
    copy_files: dict[str, Path] = field(default_factory=dict)
    truncated_from: int | None = None


def sequence_seed(seed: int, name: str) -> int:
    """Seed of one sequence, from the global seed and the sequence name."""
    return int(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())]).generate_state(1)[0])


def stream_rng(seq_seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seq_seed, stream]))


# --------------------------------------------------------------------------- sources


def procedural_sequence(
    name: str, seq_seed: int, frames: int, imu_noise: ImuNoiseConfig, frame_dt: float = 0.1, traj_cfg: TrajectoryConfig | None = None
) -> SequenceData:
    """A random drive with its simulated IMU."""
    if frames < 2:
        raise ValueError("a sequence needs at least 2 frames")
    traj = vehicle_trajectory(frames, frame_dt, stream_rng(seq_seed, _STREAM_TRAJECTORY), traj_cfg)
    times = np.arange(frames) * frame_dt
    imu_times = np.arange((frames - 1) * IMU_PER_FRAME + 1) * (frame_dt / IMU_PER_FRAME)
    imu = ideal_imu(traj, imu_times)
    imu = add_imu_noise(imu, IMU_PER_FRAME / frame_dt, imu_noise, stream_rng(seq_seed, _STREAM_IMU))
    model = {"kind": "simulated", **imu_noise.to_dict(), **imu_noise.per_sample_std(IMU_PER_FRAME / frame_dt)}
    return SequenceData(name, times, camera_poses_world(traj, times), imu, "procedural", model)


def kitti_sequences_with_imu(root: Path) -> list[str]:
    """Names of the sequences of a KITTI folder that have poses and an IMU file."""
    names = sorted(p.stem for p in (root / "imus").glob("*.mat"))
    return [n for n in names if (root / "poses" / f"{n}.txt").exists()]


def _first_lines(path: Path, count: int) -> str:
    with open(path) as fh:
        lines = fh.read().splitlines(keepends=True)
    return "".join(lines[:count])


def kitti_sequence(root: Path, name: str, max_frames: int | None = None) -> SequenceData:
    """Real poses, timestamps and IMU of a KITTI sequence (a small private reader: it must
    not depend on the project's loader, which is written separately)."""
    pose_path = root / "poses" / f"{name}.txt"
    times_path = root / "sequences" / name / "times.txt"
    imu_path = root / "imus" / f"{name}.mat"
    rows = np.loadtxt(pose_path, ndmin=2)
    times = np.loadtxt(times_path, ndmin=1)
    imu = np.asarray(scipy.io.loadmat(imu_path)[IMU_KEY], dtype=np.float64)
    frames = rows.shape[0]
    if len(times) != frames:
        raise ValueError(f"{name}: {len(times)} timestamps for {frames} poses")
    if imu.shape != ((frames - 1) * IMU_PER_FRAME + 1, 6):
        raise ValueError(f"{name}: IMU shape {imu.shape}, expected {((frames - 1) * IMU_PER_FRAME + 1, 6)}")
    truncated = max_frames is not None and max_frames < frames
    keep = min(frames, max_frames) if max_frames is not None else frames
    if keep < 2:
        raise ValueError("--max-frames must be at least 2")
    data = SequenceData(
        name,
        times[:keep],
        poses_from_kitti_rows(rows[:keep]),
        imu[: (keep - 1) * IMU_PER_FRAME + 1],
        str(root),
        {"kind": "real KITTI OXTS (copied unchanged)"},
        truncated_from=frames if truncated else None,
    )
    if truncated:
        # Keep the original text of the first lines rather than re-formatting the numbers.
        data.copy_files = {"poses_text": _first_lines(pose_path, keep), "times_text": _first_lines(times_path, keep)}
    else:
        data.copy_files = {"poses": pose_path, "times": times_path, "imu": imu_path}
    return data


# --------------------------------------------------------------------------- writers


def savemat_deterministic(path: Path, array: np.ndarray) -> None:
    """scipy.io.savemat with a fixed header (scipy stamps the creation time into it)."""
    buf = io.BytesIO()
    scipy.io.savemat(buf, {IMU_KEY: np.ascontiguousarray(array, dtype=np.float64)})
    raw = bytearray(buf.getvalue())
    header = b"MATLAB 5.0 MAT-file, written by dap.data.generate"
    raw[:116] = header.ljust(116, b" ")
    path.write_bytes(bytes(raw))


def format_poses(poses: np.ndarray) -> str:
    """KITTI poses file text; 10 significant digits keep mm over tens of km."""
    return "".join(" ".join(f"{x:.9e}" for x in row) + "\n" for row in poses_to_kitti_rows(poses))


def format_times(times: np.ndarray) -> str:
    return "".join(f"{t:.6e}\n" for t in times)


def write_motion(out: Path, data: SequenceData) -> None:
    """times.txt, poses/XX.txt and imus/XX.mat: copied from KITTI when possible."""
    seq_dir = out / "sequences" / data.name
    seq_dir.mkdir(parents=True, exist_ok=True)
    (out / "poses").mkdir(parents=True, exist_ok=True)
    (out / "imus").mkdir(parents=True, exist_ok=True)
    copy = data.copy_files
    if "times" in copy:
        shutil.copyfile(copy["times"], seq_dir / "times.txt")
        shutil.copyfile(copy["poses"], out / "poses" / f"{data.name}.txt")
        shutil.copyfile(copy["imu"], out / "imus" / f"{data.name}.mat")
        return
    (seq_dir / "times.txt").write_text(copy.get("times_text") or format_times(data.times))
    (out / "poses" / f"{data.name}.txt").write_text(copy.get("poses_text") or format_poses(data.poses))
    savemat_deterministic(out / "imus" / f"{data.name}.mat", data.imu)


def write_image(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


# --------------------------------------------------------------------------- orchestration


def _motion_stats(data: SequenceData) -> dict:
    pos = data.poses[:, :3, 3]
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    speed = step / np.maximum(np.diff(data.times), 1e-9)
    return {
        "frames": int(len(data.times)),
        "imu_rows": int(data.imu.shape[0]),
        "duration_s": float(data.times[-1] - data.times[0]),
        "path_length_m": float(step.sum()),
        "speed_min_mps": float(speed.min()),
        "speed_max_mps": float(speed.max()),
        "speed_mean_mps": float(speed.mean()),
    }


def generate_sequence(
    out: Path,
    data: SequenceData,
    seq_seed: int,
    intrinsics: CameraIntrinsics,
    gnss: GnssConfig,
    supersample: int,
    world_config: WorldConfig,
    image_noise: bool,
    quiet: bool,
) -> dict:
    """Writes one sequence (motion files, GNSS, images) and returns its statistics."""
    start = time.perf_counter()
    write_motion(out, data)
    track = simulate_gnss_track(data.poses[:, :3, 3], data.times, gnss, stream_rng(seq_seed, _STREAM_GNSS))
    (out / "gnss").mkdir(parents=True, exist_ok=True)
    (out / "gnss" / f"{data.name}.txt").write_text(format_gnss(track.lla, track.status, track.sigma))

    world = build_world(data.poses, seq_seed % (2**31), world_config)
    renderer = Renderer(world, intrinsics, supersample)
    image_dir = out / "sequences" / data.name / "image_2"
    image_dir.mkdir(parents=True, exist_ok=True)
    for stale in image_dir.glob("*.png"):  # from an earlier, longer run into the same folder
        stale.unlink()
    render_start = time.perf_counter()
    for k in tqdm(range(len(data.times)), desc=f"seq {data.name}", unit="frame", disable=quiet, leave=False):
        frame = renderer.render(data.poses[k], k, time_s=float(data.times[k]), noise=image_noise)
        write_image(image_dir / f"{k:06d}.png", frame.image)
    elapsed = time.perf_counter() - start
    stats = _motion_stats(data)
    stats.update(
        {
            "source": data.source,
            "seed": seq_seed,
            "imu_model": data.imu_model,
            "gnss_outage_frames": int((track.status == STATUS_OUTAGE).sum()),
            "gnss_fix_frames": int((track.status == STATUS_FIX).sum()),
            "gnss_no_report_frames": int((track.status == STATUS_NO_REPORT).sum()),
            # share of the frames inside an outage (whether a report was due there or not)
            "gnss_outage_fraction": float(track.outage.mean()),
            "objects": len(world.boxes),
            "truncated_from": data.truncated_from,
        }
    )
    timing = {"time_s": elapsed, "render_s": time.perf_counter() - render_start, "frames_per_s": stats["frames"] / max(elapsed, 1e-9)}
    return {"stats": stats, "timing": timing}


def generate_dataset(
    out: str | Path,
    sequences: list[str] | tuple[str, ...] | None = None,
    seed: int = 0,
    height: int = 64,
    width: int = 128,
    frames: int = 500,
    from_kitti: str | Path | None = None,
    max_frames: int | None = None,
    gnss: GnssConfig | None = None,
    imu_noise: ImuNoiseConfig | None = None,
    supersample: int = 2,
    image_noise: bool = True,
    frame_dt: float = 0.1,
    quiet: bool = False,
) -> dict:
    """Generates a data set under `out` and returns the summary (also in summary.json).

    Procedural by default (`frames` frames per sequence, `frame_dt` apart); with
    `from_kitti`, along the real sequences of that folder (all that have an IMU file
    unless `sequences` is given; `max_frames` truncates them).
    """
    out = Path(out)
    if isinstance(sequences, str):
        sequences = [sequences]
    if height < 8 or width < 8:
        raise ValueError(f"image size {width}x{height} is too small")
    out.mkdir(parents=True, exist_ok=True)
    gnss = gnss or GnssConfig()
    imu_noise = imu_noise or ImuNoiseConfig()
    intrinsics = CameraIntrinsics.kitti_scaled(width, height)
    world_config = WorldConfig()
    kitti_root = Path(from_kitti) if from_kitti is not None else None
    skipped: dict[str, str] = {}
    if kitti_root is not None:
        available = kitti_sequences_with_imu(kitti_root)
        wanted = list(sequences) if sequences else available
        names = []
        for name in wanted:
            if name in available:
                names.append(name)
            else:
                reason = "no IMU file" if (kitti_root / "poses" / f"{name}.txt").exists() else "not found"
                skipped[name] = reason
                print(f"skipping sequence {name}: {reason} in {kitti_root}", file=sys.stderr)
        if not names:
            raise ValueError(f"--from-kitti {kitti_root}: no sequence to render (none has both poses/XX.txt and "
                             f"imus/XX.mat{'' if kitti_root.is_dir() else '; no such directory'})")
    else:
        names = list(sequences) if sequences else list(DEFAULT_PROCEDURAL_SEQUENCES)

    options = {
        "generator_version": GENERATOR_VERSION,
        "seed": int(seed),
        "sequences": names,
        "height": int(height),
        "width": int(width),
        "frames": int(frames) if kitti_root is None else None,
        "from_kitti": str(kitti_root) if kitti_root is not None else None,
        "max_frames": max_frames,
        "supersample": int(supersample),
        "image_noise": bool(image_noise),
        "frame_dt": float(frame_dt) if kitti_root is None else None,
        "gnss": gnss.to_dict(),
        "imu_noise": imu_noise.to_dict() if kitti_root is None else "real KITTI IMU",
        "intrinsics": {k: getattr(intrinsics, k) for k in ("width", "height", "fx", "fy", "cx", "cy")},
        "world": {"view_distance": world_config.view_distance, "fog_start": world_config.fog_start, "fog_scale": world_config.fog_scale},
    }
    per_seq: dict[str, dict] = {}
    timing: dict[str, dict] = {}
    total_start = time.perf_counter()
    for name in names:
        seq_seed = sequence_seed(seed, name)
        if kitti_root is not None:
            data = kitti_sequence(kitti_root, name, max_frames)
        else:
            data = procedural_sequence(name, seq_seed, frames, imu_noise, frame_dt)
        result = generate_sequence(out, data, seq_seed, intrinsics, gnss, supersample, world_config, image_noise, quiet)
        per_seq[name] = result["stats"]
        timing[name] = result["timing"]
    total_time = time.perf_counter() - total_start
    total_frames = sum(s["frames"] for s in per_seq.values())
    total = {
        "frames": total_frames,
        "path_length_m": sum(s["path_length_m"] for s in per_seq.values()),
        "time_s": total_time,
        "frames_per_s": total_frames / max(total_time, 1e-9),
    }
    summary = {"options": options, "sequences": per_seq, "skipped": skipped, "total": {k: total[k] for k in ("frames", "path_length_m")},
               "timing": {"sequences": timing, "total_s": total_time, "frames_per_s": total["frames_per_s"]}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    if not quiet:
        print(format_summary(summary))
    return summary


def format_summary(summary: dict) -> str:
    """A table of the per-sequence statistics and timings."""
    opts = summary["options"]
    lines = [
        f"data set: seed {opts['seed']}, {opts['width']}x{opts['height']} (supersample {opts['supersample']}), "
        f"source {'KITTI ' + opts['from_kitti'] if opts['from_kitti'] else 'procedural'}",
        f"{'seq':>4} {'frames':>7} {'length m':>9} {'v min':>6} {'v max':>6} {'outage':>6} {'time s':>7} {'frames/s':>8}",
    ]
    for name, st in summary["sequences"].items():
        tm = summary["timing"]["sequences"][name]
        lines.append(
            f"{name:>4} {st['frames']:>7d} {st['path_length_m']:>9.1f} {st['speed_min_mps']:>6.2f} {st['speed_max_mps']:>6.2f} "
            f"{st['gnss_outage_frames']:>6d} {tm['time_s']:>7.1f} {tm['frames_per_s']:>8.1f}"
        )
    tot = summary["total"]
    lines.append(
        f"{'all':>4} {tot['frames']:>7d} {tot['path_length_m']:>9.1f} {'':>6} {'':>6} {'':>6} "
        f"{summary['timing']['total_s']:>7.1f} {summary['timing']['frames_per_s']:>8.1f}"
    )
    if summary["sequences"]:
        model = next(iter(summary["sequences"].values()))["imu_model"]
        if model.get("kind") == "simulated":
            lines.append(
                f"IMU noise: accel {model['accel_noise_density']:g} m/s^2/sqrt(Hz) ({model['accel_noise_per_sample']:.3g} per sample), "
                f"gyro {model['gyro_noise_density']:g} rad/s/sqrt(Hz) ({model['gyro_noise_per_sample']:.3g} per sample); "
                f"bias std {model['accel_bias_std']:g} m/s^2, {model['gyro_bias_std']:g} rad/s; "
                f"bias walk {model['accel_bias_walk']:g} m/s^2/sqrt(s), {model['gyro_bias_walk']:g} rad/s/sqrt(s)"
            )
        else:
            lines.append(f"IMU: {model.get('kind')}")
    gn = opts["gnss"]
    rate = "one fix per frame" if gn.get("rate_hz") is None else f"{gn['rate_hz']:g} Hz"
    lines.append(
        f"GNSS ({gn.get('profile', 'open-sky')}, {rate}): {gn['sigma_h']:g} m horizontal, {gn['sigma_v']:g} m vertical; "
        f"bias {gn['bias_std_h']:g}/{gn['bias_std_v']:g} m, tau {gn['bias_tau']:g} s; outage prob {gn['outage_prob']:g}/frame, "
        f"alternating outages {gn.get('outage_fraction', 0.0):g} of the time, {gn['outage_len_s'][0]:g}-{gn['outage_len_s'][1]:g} s"
    )
    if summary["sequences"]:
        lines.append("GNSS outage fraction: " + ", ".join(
            f"{name} {st['gnss_outage_fraction']:.3f}" for name, st in summary["sequences"].items()))
    for name, reason in summary.get("skipped", {}).items():
        lines.append(f"skipped {name}: {reason}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    idef = ImuNoiseConfig()
    p = argparse.ArgumentParser(prog="python -m dap.data.generate", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", required=True, help="output folder (KITTI layout)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--sequences", nargs="+", default=None,
                   help=f"sequence names (default: {' '.join(DEFAULT_PROCEDURAL_SEQUENCES)}; with --from-kitti all that have an IMU file)")
    p.add_argument("--frames", type=int, default=500, help="frames per procedural sequence")
    p.add_argument("--frame-dt", type=float, default=0.1, help="procedural frame interval (s); the IMU runs 10x faster")
    p.add_argument("--from-kitti", default=None, metavar="DIR", help="render along the real KITTI poses in DIR, copying its IMU and times")
    p.add_argument("--max-frames", type=int, default=None, help="truncate --from-kitti sequences to this many frames")
    p.add_argument("--supersample", type=int, default=2, help="render at this factor and reduce with INTER_AREA (antialiasing)")
    p.add_argument("--no-image-noise", action="store_true", help="no sensor noise on the images")
    g = p.add_argument_group("GNSS", "a profile sets every value below; each flag given overrides the profile's value "
                             "(docs/CONVENTIONS.md, 'Generator')")
    g.add_argument("--gnss-profile", choices=sorted(PROFILES), default="open-sky",
                   help="open-sky: 0.3/0.6 m white, 0.5/1.0 m bias (tau 60 s), no outages; urban: 1/2 m white, "
                        "1.5/3 m bias (tau 30 s), 10-40 s outages 25 %% of the time")
    g.add_argument("--gnss-rate", type=float, choices=FIX_RATES_HZ, default=argparse.SUPPRESS,
                   help="fix rate (Hz); frames between fixes carry none (status 2); default: one fix per camera frame")

    def per_profile(field: str) -> str:
        values = {name: getattr(profile_config(name), field) for name in PROFILES}
        return "; ".join(f"{name} {' '.join(f'{x:g}' for x in v) if isinstance(v, tuple) else f'{v:g}'}" for name, v in values.items())

    for flag, field, text in (
        ("--gnss-sigma-h", "sigma_h", "white noise per horizontal axis (m)"),
        ("--gnss-sigma-v", "sigma_v", "white noise vertical (m)"),
        ("--gnss-bias-h", "bias_std_h", "Gauss-Markov bias std per horizontal axis (m)"),
        ("--gnss-bias-v", "bias_std_v", "Gauss-Markov bias std vertical (m)"),
        ("--gnss-bias-tau", "bias_tau", "bias time constant (s)"),
        ("--gnss-outage-prob", "outage_prob", "per-frame probability that an outage starts"),
        ("--gnss-outage-fraction", "outage_fraction", "share of the time in alternating outages (0: none)"),
        ("--gnss-heading", "heading_deg", "compass heading (deg) of camera 0's forward axis"),
    ):
        g.add_argument(flag, type=float, default=argparse.SUPPRESS, help=f"{text}; {per_profile(field)}")
    g.add_argument("--gnss-outage-len", type=float, nargs=2, default=argparse.SUPPRESS, metavar=("MIN", "MAX"),
                   help=f"outage duration range (s); {per_profile('outage_len_s')}")
    i = p.add_argument_group("IMU (procedural)")
    i.add_argument("--imu-accel-noise", type=float, default=idef.accel_noise_density, help="accelerometer noise density (m/s^2/sqrt(Hz))")
    i.add_argument("--imu-gyro-noise", type=float, default=idef.gyro_noise_density, help="gyroscope noise density (rad/s/sqrt(Hz))")
    i.add_argument("--imu-accel-bias", type=float, default=idef.accel_bias_std, help="accelerometer turn-on bias std (m/s^2)")
    i.add_argument("--imu-gyro-bias", type=float, default=idef.gyro_bias_std, help="gyroscope turn-on bias std (rad/s)")
    i.add_argument("--imu-accel-walk", type=float, default=idef.accel_bias_walk, help="accelerometer bias random walk (m/s^2/sqrt(s))")
    i.add_argument("--imu-gyro-walk", type=float, default=idef.gyro_bias_walk, help="gyroscope bias random walk (rad/s/sqrt(s))")
    p.add_argument("--quiet", action="store_true", help="no progress bars, no summary table")
    return add_debug_flag(p)


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    flag = lambda name: getattr(args, name, None)  # noqa: E731 - absent when not given (SUPPRESS)
    try:
        gnss = profile_config(
            args.gnss_profile, sigma_h=flag("gnss_sigma_h"), sigma_v=flag("gnss_sigma_v"), bias_std_h=flag("gnss_bias_h"),
            bias_std_v=flag("gnss_bias_v"), bias_tau=flag("gnss_bias_tau"), outage_prob=flag("gnss_outage_prob"),
            outage_fraction=flag("gnss_outage_fraction"), outage_len_s=flag("gnss_outage_len"),
            heading_deg=flag("gnss_heading"), rate_hz=flag("gnss_rate"),
        )
    except ValueError as exc:
        build_parser().error(str(exc))
    imu = ImuNoiseConfig(
        accel_noise_density=args.imu_accel_noise, gyro_noise_density=args.imu_gyro_noise, accel_bias_std=args.imu_accel_bias,
        gyro_bias_std=args.imu_gyro_bias, accel_bias_walk=args.imu_accel_walk, gyro_bias_walk=args.imu_gyro_walk,
    )
    generate_dataset(
        args.out, args.sequences, seed=args.seed, height=args.height, width=args.width, frames=args.frames,
        from_kitti=args.from_kitti, max_frames=args.max_frames, gnss=gnss, imu_noise=imu, supersample=args.supersample,
        image_noise=not args.no_image_noise, frame_dt=args.frame_dt, quiet=args.quiet,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
