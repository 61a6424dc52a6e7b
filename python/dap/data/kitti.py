"""KITTI-layout loader (docs/DESIGN.md section 5).

Layout under a data root::

    ROOT/sequences/XX/image_2/%06d.png   camera images (optional when require_images=False)
    ROOT/sequences/XX/times.txt          one timestamp (s) per image, strictly increasing
    ROOT/poses/XX.txt                    one row-major 3x4 pose per image (12 numbers)
    ROOT/imus/XX.mat                     MATLAB v5, key `imu_data_interp`,
                                         ((frames-1)*10+1, 6) = ax ay az wx wy wz, 100 Hz
    ROOT/gnss/XX.txt                     optional, one line per image: `lat lon alt`
                                         (`nan nan nan` marks an outage), or
                                         `lat lon alt status sigma_h sigma_v` (status 1 fix,
                                         0 outage, 2 no report; stated 1-sigma in metres,
                                         `nan` without a fix); see read_gnss_file
    ROOT/sequences/XX/calib_imu.txt      optional: `R_cam_imu: 9 numbers` (IMU -> rectified
                                         camera 0, row-major) and `T_cam_imu: 12 numbers`
                                         (3x4); absent: dap.geometry.R_CAM_IMU applies

The loader reads the real KITTI odometry files as they are (e.g. the ground truth, times
and IMU in ../shared/kitti, which has no images) and validates everything it reads: a bad
file raises `KittiFormatError` naming the file and, where it applies, the 1-based line or
row of the first offending value, so a broken data set fails at load time, not mid-epoch.
"""

from __future__ import annotations

import dataclasses

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from dap import geometry
from dap.timing import IMU_PER_FRAME  # 100 Hz IMU, 10 Hz camera (docs/DESIGN.md section 2)

IMU_KEY = "imu_data_interp"
IMU_CHANNELS = ("ax", "ay", "az", "wx", "wy", "wz")
CAM_IMU_CALIB_FILE = "calib_imu.txt"  # written by dap.data.import_kitti (docs/CONVENTIONS.md)
ROTATION_TOLERANCE = 1e-3  # max |R R^T - I| of a calibrated rotation
# Status column of a 6-column gnss/XX.txt (the generator's dap.data.gnss_sim.STATUS_*).
GNSS_OUTAGE, GNSS_FIX, GNSS_NO_REPORT = 0, 1, 2
# Physical bounds of the values a data set holds: far beyond what a vehicle's IMU or GNSS
# reports (a few g, a few rad/s), so a value past them is a corrupt file, refused at load
# time instead of overflowing the maths downstream (a 1e300 rad/s gyro sample).
MAX_ABS_ACCEL = 1000.0  # m/s^2, about 100 g
MAX_ABS_GYRO = 100.0  # rad/s, about 16 turns a second
MAX_ABS_ALTITUDE = 100_000.0  # m


class KittiFormatError(ValueError):
    """A file of a KITTI-layout data set is missing or malformed."""


@dataclass
class KittiSequence:
    """One loaded sequence. Arrays are float64; frame i of every array is image i."""

    name: str
    root: Path
    times: np.ndarray  # (F,) seconds
    poses: np.ndarray  # (F, 4, 4) T_world_i, world = camera 0 of frame 0
    imu: np.ndarray | None  # (M, 6) with M = (F-1)*10+1, or None when absent and allowed
    gnss_lla: np.ndarray | None  # (F, 3) lat lon alt, NaN rows are outages; None when absent
    image_paths: list[Path] = field(default_factory=list)  # empty when images are absent
    # (3, 3) p_cam = R p_imu from sequences/XX/calib_imu.txt; None: dap.geometry.R_CAM_IMU applies
    cam_imu_rotation: np.ndarray | None = None
    # Per frame, when gnss_lla is given (derived from it when not passed): (F,) int8 status
    # GNSS_FIX / GNSS_OUTAGE / GNSS_NO_REPORT, (F,) bool valid (= status GNSS_FIX) and (F, 2)
    # stated 1-sigma accuracy (horizontal per axis, vertical; m), NaN where unknown: no fix, or
    # a 3-column file, which states none.
    gnss_status: np.ndarray | None = None
    gnss_valid: np.ndarray | None = None
    gnss_sigma: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.gnss_lla is None:
            return
        frames = self.gnss_lla.shape[0]
        if self.gnss_status is None:
            finite = np.isfinite(self.gnss_lla).all(axis=1)
            self.gnss_status = np.where(finite, GNSS_FIX, GNSS_OUTAGE).astype(np.int8)
        if self.gnss_valid is None:
            self.gnss_valid = self.gnss_status == GNSS_FIX
        if self.gnss_sigma is None:
            self.gnss_sigma = np.full((frames, 2), math.nan)

    @property
    def num_frames(self) -> int:
        return int(self.times.shape[0])

    def frames_from(self, first: int, imu_per_frame: int = 10) -> "KittiSequence":
        """Frames first..F-1 as a sequence of its own (e.g. a validation tail); the IMU from
        frame first's sample on (imu_per_frame samples per frame)."""
        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[first:]

        return dataclasses.replace(
            self, times=self.times[first:], poses=self.poses[first:],
            imu=None if self.imu is None else self.imu[first * imu_per_frame:],
            gnss_lla=cut(self.gnss_lla), image_paths=self.image_paths[first:], gnss_status=cut(self.gnss_status),
            gnss_valid=cut(self.gnss_valid), gnss_sigma=cut(self.gnss_sigma))

    @property
    def has_images(self) -> bool:
        return len(self.image_paths) > 0


# ---------------------------------------------------------------------------------------
# paths


def sequence_dir(root: Path | str, name: str) -> Path:
    return Path(root) / "sequences" / name


def times_path(root: Path | str, name: str) -> Path:
    return sequence_dir(root, name) / "times.txt"


def image_dir(root: Path | str, name: str) -> Path:
    return sequence_dir(root, name) / "image_2"


def poses_path(root: Path | str, name: str) -> Path:
    return Path(root) / "poses" / f"{name}.txt"


def imu_path(root: Path | str, name: str) -> Path:
    return Path(root) / "imus" / f"{name}.mat"


def gnss_path(root: Path | str, name: str) -> Path:
    return Path(root) / "gnss" / f"{name}.txt"


def list_sequences(root: Path | str) -> list[str]:
    """Sorted names of the sequences under ROOT/sequences that have a times.txt."""
    seq_root = Path(root) / "sequences"
    if not seq_root.is_dir():
        raise KittiFormatError(f"{seq_root}: no sequences directory in data root {root}")
    return sorted(p.name for p in seq_root.iterdir() if (p / "times.txt").is_file())


# ---------------------------------------------------------------------------------------
# text tables


def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise KittiFormatError(f"{path}: missing {what} file")


def _read_table(path: Path, columns: int, what: str, allow_nan_rows: bool = False) -> np.ndarray:
    """Whitespace-separated numbers, `columns` per line -> (lines, columns) float64.

    Trailing blank lines are tolerated (editors add them); a blank line inside the file
    is an error because it would silently shift every later frame. With allow_nan_rows a
    line that is entirely NaN is accepted (a GNSS outage); any other non-finite value is an
    error naming the 1-based line.
    """
    _require_file(path, what)
    try:
        lines = path.read_bytes().decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise KittiFormatError(f"{path}: {what} file is not text (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise KittiFormatError(f"{path}: cannot read {what} file ({exc.strerror or exc})") from None
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise KittiFormatError(f"{path}: empty {what} file")
    out = np.empty((len(lines), columns), dtype=np.float64)
    for i, line in enumerate(lines):
        fields = line.split()
        if len(fields) != columns:
            raise KittiFormatError(
                f"{path}:{i + 1}: expected {columns} numbers, found {len(fields)}"
            )
        try:
            out[i] = [float(x) for x in fields]
        except ValueError:
            raise KittiFormatError(f"{path}:{i + 1}: not a number in {line.strip()[:80]!r}") from None
        finite = np.isfinite(out[i])
        if not finite.all() and not (allow_nan_rows and np.isnan(out[i]).all()):
            raise KittiFormatError(f"{path}:{i + 1}: non-finite value in {line.strip()[:80]!r}")
    return out


def read_times(path: Path) -> np.ndarray:
    times = _read_table(path, 1, "times")[:, 0]
    steps = np.diff(times)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0]) + 1  # 0-based index of the line that fails to increase
        raise KittiFormatError(
            f"{path}:{i + 1}: times must be strictly increasing "
            f"({float(times[i])} after {float(times[i - 1])} on line {i})"
        )
    return times


def read_poses(path: Path) -> np.ndarray:
    return geometry.poses_from_kitti_rows(_read_table(path, 12, "poses"))


def read_gnss(path: Path) -> np.ndarray:
    """(F, 3) lat lon alt of a 3- or 6-column gnss file, NaN rows where there is no fix."""
    return read_gnss_file(path)[0]


def read_gnss_file(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """gnss/XX.txt -> (lla (F, 3), status (F,) int8, sigma (F, 2)).

    Every line has the same number of fields, 3 or 6:
    - `lat lon alt`: a fix (all finite; status GNSS_FIX, sigma NaN: not stated) or
      `nan nan nan` (an outage: GNSS_OUTAGE);
    - `lat lon alt status sigma_h sigma_v`: status 1 (GNSS_FIX) with finite coordinates and
      a stated 1-sigma accuracy >= 0 (m, horizontal per axis and vertical); status 0
      (GNSS_OUTAGE, the receiver reports no fix) or 2 (GNSS_NO_REPORT, no report at this
      frame: a receiver slower than the camera) with the five numbers `nan`.
    Anything else is a KittiFormatError naming the 1-based line.
    """
    _require_file(path, "gnss")
    try:
        lines = path.read_bytes().decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise KittiFormatError(f"{path}: gnss file is not text (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise KittiFormatError(f"{path}: cannot read gnss file ({exc.strerror or exc})") from None
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise KittiFormatError(f"{path}: empty gnss file")
    columns = len(lines[0].split())
    if columns not in (3, 6):
        raise KittiFormatError(f"{path}:1: expected 3 or 6 numbers, found {columns}")
    if columns == 3:
        lla = _check_lla(path, _read_table(path, 3, "gnss", allow_nan_rows=True))
        status = np.where(np.isfinite(lla).all(axis=1), GNSS_FIX, GNSS_OUTAGE).astype(np.int8)
        return lla, status, np.full((len(lla), 2), math.nan)
    table = _read_table_nan(path, lines, 6)
    lla, code, sigma = table[:, :3], table[:, 3], table[:, 4:]
    for i in range(len(table)):
        where = f"{path}:{i + 1}"
        if code[i] == GNSS_FIX:
            if not np.isfinite(lla[i]).all():
                raise KittiFormatError(f"{where}: non-finite coordinate in a fix (status {GNSS_FIX})")
            if not (np.isfinite(sigma[i]).all() and (sigma[i] >= 0).all()):
                raise KittiFormatError(f"{where}: stated accuracy {sigma[i].tolist()} must be finite and >= 0")
        elif code[i] in (GNSS_OUTAGE, GNSS_NO_REPORT):
            if not np.isnan(table[i, [0, 1, 2, 4, 5]]).all():
                raise KittiFormatError(f"{where}: a line with status {int(code[i])} (no fix) must read nan in every other column")
        else:
            raise KittiFormatError(
                f"{where}: status {code[i]:g} is not {GNSS_FIX} (fix), {GNSS_OUTAGE} (outage) or {GNSS_NO_REPORT} (no report)"
            )
    return np.ascontiguousarray(_check_lla(path, lla)), code.astype(np.int8), np.ascontiguousarray(sigma)


def _check_lla(path: Path, lla: np.ndarray) -> np.ndarray:
    """lla, or a KittiFormatError naming the first line outside lat [-90, 90], lon [-180, 180],
    |alt| <= MAX_ABS_ALTITUDE (NaN rows, the outages, pass)."""
    limit = np.array([90.0, 180.0, MAX_ABS_ALTITUDE])
    with np.errstate(invalid="ignore"):
        bad = np.argwhere(np.abs(lla) > limit)
    if bad.size:
        row, col = (int(v) for v in bad[0])
        name = ("latitude", "longitude", "altitude")[col]
        raise KittiFormatError(f"{path}:{row + 1}: {name} {lla[row, col]:g} is outside [-{limit[col]:g}, "
                               f"{limit[col]:g}]")
    return lla


def _read_table_nan(path: Path, lines: list[str], columns: int) -> np.ndarray:
    """Like _read_table for `lines` already read, NaN allowed anywhere (checked by the caller)."""
    out = np.empty((len(lines), columns), dtype=np.float64)
    for i, line in enumerate(lines):
        fields = line.split()
        if len(fields) != columns:
            raise KittiFormatError(f"{path}:{i + 1}: expected {columns} numbers, found {len(fields)}")
        try:
            out[i] = [float(x) for x in fields]
        except ValueError:
            raise KittiFormatError(f"{path}:{i + 1}: not a number in {line.strip()[:80]!r}") from None
        if np.isinf(out[i]).any():
            raise KittiFormatError(f"{path}:{i + 1}: non-finite value in {line.strip()[:80]!r}")
    return out


def read_imu(path: Path) -> np.ndarray:
    """MATLAB v5 file with key `imu_data_interp` -> (M, 6) float64, all finite."""
    from scipy.io import loadmat

    _require_file(path, "IMU")
    try:
        mat = loadmat(str(path))
    except Exception as exc:  # scipy raises several types for corrupt files
        raise KittiFormatError(f"{path}: not a readable MATLAB file ({exc})") from exc
    if IMU_KEY not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise KittiFormatError(f"{path}: key {IMU_KEY!r} not found; keys found: {keys}")
    imu = np.asarray(mat[IMU_KEY])
    if imu.ndim != 2 or imu.shape[1] != len(IMU_CHANNELS):
        raise KittiFormatError(f"{path}: {IMU_KEY} has shape {imu.shape}, expected (M, 6)")
    if not np.issubdtype(imu.dtype, np.number):
        raise KittiFormatError(f"{path}: {IMU_KEY} has dtype {imu.dtype}, expected float")
    imu = imu.astype(np.float64, copy=False)
    bad = np.argwhere(~np.isfinite(imu))
    if bad.size:
        row, col = (int(v) for v in bad[0])
        raise KittiFormatError(
            f"{path}: non-finite IMU value {float(imu[row, col])} at row {row + 1} "
            f"(channel {IMU_CHANNELS[col]}), {len(bad)} bad value(s) in total"
        )
    limit = np.array([MAX_ABS_ACCEL] * 3 + [MAX_ABS_GYRO] * 3)
    bad = np.argwhere(np.abs(imu) > limit)
    if bad.size:
        row, col = (int(v) for v in bad[0])
        unit = "m/s^2" if col < 3 else "rad/s"
        raise KittiFormatError(
            f"{path}: IMU value {float(imu[row, col]):g} {unit} at row {row + 1} (channel {IMU_CHANNELS[col]}) is "
            f"beyond +-{limit[col]:g} {unit}, no vehicle IMU measures that; {len(bad)} such value(s) in total"
        )
    return imu


def load_cam_imu_calibration(seq_dir: Path | str) -> np.ndarray | None:
    """SEQ_DIR/calib_imu.txt -> (3, 3) float64 R_cam_imu (p_cam = R p_imu), None when absent.

    KITTI calibration style, one `key: numbers` per line: `R_cam_imu` (9 numbers, row-major,
    required) and `T_cam_imu` (12 numbers, row-major 3x4, optional; its rotation must equal
    R_cam_imu). Other keys (e.g. `calib_time`) are ignored. The camera is rectified camera 0,
    the frame of poses/XX.txt. R must be finite and a rotation to within ROTATION_TOLERANCE.
    """
    path = Path(seq_dir) / CAM_IMU_CALIB_FILE
    if not path.exists():
        return None
    if not path.is_file():
        raise KittiFormatError(f"{path}: not a file")
    entries: dict[str, tuple[int, list[str]]] = {}
    for i, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise KittiFormatError(f"{path}:{i + 1}: expected 'key: values', found {line.strip()!r}")
        key = key.strip()
        if key in entries:
            raise KittiFormatError(f"{path}:{i + 1}: {key} given twice")
        entries[key] = (i + 1, rest.split())

    def numbers(key: str, count: int) -> np.ndarray:
        line, fields = entries[key]
        if len(fields) != count:
            raise KittiFormatError(f"{path}:{line}: {key} needs {count} numbers, found {len(fields)}")
        try:
            values = np.array([float(x) for x in fields], dtype=np.float64)
        except ValueError:
            raise KittiFormatError(f"{path}:{line}: not a number in {key}") from None
        if not np.isfinite(values).all():
            raise KittiFormatError(f"{path}:{line}: non-finite value in {key}")
        return values

    if "R_cam_imu" not in entries:
        raise KittiFormatError(f"{path}: no R_cam_imu line")
    rot = numbers("R_cam_imu", 9).reshape(3, 3)
    error = float(np.abs(rot @ rot.T - np.eye(3)).max())
    if error > ROTATION_TOLERANCE or np.linalg.det(rot) <= 0:
        raise KittiFormatError(
            f"{path}:{entries['R_cam_imu'][0]}: R_cam_imu is not a rotation "
            f"(max |R R^T - I| = {error:.2e}, det = {np.linalg.det(rot):.6f})"
        )
    if "T_cam_imu" in entries:
        full = numbers("T_cam_imu", 12).reshape(3, 4)
        if np.abs(full[:, :3] - rot).max() > 1e-6:
            raise KittiFormatError(f"{path}:{entries['T_cam_imu'][0]}: T_cam_imu's rotation differs from R_cam_imu")
    return rot


# ---------------------------------------------------------------------------------------
# images


def _image_paths(root: Path | str, name: str, frames: int, require_images: bool) -> list[Path]:
    """Paths of image_2/%06d.png for frames 0..F-1.

    When the image directory is absent and images are not required, returns []. When it is
    present it must be complete: exactly one image per frame.
    """
    directory = image_dir(root, name)
    if not directory.is_dir():
        if require_images:
            raise KittiFormatError(
                f"{directory}: missing image directory (pass require_images=False to load without images)"
            )
        return []
    paths = [directory / f"{i:06d}.png" for i in range(frames)]
    for path in paths:
        if not path.is_file():
            raise KittiFormatError(f"{path}: missing image (sequence has {frames} frames)")
    found = sum(1 for _ in directory.glob("*.png"))
    if found != frames:
        raise KittiFormatError(
            f"{directory}: {found} images but {frames} frames in times.txt / poses"
        )
    return paths


def load_image(path: Path | str, height: int, width: int) -> np.ndarray:
    """Read an image -> uint8 (height, width, 3) RGB.

    When the stored size differs it is resized with cv2.INTER_AREA. This is the trainer's
    resize: a runtime that feeds the exported model raw camera frames must resize the same
    way (OpenCV INTER_AREA, to (width, height)) to see the pixels the model was trained on.
    """
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise KittiFormatError(f"{path}: cannot read image ({exc})") from exc
    bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
    if bgr is None:
        raise KittiFormatError(f"{path}: not a decodable image")
    if bgr.shape[:2] != (height, width):
        bgr = cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


# ---------------------------------------------------------------------------------------
# sequences


def _check_frames(path: Path, what: str, count: int, frames: int, times: Path) -> None:
    if count != frames:
        raise KittiFormatError(f"{path}: {count} {what} but {frames} frames in {times}")


def load_sequence(
    root: Path | str,
    name: str,
    require_images: bool = True,
    require_imu: bool = True,
) -> KittiSequence:
    """Load and validate one sequence. GNSS is loaded when ROOT/gnss/XX.txt exists."""
    root = Path(root)
    t_path = times_path(root, name)
    times = read_times(t_path)
    frames = times.shape[0]

    p_path = poses_path(root, name)
    poses = read_poses(p_path)
    _check_frames(p_path, "poses", poses.shape[0], frames, t_path)

    i_path = imu_path(root, name)
    imu = None
    if require_imu and not i_path.is_file():
        raise KittiFormatError(f"{i_path}: missing IMU file (pass require_imu=False to load without IMU)")
    if i_path.is_file():
        imu = read_imu(i_path)
        expected = (frames - 1) * IMU_PER_FRAME + 1
        if imu.shape[0] != expected:
            raise KittiFormatError(
                f"{i_path}: {imu.shape[0]} IMU rows, expected (frames-1)*10+1 = {expected} "
                f"for {frames} frames"
            )

    g_path = gnss_path(root, name)
    gnss = status = sigma = None
    if g_path.is_file():
        gnss, status, sigma = read_gnss_file(g_path)
        _check_frames(g_path, "GNSS fixes", gnss.shape[0], frames, t_path)

    images = _image_paths(root, name, frames, require_images)
    cam_imu = load_cam_imu_calibration(sequence_dir(root, name))
    return KittiSequence(name, root, times, poses, imu, gnss, images, cam_imu, gnss_status=status, gnss_sigma=sigma)


def load_sequences(root: Path | str, names: list[str] | None = None, **kwargs) -> list[KittiSequence]:
    """Load several sequences (all under ROOT/sequences when names is None)."""
    names = list_sequences(root) if names is None else names
    return [load_sequence(root, n, **kwargs) for n in names]


def gnss_enu(seq: KittiSequence) -> np.ndarray | None:
    """(F, 3) GNSS fixes in metres east, north, up; NaN rows at outages.

    The Mercator origin (and its scale cos(lat0)) is the first valid fix of the sequence.
    None when the sequence has no GNSS file; all NaN when every fix is an outage.
    """
    if seq.gnss_lla is None:
        return None
    enu = np.full(seq.gnss_lla.shape, math.nan)
    valid = np.isfinite(seq.gnss_lla).all(axis=1)
    if valid.any():
        enu[valid] = geometry.gnss_to_enu(seq.gnss_lla[valid])
    return enu
