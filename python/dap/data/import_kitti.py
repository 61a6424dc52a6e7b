"""Build the training layout from the official KITTI downloads: `python -m dap.data.import_kitti`.

    python -m dap.data.import_kitti --odometry ODO --raw RAW --out DATA [--sequences 00 05 ...]

Inputs (as KITTI's zips unpack):

    ODO/sequences/XX/image_2/%06d.png         data_odometry_color (rectified colour camera 2)
    ODO/sequences/XX/times.txt                data_odometry_color / _calib (optional)
    ODO/poses/XX.txt                          data_odometry_poses (camera 0, rectified)
    RAW/DATE/calib_imu_to_velo.txt            DATE_calib.zip
    RAW/DATE/calib_velo_to_cam.txt
    RAW/DATE/calib_cam_to_cam.txt             (R_rect_00)
    RAW/DATE/DRIVE_extract/oxts/timestamps.txt  DRIVE_extract.zip: unsynced OXTS, ~100 Hz
    RAW/DATE/DRIVE_extract/oxts/data/%010d.txt  one line of the 30 OXTS fields per packet
    RAW/DATE/DRIVE_sync/image_02/timestamps.txt DRIVE_sync.zip: the camera stamps of the
                                              synced frames the odometry sequences index

Outputs (the layout `dap.data.kitti` loads):

    DATA/sequences/XX/image_2/%06d.png   links to (or copies of) the odometry images
    DATA/sequences/XX/times.txt          the odometry times.txt verbatim (else camera stamps
                                         relative to the first frame, `%.6e`)
    DATA/sequences/XX/calib_imu.txt      R_cam_imu (9) and T_cam_imu (12): IMU -> rectified
                                         camera 0 (docs/CONVENTIONS.md)
    DATA/sequences/XX/calib.txt          the odometry calib.txt verbatim, when present
    DATA/poses/XX.txt                    the odometry poses verbatim
    DATA/imus/XX.mat                     imu_data_interp ((F-1)*10+1, 6): OXTS ax ay az wx wy wz
    DATA/gnss/XX.txt                     OXTS lat lon alt at each image
    DATA/import_kitti.json               per sequence: sources, gaps, checks

With `--drive DRIVE [--frames START-END] [--name NAME]` any synced raw drive becomes a
sequence instead: images from DRIVE_sync/image_02/data/%010d.png (rectified colour camera
2), times from its camera stamps, poses from the OXTS solution at those stamps
(`oxts_poses`, the raw devkit's convertOxtsToPose through the calibration), so that
`dap.data.to_mcap`, `dap.evaluate` and `dap-pose run` work on drives outside the odometry
benchmark.

Resampling: sample 10k + r (r = 0..9) lies at t_k + r (t_(k+1) - t_k) / 10, t_k the raw
camera stamp of odometry frame k (`dap.data.to_mcap.imu_times`, the convention of the
layout and of the stream converter: sample 10k is at image k); each OXTS channel is
linearly interpolated there, and lat lon alt at t_k. OXTS and camera stamps are on the same
recording clock (KITTI writes both as local wall-clock strings with nanoseconds).

OXTS gaps (dropped packets). The nominal period is 10 ms; an interval longer than 15 ms is
a gap of round(interval / 10 ms) - 1 packets. Gaps up to `--max-interp-gap` (default
0.1 s, one camera interval) are interpolated linearly and reported. A grid time inside a
longer gap, or farther than that from the first / last packet, stops the import with an
error naming the OXTS lines; with `--allow-long-gaps` it is interpolated (clamped at the
ends), flagged in import_kitti.json, and the GNSS fixes of the frames inside are written as
outages (`nan nan nan`). A packet with the same stamp as the previous one is dropped and
counted; a stamp earlier than the previous one is an error (a clock jump).

Values no recording holds are errors naming the file and line or packet: a stamp outside
STAMP_YEARS, a file that is not UTF-8 text, an OXTS field outside OXTS_LIMITS. Each sequence
is written into a temporary folder beside the output, loaded and checked there, and moved
into place only when that succeeded: a failed import leaves the output as it was.
"""

from __future__ import annotations

import argparse
import calendar
import datetime as dt
import io
import json
import math
import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dap import geometry
from dap.cli import EXIT_ERROR, UserError, add_debug_flag, command
from dap.data import kitti
from dap.data.gnss_sim import format_gnss
from dap.data.to_mcap import imu_times
from dap.timing import IMU_SAMPLE_S


class KittiImportError(ValueError):
    """A KITTI download is missing, malformed, or cannot be mapped onto the layout."""


class MissingInputError(KittiImportError):
    """A file or folder of the KITTI downloads is absent (--skip-missing skips the sequence)."""


@dataclass(frozen=True)
class RawRange:
    """Odometry sequence = frames start..end (inclusive) of a synced raw drive."""

    drive: str  # e.g. 2011_09_30_drive_0016
    start: int
    end: int

    @property
    def date(self) -> str:
        return self.drive[:10]

    @property
    def frames(self) -> int:
        return self.end - self.start + 1


# The KITTI odometry devkit's table (readme.txt, "Mapping to raw data").
ODOMETRY_TO_RAW: dict[str, RawRange] = {
    "00": RawRange("2011_10_03_drive_0027", 0, 4540),
    "01": RawRange("2011_10_03_drive_0042", 0, 1100),
    "02": RawRange("2011_10_03_drive_0034", 0, 4660),
    "03": RawRange("2011_09_26_drive_0067", 0, 800),
    "04": RawRange("2011_09_30_drive_0016", 0, 270),
    "05": RawRange("2011_09_30_drive_0018", 0, 2760),
    "06": RawRange("2011_09_30_drive_0020", 0, 1100),
    "07": RawRange("2011_09_30_drive_0027", 0, 1100),
    "08": RawRange("2011_09_30_drive_0028", 1100, 5170),
    "09": RawRange("2011_09_30_drive_0033", 0, 1590),
    "10": RawRange("2011_09_30_drive_0034", 0, 1200),
}

# The 30 fields of an OXTS packet, in file order (KITTI raw devkit, dataformat.txt).
OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)
# ax ay az [m/s^2] (body frame x forward, y left, z up; gravity included) and wx wy wz
# [rad/s] about the same axes: the channels and order of imu_data_interp.
IMU_FIELDS = ("ax", "ay", "az", "wx", "wy", "wz")
IMU_COLUMNS = tuple(OXTS_FIELDS.index(f) for f in IMU_FIELDS)
GNSS_COLUMNS = tuple(OXTS_FIELDS.index(f) for f in ("lat", "lon", "alt"))

OXTS_PERIOD_S = IMU_SAMPLE_S  # the OXTS RT3003 logs at 100 Hz, the rate the data layout assumes
GAP_FACTOR = 1.5  # an interval above 1.5 periods has lost at least one packet
DEFAULT_MAX_INTERP_GAP_S = 0.1  # one camera interval
DEFAULT_MAX_TIME_MISMATCH_S = 0.01  # odometry times.txt vs raw camera stamps
IMAGE_MODES = ("symlink", "copy", "hardlink", "none")
REPORT_NAME = "import_kitti.json"
LAG_WARNING_SAMPLES = 2.0  # gyro-vs-pose lag that the summary warns about
UNPUBLISHED_DRIVES = {"2011_09_26_drive_0067"}  # odometry 03: its raw recording is not public
_DRIVE_RE = re.compile(r"\d{4}_\d{2}_\d{2}_drive_\d{4}")

_STAMP_RE = re.compile(r"(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?")
# Years a recording's wall-clock stamp may carry (int64 nanoseconds since 1970 end in 2262).
STAMP_YEARS = (1970, 2199)

# The physical range of every OXTS field the import uses: a packet outside it is corrupt and
# stops the import (written into the layout it would poison training silently). Position in
# degrees / metres, attitude in radians, and the IMU bounds the loader checks too.
OXTS_LIMITS: dict[str, tuple[float, float]] = {
    "lat": (-90.0, 90.0), "lon": (-180.0, 180.0), "alt": (-kitti.MAX_ABS_ALTITUDE, kitti.MAX_ABS_ALTITUDE),
    **{f: (-2 * math.pi, 2 * math.pi) for f in ("roll", "pitch", "yaw")},
    **{f: (-kitti.MAX_ABS_ACCEL, kitti.MAX_ABS_ACCEL) for f in ("ax", "ay", "az")},
    **{f: (-kitti.MAX_ABS_GYRO, kitti.MAX_ABS_GYRO) for f in ("wx", "wy", "wz")},
}


# ---------------------------------------------------------------------------------------
# timestamps and OXTS packets


def parse_timestamp(text: str) -> int:
    """'2011-09-30 12:37:43.123456789' -> integer nanoseconds since 1970-01-01 (as UTC).

    KITTI writes local wall-clock time without a zone; only differences are used, so the
    zone does not matter. Up to 9 fractional digits; anything else is a ValueError.
    """
    m = _STAMP_RE.fullmatch(text.strip())
    if m is None:
        raise ValueError(f"not a KITTI timestamp (YYYY-MM-DD hh:mm:ss.fffffffff): {text.strip()!r}")
    year, month, day, hour, minute, second = (int(g) for g in m.groups()[:6])
    if not STAMP_YEARS[0] <= year <= STAMP_YEARS[1]:
        raise ValueError(f"year {year} is outside {STAMP_YEARS[0]}-{STAMP_YEARS[1]} (not a recording's time): "
                         f"{text.strip()!r}")
    moment = dt.datetime(year, month, day, hour, minute, second)  # validates the calendar
    frac = (m.group(7) or "").ljust(9, "0")
    return calendar.timegm(moment.timetuple()) * 1_000_000_000 + int(frac)


def read_text(path: Path, what: str) -> str:
    """A downloaded text file's contents; KittiImportError naming it when it is not UTF-8
    text or cannot be read (MissingInputError when absent)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingInputError(f"{path}: missing {what}") from None
    except OSError as exc:
        raise KittiImportError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise KittiImportError(f"{path}:{line}: {what} is not text (byte {exc.start} is not UTF-8)") from None


def read_timestamps(path: Path) -> np.ndarray:
    """A KITTI timestamps.txt -> (N,) int64 ns. Trailing blank lines are tolerated."""
    if not path.is_file():
        raise MissingInputError(f"{path}: missing timestamps file")
    lines = read_text(path, "timestamps file").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise KittiImportError(f"{path}: empty timestamps file")
    out = np.empty(len(lines), dtype=np.int64)
    for i, line in enumerate(lines):
        try:
            out[i] = parse_timestamp(line)
        except ValueError as exc:
            raise KittiImportError(f"{path}:{i + 1}: {exc}") from None
    return out


@dataclass
class OxtsLog:
    """The packets of one drive's oxts folder, in file order."""

    directory: Path
    times_ns: np.ndarray  # (N,) int64
    values: np.ndarray  # (N, 30) float64, OXTS_FIELDS order


def read_oxts(oxts_dir: Path) -> OxtsLog:
    """oxts/timestamps.txt + oxts/data/%010d.txt (one line of 30 numbers each)."""
    if not oxts_dir.is_dir():
        raise MissingInputError(f"{oxts_dir}: missing OXTS directory")
    times = read_timestamps(oxts_dir / "timestamps.txt")
    data_dir = oxts_dir / "data"
    if not data_dir.is_dir():
        raise MissingInputError(f"{data_dir}: missing OXTS data directory")
    values = np.empty((len(times), len(OXTS_FIELDS)), dtype=np.float64)
    for i in range(len(times)):
        path = data_dir / f"{i:010d}.txt"
        if not path.is_file():
            raise MissingInputError(
                f"{path}: missing OXTS packet ({oxts_dir / 'timestamps.txt'} has {len(times)} lines)")
        text = read_text(path, "OXTS packet")
        fields = text.split()
        if len(fields) != len(OXTS_FIELDS):
            raise KittiImportError(f"{path}: expected {len(OXTS_FIELDS)} OXTS fields, found {len(fields)}")
        try:
            values[i] = [float(x) for x in fields]
        except ValueError:
            raise KittiImportError(f"{path}: not a number in {text.strip()!r}") from None
    used = list(IMU_COLUMNS + GNSS_COLUMNS) + [3, 4, 5]  # + roll pitch yaw (--drive poses)
    bad = np.argwhere(~np.isfinite(values[:, used]))
    if bad.size:
        row, col = (int(v) for v in bad[0])
        raise KittiImportError(
            f"{data_dir / f'{row:010d}.txt'}: non-finite {OXTS_FIELDS[used[col]]} ({values[row, used[col]]})"
        )
    for name, (low, high) in OXTS_LIMITS.items():
        column = values[:, OXTS_FIELDS.index(name)]
        out = np.flatnonzero((column < low) | (column > high))
        if out.size:
            row = int(out[0])
            raise KittiImportError(
                f"{data_dir / f'{row:010d}.txt'}: {name} = {column[row]:g} is outside [{low:g}, {high:g}] "
                f"(packet {row}, line {row + 1} of {oxts_dir / 'timestamps.txt'}; {out.size} packet(s) in all): "
                "a corrupt OXTS packet")
    extra = sum(1 for _ in data_dir.glob("*.txt")) - len(times)
    if extra > 0:
        raise KittiImportError(f"{data_dir}: {extra} more packet files than lines in timestamps.txt")
    return OxtsLog(oxts_dir, times, values)


@dataclass
class Gap:
    """An OXTS interval longer than GAP_FACTOR periods (lines are 1-based in timestamps.txt)."""

    after_line: int
    before_line: int
    start_s: float  # seconds relative to the sequence's first camera stamp
    end_s: float
    dropped_packets: int
    interpolated: bool  # False: longer than max_interp_gap (refused or flagged)

    def to_dict(self) -> dict:
        return {
            "oxts_lines": [self.after_line, self.before_line],
            "start_s": round(self.start_s, 6), "seconds": round(self.end_s - self.start_s, 6),
            "dropped_packets": self.dropped_packets, "interpolated": self.interpolated,
        }


def clean_oxts(log: OxtsLog) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Drop packets that repeat the previous stamp; refuse a stamp that goes back.

    Returns (times_ns, values, line numbers kept (1-based), dropped duplicate lines).
    """
    times, values = log.times_ns, log.values
    steps = np.diff(times)
    back = np.flatnonzero(steps < 0)
    if back.size:
        i = int(back[0]) + 1
        raise KittiImportError(
            f"{log.directory / 'timestamps.txt'}:{i + 1}: timestamp jumps back by "
            f"{(times[i - 1] - times[i]) / 1e9:.6f} s (line {i} is later)"
        )
    keep = np.concatenate([[True], steps > 0])
    lines = np.arange(1, len(times) + 1)
    return times[keep], values[keep], lines[keep], [int(x) for x in lines[~keep]]


# ---------------------------------------------------------------------------------------
# resampling


@dataclass
class Resampled:
    imu: np.ndarray  # (M, 6)
    gnss: np.ndarray  # (F, 3), NaN rows at frames inside long gaps (allow_long_gaps only)
    attitude: np.ndarray  # (F, 3) roll pitch yaw at the frames (yaw unwrapped), never NaN
    gaps: list[Gap]  # every gap that overlaps the sequence's time span
    flagged_imu: list[list[int]] = field(default_factory=list)  # [first, last] sample ranges
    edge_s: tuple[float, float] = (0.0, 0.0)  # grid time before the first / after the last packet


def _ranges(mask: np.ndarray) -> list[list[int]]:
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    return [[int(a), int(b)] for a, b in zip(starts, ends)]


def resample(
    oxts_s: np.ndarray,
    values: np.ndarray,
    lines: np.ndarray,
    camera_s: np.ndarray,
    *,
    max_interp_gap: float = DEFAULT_MAX_INTERP_GAP_S,
    allow_long_gaps: bool = False,
    where: str = "OXTS",
) -> Resampled:
    """OXTS packets at oxts_s (seconds, strictly increasing) -> the layout's grids.

    camera_s: (F,) camera stamps in the same clock. Returns IMU (F-1)*10+1 samples of the
    IMU_COLUMNS and lat lon alt at every frame; raises KittiImportError on a long gap unless
    allow_long_gaps (see the module docstring).
    """
    frames = len(camera_s)
    grid = imu_times(camera_s, (frames - 1) * kitti.IMU_PER_FRAME + 1)
    imu = np.stack([np.interp(grid, oxts_s, values[:, c]) for c in IMU_COLUMNS], -1)
    gnss = np.stack([np.interp(camera_s, oxts_s, values[:, c]) for c in GNSS_COLUMNS], -1)
    angles = values[:, 3:6].copy()
    angles[:, 2] = np.unwrap(angles[:, 2])  # yaw wraps at +-pi
    attitude = np.stack([np.interp(camera_s, oxts_s, angles[:, c]) for c in range(3)], -1)

    steps = np.diff(oxts_s)
    gaps = []
    for i in np.flatnonzero(steps > GAP_FACTOR * OXTS_PERIOD_S):
        a, b = float(oxts_s[i]), float(oxts_s[i + 1])
        if b <= grid[0] or a >= grid[-1]:
            continue  # outside the part of the drive the sequence uses
        gaps.append(Gap(int(lines[i]), int(lines[i + 1]), a, b,
                        max(int(round((b - a) / OXTS_PERIOD_S)) - 1, 1), b - a <= max_interp_gap))

    def long_mask(t: np.ndarray) -> np.ndarray:
        right = np.searchsorted(oxts_s, t, side="left")
        inner = (right > 0) & (right < len(oxts_s))
        span = np.zeros_like(t)
        r = right[inner]
        span[inner] = np.where(oxts_s[r] == t[inner], 0.0, oxts_s[r] - oxts_s[r - 1])
        span[~inner] = np.where(t[~inner] < oxts_s[0], oxts_s[0] - t[~inner], t[~inner] - oxts_s[-1])
        return span > max_interp_gap

    bad_imu, bad_gnss = long_mask(grid), long_mask(camera_s)
    edge = (max(float(oxts_s[0] - grid[0]), 0.0), max(float(grid[-1] - oxts_s[-1]), 0.0))
    if bad_imu.any() and not allow_long_gaps:
        problems = [f"{g.end_s - g.start_s:.3f} s between lines {g.after_line} and {g.before_line} "
                    f"(at {g.start_s:.3f} s)" for g in gaps if not g.interpolated]
        if edge[0] > max_interp_gap:
            problems.append(f"the first packet is {edge[0]:.3f} s after the first camera frame")
        if edge[1] > max_interp_gap:
            problems.append(f"the last packet is {edge[1]:.3f} s before the last camera frame")
        raise KittiImportError(
            f"{where}: gap longer than --max-interp-gap {max_interp_gap} s inside the sequence: "
            + "; ".join(problems) + " (pass --allow-long-gaps to interpolate and flag it)"
        )
    gnss[bad_gnss] = np.nan
    return Resampled(imu, gnss, attitude, gaps, _ranges(bad_imu), edge)


# ---------------------------------------------------------------------------------------
# calibration


def read_calib_file(path: Path) -> dict[str, np.ndarray]:
    """KITTI calibration text: `key: numbers` per line -> {key: float64 array}.

    Lines whose value is not a list of numbers (e.g. `calib_time: 09-Jan-2012 13:57:47`)
    are skipped; a line without a colon is an error naming it.
    """
    if not path.is_file():
        raise MissingInputError(f"{path}: missing calibration file")
    out: dict[str, np.ndarray] = {}
    for i, line in enumerate(read_text(path, "calibration file").splitlines()):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise KittiImportError(f"{path}:{i + 1}: expected 'key: values', found {line.strip()!r}")
        try:
            out[key.strip()] = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            continue
    return out


def _rotation(calib: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in calib or calib[key].size != 9:
        found = "missing" if key not in calib else f"{calib[key].size} numbers"
        raise KittiImportError(f"{path}: {key} must hold 9 numbers ({found})")
    rot = calib[key].reshape(3, 3)
    if not np.isfinite(rot).all() or np.abs(rot @ rot.T - np.eye(3)).max() > 1e-3 or np.linalg.det(rot) <= 0:
        raise KittiImportError(f"{path}: {key} is not a rotation matrix")
    return rot


def _rigid(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    rot = _rotation(calib, "R", path)
    if "T" not in calib or calib["T"].size != 3 or not np.isfinite(calib["T"]).all():
        raise KittiImportError(f"{path}: T must hold 3 finite numbers")
    return geometry.make_pose(rot, calib["T"])


def cam_imu_transform(date_dir: Path) -> np.ndarray:
    """4x4 T_cam_imu: IMU (OXTS) coordinates -> rectified camera 0 (the frame of poses/XX.txt).

    T = R_rect_00 (calib_cam_to_cam) @ T_cam0_velo (calib_velo_to_cam) @ T_velo_imu
    (calib_imu_to_velo). Rectified cameras 0-3 share this rotation (they differ by a
    baseline along x), so R_cam_imu also holds for image_2.
    """
    velo_imu = _rigid(read_calib_file(date_dir / "calib_imu_to_velo.txt"), date_dir / "calib_imu_to_velo.txt")
    cam_velo = _rigid(read_calib_file(date_dir / "calib_velo_to_cam.txt"), date_dir / "calib_velo_to_cam.txt")
    cam_path = date_dir / "calib_cam_to_cam.txt"
    rect = geometry.make_pose(_rotation(read_calib_file(cam_path), "R_rect_00", cam_path), np.zeros(3))
    return rect @ cam_velo @ velo_imu


def format_calib_imu(t_cam_imu: np.ndarray) -> str:
    """The text of sequences/XX/calib_imu.txt (read by dap.data.kitti.load_cam_imu_calibration)."""
    rot = " ".join(f"{x:.9e}" for x in t_cam_imu[:3, :3].reshape(-1))
    full = " ".join(f"{x:.9e}" for x in t_cam_imu[:3, :4].reshape(-1))
    return f"R_cam_imu: {rot}\nT_cam_imu: {full}\n"


def oxts_poses(lla: np.ndarray, attitude: np.ndarray, t_cam_imu: np.ndarray) -> np.ndarray:
    """OXTS lat lon alt and roll pitch yaw per frame -> (F, 4, 4) camera poses, KITTI style.

    The raw devkit's convertOxtsToPose: Mercator metres with scale cos(lat of frame 0),
    altitude up, R_world_imu = Rz(yaw) Ry(pitch) Rx(roll) (yaw 0 = east); then the
    rectified camera 0: T_world_cam = T_world_imu inv(T_cam_imu), relative to frame 0, as
    poses/XX.txt are (how KITTI made the odometry ground truth from the same unit).
    """
    scale = geometry.mercator_scale(float(lla[0, 0]))
    mx, my = geometry.latlon_to_mercator(lla[:, 0], lla[:, 1], scale)
    world_imu = geometry.make_pose(geometry.euler_to_matrix(attitude), np.stack([mx, my, lla[:, 2]], -1))
    world_cam = world_imu @ geometry.invert_pose(t_cam_imu)
    return geometry.invert_pose(world_cam[0]) @ world_cam


# ---------------------------------------------------------------------------------------
# checks of the result


def gyro_pose_lag(
    poses: np.ndarray, times: np.ndarray, imu: np.ndarray, r_cam_imu: np.ndarray, max_lag: float = 15.0
) -> dict:
    """How many IMU samples the gyro lags the ground-truth rotations (a timing check).

    For each candidate lag L (0.25-sample steps, |L| <= max_lag) the gyro is integrated
    (trapezoid) over samples 10k + L .. 10k + 10 + L and compared with pair k's relative
    rotation of the poses, expressed in the IMU frame. Returns the best lag, the RMS angle
    error there and at L = 0 (degrees). Lag 0 means sample 10k is at image k.
    """
    rel = geometry.relative_poses(poses)[:, :3, :3]
    rel_imu = np.einsum("ji,njk,kl->nil", r_cam_imu, rel, r_cam_imu)
    from scipy.spatial.transform import Rotation

    truth = Rotation.from_matrix(rel_imu).as_rotvec()
    gyro = imu[:, 3:6]
    n = np.arange(len(gyro), dtype=np.float64)
    integral = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (gyro[:-1] + gyro[1:]), 0)])
    margin = int(math.ceil(max_lag / kitti.IMU_PER_FRAME)) + 1
    pairs = np.arange(margin, len(rel) - margin)
    if pairs.size < 5:
        return {"lag_samples": None, "rms_deg": None, "rms_deg_at_0": None}
    step = np.diff(times)[pairs] / kitti.IMU_PER_FRAME

    def rms(lag: float) -> float:
        a = pairs * kitti.IMU_PER_FRAME + lag
        b = a + kitti.IMU_PER_FRAME
        delta = np.stack([np.interp(b, n, integral[:, i]) - np.interp(a, n, integral[:, i]) for i in range(3)], -1)
        err = np.linalg.norm(delta * step[:, None] - truth[pairs], axis=1)
        return float(np.degrees(np.sqrt(np.mean(err**2))))

    lags = np.arange(-max_lag, max_lag + 1e-9, 0.25)
    errors = [rms(float(lag)) for lag in lags]
    best = int(np.argmin(errors))
    return {"lag_samples": float(lags[best]), "rms_deg": errors[best], "rms_deg_at_0": rms(0.0)}


def gnss_pose_step_rms(poses: np.ndarray, gnss: np.ndarray) -> float | None:
    """RMS difference (m) of per-frame travel from the poses and from the GNSS fixes.

    KITTI's Mercator projection (dap.geometry) makes the fixes metres; a wrong mapping or
    clock shows up as travel that disagrees. None without two consecutive valid fixes.
    """
    valid = np.isfinite(gnss).all(axis=1)
    if valid.sum() < 2:
        return None
    enu = np.full(gnss.shape, np.nan)
    enu[valid] = geometry.gnss_to_enu(gnss[valid])
    gnss_step = np.linalg.norm(np.diff(enu, axis=0), axis=1)
    pose_step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    ok = np.isfinite(gnss_step)
    return float(np.sqrt(np.mean((gnss_step[ok] - pose_step[ok]) ** 2))) if ok.any() else None


# ---------------------------------------------------------------------------------------
# one sequence


def _write_atomic(path: Path, data: bytes | str) -> None:
    tmp = path.with_name(path.name + ".partial")
    if isinstance(data, str):
        tmp.write_text(data)
    else:
        tmp.write_bytes(data)
    tmp.replace(path)


def _mat_bytes(imu: np.ndarray) -> bytes:
    """savemat with a fixed header (scipy stamps the creation time into it)."""
    from scipy.io import savemat

    buf = io.BytesIO()
    savemat(buf, {kitti.IMU_KEY: np.ascontiguousarray(imu, dtype=np.float64)})
    raw = bytearray(buf.getvalue())
    raw[:116] = b"MATLAB 5.0 MAT-file, written by dap.data.import_kitti".ljust(116, b" ")
    return bytes(raw)


def _image_sources(src: Path, names: list[str], what: str) -> list[Path]:
    if not src.is_dir():
        raise MissingInputError(f"{src}: missing image directory ({what}; or --images none)")
    paths = [src / n for n in names]
    for path in paths:
        if not path.is_file():
            raise MissingInputError(f"{path}: missing image (the sequence has {len(names)} frames)")
    return paths


def _place_images(paths: list[Path], dst: Path, mode: str) -> None:
    dst.mkdir(parents=True, exist_ok=True)  # a fresh folder of the staging root
    for i, path in enumerate(paths):
        target = dst / f"{i:06d}.png"
        try:
            if mode == "symlink":
                target.symlink_to(path.resolve())
            elif mode == "hardlink":
                os.link(path, target)
            else:
                shutil.copyfile(path, target)
        except OSError as exc:
            raise KittiImportError(f"{target}: cannot {mode} {path} ({exc}); try another --images mode") from exc


def _check_text_rows(path: Path, frames: int, what: str) -> None:
    rows = len([ln for ln in read_text(path, what + " file").splitlines() if ln.strip()])
    if rows != frames:
        raise KittiImportError(f"{path}: {rows} {what} but the raw mapping gives {frames} frames")


@dataclass
class _RawData:
    """What one import reads from the raw drive, checked."""

    raw_range: RawRange
    cam_path: Path
    camera_s: np.ndarray  # (F,) s from the first frame's stamp
    oxts_dir: Path
    packets: int
    duplicates: list[int]
    res: Resampled
    t_cam_imu: np.ndarray
    drive_gaps: dict  # over the whole OXTS log, not only the sequence's span


def _read_raw(raw: Path, raw_range: RawRange, where: str, max_interp_gap: float, allow_long_gaps: bool) -> _RawData:
    date_dir = raw / raw_range.date
    cam_path = date_dir / f"{raw_range.drive}_sync" / "image_02" / "timestamps.txt"
    if not cam_path.is_file():
        note = " (this drive is not in the public raw data)" if raw_range.drive in UNPUBLISHED_DRIVES else ""
        raise MissingInputError(f"{cam_path}: missing camera timestamps of {where} ({raw_range.drive}_sync.zip){note}")
    cam_all = read_timestamps(cam_path)
    if len(cam_all) <= raw_range.end:
        raise KittiImportError(f"{cam_path}: {len(cam_all)} frames, {where} needs frame {raw_range.end}")
    cam_ns = cam_all[raw_range.start : raw_range.end + 1]
    bad = np.flatnonzero(np.diff(cam_ns) <= 0)
    if bad.size:
        line = raw_range.start + int(bad[0]) + 2
        raise KittiImportError(f"{cam_path}:{line}: camera timestamps must increase")
    origin = int(cam_ns[0])
    oxts_dir = date_dir / f"{raw_range.drive}_extract" / "oxts"
    log = read_oxts(oxts_dir)
    oxts_ns, values, lines, duplicates = clean_oxts(log)
    camera_s = (cam_ns - origin) / 1e9
    res = resample((oxts_ns - origin) / 1e9, values, lines, camera_s, max_interp_gap=max_interp_gap,
                   allow_long_gaps=allow_long_gaps, where=f"{oxts_dir} ({where})")
    steps = np.diff(oxts_ns) / 1e9
    long_steps = steps[steps > GAP_FACTOR * OXTS_PERIOD_S]
    drive_gaps = {"gaps": int(long_steps.size),
                  "dropped_packets": int(np.maximum(np.rint(long_steps / OXTS_PERIOD_S) - 1, 1).sum()),
                  "longest_s": float(long_steps.max()) if long_steps.size else 0.0}
    return _RawData(raw_range, cam_path, camera_s, oxts_dir, len(log.times_ns), duplicates, res,
                    cam_imu_transform(date_dir), drive_gaps)


def _staged_files(stage: Path, name: str) -> list[tuple[Path, Path]]:
    """(staged file, its place in the output) of one sequence, relative paths; times.txt
    last, so that the loader sees a sequence only once its other files are in place."""
    seq = Path("sequences") / name
    files = [seq / "image_2" / p.name for p in sorted((stage / seq / "image_2").glob("*.png"))]
    files += [seq / f for f in ("calib.txt", kitti.CAM_IMU_CALIB_FILE) if (stage / seq / f).is_file()]
    files += [Path("poses") / f"{name}.txt", Path("imus") / f"{name}.mat", Path("gnss") / f"{name}.txt",
              seq / "times.txt"]
    return [(stage / f, f) for f in files]


def _move_into_place(stage: Path, out: Path, name: str, images: str) -> None:
    """Move one staged sequence into OUT, replacing that sequence's files there."""
    if images != "none":
        dst = kitti.image_dir(out, name)
        if dst.is_symlink():
            dst.unlink()  # a link to someone's folder: never delete through it
        dst.mkdir(parents=True, exist_ok=True)
        for old in dst.glob("*.png"):
            old.unlink()
    for src, rel in _staged_files(stage, name):
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(src, out / rel)


def _write_sequence(
    name: str, out: Path, data: _RawData, *, images: str, image_paths: list[Path], poses_text: bytes,
    times_text: bytes | None, extra: dict[str, bytes], report: dict,
) -> dict:
    """Write one sequence, load it back with dap.data.kitti, add the checks to the report.

    The files are written into a temporary folder next to OUT (same file system), loaded
    and checked there, and moved into OUT only when all of that succeeded; on any error the
    folder is removed and OUT is as it was.
    """
    real_out = out.resolve()
    real_out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{real_out.name}.import-{name}-", dir=real_out.parent))
    try:
        try:
            report = _stage_sequence(name, stage, data, images=images, image_paths=image_paths,
                                     poses_text=poses_text, times_text=times_text, extra=extra, report=report)
        except kitti.KittiFormatError as exc:  # a value no input check caught
            raise KittiImportError(f"sequence {name}: the imported files fail the loader's checks, nothing was "
                                   f"written: {str(exc).replace(str(stage), str(out))}") from exc
        _move_into_place(stage, out, name, images)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    _merge_report(out, name, report)
    return report


def _stage_sequence(
    name: str, out: Path, data: _RawData, *, images: str, image_paths: list[Path], poses_text: bytes,
    times_text: bytes | None, extra: dict[str, bytes], report: dict,
) -> dict:
    """_write_sequence's files into the staging root OUT, loaded back and checked."""
    res = data.res
    seq_dir = kitti.sequence_dir(out, name)
    seq_dir.mkdir(parents=True, exist_ok=True)
    for sub in ("poses", "imus", "gnss"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    if images != "none":
        _place_images(image_paths, kitti.image_dir(out, name), images)
    if times_text is None:
        times_text = "".join(f"{t:.6e}\n" for t in data.camera_s).encode()
    kitti.times_path(out, name).write_bytes(times_text)
    for file_name, content in extra.items():
        (seq_dir / file_name).write_bytes(content)
    kitti.poses_path(out, name).write_bytes(poses_text)
    kitti.imu_path(out, name).write_bytes(_mat_bytes(res.imu))
    kitti.gnss_path(out, name).write_text(format_gnss(res.gnss))
    (seq_dir / kitti.CAM_IMU_CALIB_FILE).write_text(format_calib_imu(data.t_cam_imu))

    # the result must be what the loader accepts; then the checks
    seq = kitti.load_sequence(out, name, require_images=images != "none", require_imu=True)
    r_cam_imu = seq.cam_imu_rotation if seq.cam_imu_rotation is not None else geometry.R_CAM_IMU
    gaps = [g.to_dict() for g in res.gaps]
    steps = np.diff(data.camera_s)
    report = {
        "drive": data.raw_range.drive, "raw_frames": [data.raw_range.start, data.raw_range.end],
        "frames": data.raw_range.frames, "imu_samples": int(res.imu.shape[0]), "oxts_packets": data.packets,
        "camera_timestamps": str(data.cam_path), "oxts": str(data.oxts_dir),
        **report,
        "camera_interval_s": {"median": float(np.median(steps)), "max": float(np.max(steps))},
        "oxts_duplicate_lines": data.duplicates,
        "gaps": gaps,
        "dropped_packets": int(sum(g["dropped_packets"] for g in gaps)),
        "drive_gaps": data.drive_gaps,
        "long_gaps_flagged": [g for g in gaps if not g["interpolated"]],
        "flagged_imu_samples": res.flagged_imu,
        "gnss_outage_frames": int(np.isnan(res.gnss).any(axis=1).sum()),
        "edge_s": list(res.edge_s),
        "cam_imu_angle_to_default_deg": float(np.degrees(geometry.rotation_angle(geometry.R_CAM_IMU.T @ r_cam_imu))),
        "gyro_pose_lag": gyro_pose_lag(seq.poses, seq.times, seq.imu, r_cam_imu),
        "gnss_pose_step_rms_m": gnss_pose_step_rms(seq.poses, res.gnss),
    }
    return report


def import_sequence(
    name: str,
    odometry: Path,
    raw: Path,
    out: Path,
    *,
    raw_range: RawRange | None = None,
    images: str = "symlink",
    max_interp_gap: float = DEFAULT_MAX_INTERP_GAP_S,
    allow_long_gaps: bool = False,
    max_time_mismatch: float = DEFAULT_MAX_TIME_MISMATCH_S,
) -> dict:
    """Import odometry sequence `name`; returns its report (also merged into import_kitti.json).

    Everything is read and checked before anything is written.
    """
    odometry, raw, out = Path(odometry), Path(raw), Path(out)
    if raw_range is None:
        if name not in ODOMETRY_TO_RAW:
            raise KittiImportError(f"sequence {name}: not in the odometry-to-raw mapping ({sorted(ODOMETRY_TO_RAW)})")
        raw_range = ODOMETRY_TO_RAW[name]
    frames = raw_range.frames
    where = f"sequence {name} ({raw_range.drive} frames {raw_range.start}-{raw_range.end})"

    pose_src = kitti.poses_path(odometry, name)
    if not pose_src.is_file():
        raise MissingInputError(f"{pose_src}: missing poses file (data_odometry_poses)")
    _check_text_rows(pose_src, frames, "poses")
    data = _read_raw(raw, raw_range, where, max_interp_gap, allow_long_gaps)

    odo_times = kitti.times_path(odometry, name)
    mismatch = None
    if odo_times.is_file():
        times = kitti.read_times(odo_times)
        if len(times) != frames:
            raise KittiImportError(f"{odo_times}: {len(times)} times but the raw mapping gives {frames} frames")
        diff = np.abs((times - times[0]) - data.camera_s)
        mismatch = float(diff.max())
        if mismatch > max_time_mismatch:
            k = int(np.argmax(diff))
            raise KittiImportError(
                f"{odo_times}: frame {k} is {mismatch:.4f} s away from the raw camera stamp "
                f"({data.cam_path} line {raw_range.start + k + 1}); wrong raw drive or frame range? "
                f"(--max-time-mismatch {max_time_mismatch})"
            )
    image_paths = []
    if images != "none":
        image_paths = _image_sources(kitti.image_dir(odometry, name), [f"{i:06d}.png" for i in range(frames)],
                                     "data_odometry_color")
    odo_calib = kitti.sequence_dir(odometry, name) / "calib.txt"
    extra = {"calib.txt": odo_calib.read_bytes()} if odo_calib.is_file() else {}
    report = {
        "poses_source": str(pose_src),
        "times_source": str(odo_times) if odo_times.is_file() else str(data.cam_path),
        "times_max_mismatch_s": mismatch,
    }
    return _write_sequence(name, out, data, images=images, image_paths=image_paths, poses_text=pose_src.read_bytes(),
                           times_text=odo_times.read_bytes() if odo_times.is_file() else None, extra=extra,
                           report=report)


def import_drive(
    drive: str,
    raw: Path,
    out: Path,
    *,
    name: str | None = None,
    start: int = 0,
    end: int | None = None,
    images: str = "symlink",
    max_interp_gap: float = DEFAULT_MAX_INTERP_GAP_S,
    allow_long_gaps: bool = False,
) -> dict:
    """Import frames start..end (default: all) of any synced raw drive as sequence `name`.

    Images: the drive's rectified colour camera (DRIVE_sync/image_02/data); poses from the
    OXTS solution at the camera stamps (`oxts_poses`), the ground truth KITTI's odometry
    benchmark derives from the same unit; times from the camera stamps.
    """
    raw, out = Path(raw), Path(out)
    if not _DRIVE_RE.fullmatch(drive):
        raise KittiImportError(f"drive {drive!r}: expected a name like 2011_09_26_drive_0005")
    name = name or drive
    cam_path = raw / drive[:10] / f"{drive}_sync" / "image_02" / "timestamps.txt"
    if end is None:
        end = len(read_timestamps(cam_path)) - 1 if cam_path.is_file() else start
    if not 0 <= start < end:
        raise KittiImportError(f"drive {drive}: frame range {start}-{end} needs 0 <= start < end")
    raw_range = RawRange(drive, start, end)
    data = _read_raw(raw, raw_range, f"drive {drive} frames {start}-{end}", max_interp_gap, allow_long_gaps)
    image_paths = []
    if images != "none":
        image_paths = _image_sources(cam_path.parent / "data", [f"{i:010d}.png" for i in range(start, end + 1)],
                                     f"{drive}_sync")
    valid_lla = data.res.gnss.copy()
    nan = np.isnan(valid_lla).any(axis=1)
    if nan.any():  # long gaps (allow_long_gaps): the poses use the interpolated position
        frames_s = data.camera_s
        ok = ~nan
        valid_lla = np.stack([np.interp(frames_s, frames_s[ok], valid_lla[ok, c]) for c in range(3)], -1)
    poses = oxts_poses(valid_lla, data.res.attitude, data.t_cam_imu)
    poses_text = "".join(" ".join(f"{x:.9e}" for x in row) + "\n" for row in geometry.poses_to_kitti_rows(poses))
    report = {"poses_source": f"OXTS ({data.oxts_dir})", "times_source": str(cam_path), "times_max_mismatch_s": None}
    return _write_sequence(name, out, data, images=images, image_paths=image_paths, poses_text=poses_text.encode(),
                           times_text=None, extra={}, report=report)


def _merge_report(out: Path, name: str, report: dict) -> None:
    path = out / REPORT_NAME
    try:
        merged = json.loads(path.read_text()) if path.is_file() else {}
    except json.JSONDecodeError:
        merged = {}  # a broken report of an earlier run is rewritten, not trusted
    merged[name] = report
    _write_atomic(path, json.dumps(dict(sorted(merged.items())), indent=2) + "\n")


def format_report(name: str, r: dict) -> str:
    lag = r["gyro_pose_lag"]
    lag_text = "n/a" if lag["lag_samples"] is None else (
        f"{lag['lag_samples']:+.2f} samples (rms {lag['rms_deg']:.3f} deg; {lag['rms_deg_at_0']:.3f} at 0)")
    step = r["gnss_pose_step_rms_m"]
    long_gaps = len(r["long_gaps_flagged"])
    return (
        f"{name}: {r['drive']} frames {r['raw_frames'][0]}-{r['raw_frames'][1]} -> {r['frames']} frames, "
        f"{r['imu_samples']} IMU samples from {r['oxts_packets']} OXTS packets\n"
        f"    OXTS gaps: {len(r['gaps'])} ({r['dropped_packets']} dropped packets), "
        f"{long_gaps} longer than the interpolation limit (flagged), "
        f"{len(r['oxts_duplicate_lines'])} duplicate stamps dropped\n"
        f"    R_cam_imu {r['cam_imu_angle_to_default_deg']:.2f} deg from dap.geometry.R_CAM_IMU; "
        f"gyro vs poses best at {lag_text}; GNSS vs pose travel rms "
        + ("n/a" if step is None else f"{step:.3f} m/frame")
        + (f"\n    warning: the IMU looks {lag['lag_samples']:+.2f} samples off the poses "
           "(clock offset, or the wrong drive / frame range?)"
           if lag["lag_samples"] is not None and abs(lag["lag_samples"]) >= LAG_WARNING_SAMPLES else "")
    )


# ---------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m dap.data.import_kitti",
        description="Build the KITTI training layout (images, poses, 100 Hz IMU, GNSS, IMU-camera calibration) "
                    "from the KITTI odometry and raw downloads, or from one raw drive (--drive).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--odometry", type=Path, default=None,
                   help="odometry 'dataset' folder holding sequences/XX/image_2 and poses/XX.txt")
    p.add_argument("--raw", type=Path, required=True,
                   help="raw-data folder holding DATE/calib_*.txt, DATE/DRIVE_extract/oxts, DATE/DRIVE_sync/image_02")
    p.add_argument("--out", type=Path, required=True, help="output data root")
    p.add_argument("--sequences", nargs="+", default=None,
                   help="odometry sequences (default: every mapped one with odometry poses, 03 excepted: "
                        "its raw drive is not public)")
    p.add_argument("--drive", default=None,
                   help="instead of odometry sequences: one synced raw drive (e.g. 2011_09_26_drive_0005), "
                        "images from DRIVE_sync/image_02, poses from the OXTS solution")
    p.add_argument("--frames", default=None, metavar="START-END", help="with --drive: raw frame range (default all)")
    p.add_argument("--name", default=None, help="with --drive: sequence name (default the drive name)")
    p.add_argument("--images", choices=IMAGE_MODES, default="symlink", help="how image_2 is populated")
    p.add_argument("--max-interp-gap", type=float, default=DEFAULT_MAX_INTERP_GAP_S,
                   help="longest OXTS interval (s) interpolated over; longer gaps stop the import")
    p.add_argument("--allow-long-gaps", action="store_true",
                   help="interpolate longer gaps too, flag them in import_kitti.json and mark their GNSS as outages")
    p.add_argument("--max-time-mismatch", type=float, default=DEFAULT_MAX_TIME_MISMATCH_S,
                   help="largest allowed difference (s) between odometry times.txt and the raw camera stamps")
    p.add_argument("--skip-missing", action="store_true",
                   help="skip (with a message) sequences whose downloads are incomplete")
    return add_debug_flag(p)


def _frame_range(text: str | None) -> tuple[int, int | None]:
    if text is None:
        return 0, None
    m = re.fullmatch(r"(\d+)-(\d+)", text.strip())
    if m is None:
        raise KittiImportError(f"--frames {text!r}: expected START-END, e.g. 0-153")
    return int(m.group(1)), int(m.group(2))


@command
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not math.isfinite(args.max_interp_gap) or args.max_interp_gap < 0:
        parser.error("--max-interp-gap must be a finite number >= 0")
    if args.drive is None and args.odometry is None:
        parser.error("--odometry is required (or --drive for one raw drive)")
    if args.drive is not None and (args.odometry is not None or args.sequences is not None):
        parser.error("--drive imports one raw drive: do not combine it with --odometry / --sequences")
    if args.drive is None and (args.frames is not None or args.name is not None):
        parser.error("--frames and --name go with --drive")
    if args.odometry is not None and args.out.resolve() == args.odometry.resolve():
        parser.error("--out must differ from --odometry (the import copies files out of it)")
    common = dict(images=args.images, max_interp_gap=args.max_interp_gap, allow_long_gaps=args.allow_long_gaps)
    if args.drive is not None:
        try:
            start, end = _frame_range(args.frames)
        except KittiImportError as exc:
            parser.error(str(exc))
        jobs = [(args.name or args.drive, lambda: import_drive(
            args.drive, args.raw, args.out, name=args.name, start=start, end=end, **common))]
    else:
        names = args.sequences
        if names is None:
            names = [n for n in ODOMETRY_TO_RAW if n != "03" and kitti.poses_path(args.odometry, n).is_file()]
            if not names:
                raise UserError(f"no poses/XX.txt for sequences 00-10 under {args.odometry}")
        jobs = [(n, lambda n=n: import_sequence(n, args.odometry, args.raw, args.out,
                                                max_time_mismatch=args.max_time_mismatch, **common)) for n in names]
    done, skipped = 0, []
    for name, job in jobs:
        try:
            report = job()  # any other error of the input ends the command in one line (dap.cli)
        except MissingInputError as exc:
            if not args.skip_missing:
                raise
            print(f"skipped {name}: {exc}", file=sys.stderr)
            skipped.append(name)
            continue
        print(format_report(name, report))
        done += 1
    print(f"imported {done} sequence(s) into {args.out}" + (f"; skipped {' '.join(skipped)}" if skipped else ""))
    return 0 if done else EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
