"""KITTI-layout sequence -> MCAP with ROS 2 messages: `python -m dap.data.to_mcap`.

Writes one sequence (loaded and validated by `dap.data.kitti.load_sequence`) as a ROS 2
recording that the Rust runtime (`dap_runtime::input`) and ordinary ROS tools read:

    /camera/image_raw             sensor_msgs/msg/Image, rgb8           (--image-format raw)
    /camera/image_raw/compressed  sensor_msgs/msg/CompressedImage, png  (--image-format png,
                                  the PNG file's own bytes) or jpeg (--image-format jpeg)
    /imu/data                     sensor_msgs/msg/Imu, 100 Hz
    /gnss/fix                     sensor_msgs/msg/NavSatFix, one per frame that has a
                                  report (when the sequence has gnss/XX.txt)

Stamps (docs/STREAMS.md): every stamp is BASE_EPOCH_NS + round(t * 1e9) with t in seconds
of the sequence clock (times.txt), so recordings look like real ROS time
(2020-09-13T12:26:40Z + t). Frame k (image and GNSS fix) is at t_k; IMU sample 10k + r
(r = 0..9) is at t_k + r (t_(k+1) - t_k) / 10, the last sample (10 (F-1)) at t_(F-1); with
--imu-delay d every IMU stamp is shifted by round(d * 1e9) ns (d > 0: the IMU stream is
stamped late, docs/DESIGN.md section 2). The MCAP log time and publish time equal the header
stamp. Messages are written in log-time order; at equal stamps IMU first, then GNSS, then
the image (the order `dap_runtime::input::kitti_dir` yields too).

IMU: linear_acceleration = (ax, ay, az), angular_velocity = (wx, wy, wz) of
imu_data_interp; orientation unknown (orientation_covariance[0] = -1, orientation 0 0 0 1);
covariances 0 (unknown). GNSS outages (`nan nan nan` lines, status 0 in a 6-column file)
are written, not skipped: status STATUS_NO_FIX (-1) with NaN latitude, longitude and
altitude and covariance type UNKNOWN, so a reader knows which frames had no fix. Valid
fixes have STATUS_FIX (0) and SERVICE_GPS; with a stated accuracy (6-column gnss file)
position_covariance = diag(sigma_h^2, sigma_h^2, sigma_v^2) (ENU, m^2) and
COVARIANCE_TYPE_DIAGONAL_KNOWN (2), without one (3-column file) zeros and
COVARIANCE_TYPE_UNKNOWN (0). Frames with status 2 (no report: the receiver is slower than
the camera) get no message, as a real receiver publishes at its own rate.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from dap.cli import add_debug_flag, command
from dap.data import kitti

BASE_EPOCH_NS = 1_600_000_000 * 1_000_000_000  # 2020-09-13T12:26:40Z
IMU_PER_FRAME = kitti.IMU_PER_FRAME

TOPIC_IMAGE_RAW = "/camera/image_raw"
TOPIC_IMAGE_COMPRESSED = "/camera/image_raw/compressed"
TOPIC_IMU = "/imu/data"
TOPIC_GNSS = "/gnss/fix"
FRAME_CAMERA, FRAME_IMU, FRAME_GNSS = "camera", "imu", "gnss"

# Order of messages that share a stamp.
_RANK_IMU, _RANK_GNSS, _RANK_IMAGE = 0, 1, 2

# ROS 2 message definitions (the text rosbag2 stores: the type, then each dependency after a
# separator line and "MSG: pkg/Type").
_SEP = "=" * 80 + "\n"
_HEADER_DEF = (
    "MSG: std_msgs/Header\n"
    "builtin_interfaces/Time stamp\n"
    "string frame_id\n"
    + _SEP
    + "MSG: builtin_interfaces/Time\n"
    "int32 sec\n"
    "uint32 nanosec\n"
)
IMAGE_DEF = (
    "std_msgs/Header header\n"
    "uint32 height\n"
    "uint32 width\n"
    "string encoding\n"
    "uint8 is_bigendian\n"
    "uint32 step\n"
    "uint8[] data\n"
    + _SEP
    + _HEADER_DEF
)
COMPRESSED_IMAGE_DEF = "std_msgs/Header header\nstring format\nuint8[] data\n" + _SEP + _HEADER_DEF
IMU_DEF = (
    "std_msgs/Header header\n"
    "geometry_msgs/Quaternion orientation\n"
    "float64[9] orientation_covariance\n"
    "geometry_msgs/Vector3 angular_velocity\n"
    "float64[9] angular_velocity_covariance\n"
    "geometry_msgs/Vector3 linear_acceleration\n"
    "float64[9] linear_acceleration_covariance\n"
    + _SEP
    + _HEADER_DEF
    + _SEP
    + "MSG: geometry_msgs/Quaternion\n"
    "float64 x 0\n"
    "float64 y 0\n"
    "float64 z 0\n"
    "float64 w 1\n"
    + _SEP
    + "MSG: geometry_msgs/Vector3\n"
    "float64 x\n"
    "float64 y\n"
    "float64 z\n"
)
NAVSATFIX_DEF = (
    "uint8 COVARIANCE_TYPE_UNKNOWN=0\n"
    "uint8 COVARIANCE_TYPE_APPROXIMATED=1\n"
    "uint8 COVARIANCE_TYPE_DIAGONAL_KNOWN=2\n"
    "uint8 COVARIANCE_TYPE_KNOWN=3\n"
    "std_msgs/Header header\n"
    "sensor_msgs/NavSatStatus status\n"
    "float64 latitude\n"
    "float64 longitude\n"
    "float64 altitude\n"
    "float64[9] position_covariance\n"
    "uint8 position_covariance_type\n"
    + _SEP
    + _HEADER_DEF
    + _SEP
    + "MSG: sensor_msgs/NavSatStatus\n"
    "int8 STATUS_UNKNOWN=-2\n"
    "int8 STATUS_NO_FIX=-1\n"
    "int8 STATUS_FIX=0\n"
    "int8 STATUS_SBAS_FIX=1\n"
    "int8 STATUS_GBAS_FIX=2\n"
    "int8 status\n"
    "uint16 SERVICE_GPS=1\n"
    "uint16 SERVICE_GLONASS=2\n"
    "uint16 SERVICE_COMPASS=4\n"
    "uint16 SERVICE_GALILEO=8\n"
    "uint16 service\n"
)

STATUS_NO_FIX, STATUS_FIX, SERVICE_GPS = -1, 0, 1
COVARIANCE_TYPE_UNKNOWN, COVARIANCE_TYPE_DIAGONAL_KNOWN = 0, 2
IMAGE_FORMATS = ("raw", "png", "jpeg")
COMPRESSIONS = ("zstd", "lz4", "none")


def seconds_to_ns(t: np.ndarray | float) -> np.ndarray:
    """Seconds -> int64 nanoseconds, rounded half to even (np.rint), as the Rust reader does."""
    return np.rint(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def imu_times(times: np.ndarray, num_imu: int) -> np.ndarray:
    """Seconds of IMU samples 0..num_imu-1: sample 10k + r at t_k + r (t_(k+1) - t_k) / 10.

    Evaluated exactly as written (t_k + ((r * dt) / 10) in float64) so that the Rust
    KITTI-folder reader computes bit-identical stamps.
    """
    n = np.arange(num_imu)
    k = np.minimum(n // IMU_PER_FRAME, len(times) - 1)
    r = n - k * IMU_PER_FRAME
    k1 = np.minimum(k + 1, len(times) - 1)
    return times[k] + (r * (times[k1] - times[k])) / IMU_PER_FRAME


def _stamp(ns: int) -> dict:
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise ValueError(f"stamp {ns} ns does not fit ROS 2 time (int32 seconds)")
    return {"sec": sec, "nanosec": nanosec}


def _header(ns: int, frame_id: str) -> dict:
    return {"stamp": _stamp(ns), "frame_id": frame_id}


def _image_message(path: Path, image_format: str, jpeg_quality: int, ns: int) -> tuple[str, dict]:
    raw = np.fromfile(path, dtype=np.uint8)
    if image_format == "png":
        # the file's own bytes: the runtime decodes exactly what the trainer decodes
        return "png", {"header": _header(ns, FRAME_CAMERA), "format": "png", "data": raw.tobytes()}
    bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
    if bgr is None:
        raise kitti.KittiFormatError(f"{path}: not a decodable image")
    if image_format == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise RuntimeError(f"{path}: JPEG encoding failed")
        return "jpeg", {"header": _header(ns, FRAME_CAMERA), "format": "jpeg", "data": buf.tobytes()}
    rgb = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    h, w = rgb.shape[:2]
    return "raw", {
        "header": _header(ns, FRAME_CAMERA),
        "height": h,
        "width": w,
        "encoding": "rgb8",
        "is_bigendian": 0,
        "step": 3 * w,
        "data": rgb.tobytes(),
    }


def _imu_message(ns: int, row: np.ndarray) -> dict:
    zeros = [0.0] * 9
    return {
        "header": _header(ns, FRAME_IMU),
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "orientation_covariance": [-1.0] + [0.0] * 8,
        "angular_velocity": {"x": float(row[3]), "y": float(row[4]), "z": float(row[5])},
        "angular_velocity_covariance": zeros,
        "linear_acceleration": {"x": float(row[0]), "y": float(row[1]), "z": float(row[2])},
        "linear_acceleration_covariance": zeros,
    }


def _gnss_message(ns: int, lla: np.ndarray, sigma: np.ndarray | None = None) -> dict:
    """NavSatFix of one frame; `sigma` = (horizontal per axis, vertical) stated 1-sigma (m),
    NaN or None when not stated."""
    outage = not np.isfinite(lla).all()
    stated = not outage and sigma is not None and bool(np.isfinite(sigma).all())
    covariance = [0.0] * 9
    if stated:
        sh, sv = float(sigma[0]), float(sigma[1])
        covariance[0], covariance[4], covariance[8] = sh * sh, sh * sh, sv * sv
    return {
        "header": _header(ns, FRAME_GNSS),
        "status": {"status": STATUS_NO_FIX if outage else STATUS_FIX, "service": SERVICE_GPS},
        "latitude": math.nan if outage else float(lla[0]),
        "longitude": math.nan if outage else float(lla[1]),
        "altitude": math.nan if outage else float(lla[2]),
        "position_covariance": covariance,
        "position_covariance_type": COVARIANCE_TYPE_DIAGONAL_KNOWN if stated else COVARIANCE_TYPE_UNKNOWN,
    }


def convert_sequence(
    root: Path | str,
    name: str,
    out: Path | str,
    *,
    imu_delay: float = 0.0,
    compression: str = "zstd",
    image_format: str = "png",
    max_frames: int | None = None,
    jpeg_quality: int = 95,
    chunk_size: int = 1024 * 1024,
) -> dict:
    """Write sequence `name` of data root `root` to the MCAP file `out`; return a summary dict
    (frames, message counts per topic, first and last stamps in ns, topics)."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image format {image_format!r}: expected one of {IMAGE_FORMATS}")
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression {compression!r}: expected one of {COMPRESSIONS}")
    if not math.isfinite(imu_delay):
        raise ValueError(f"IMU delay must be finite, got {imu_delay}")
    seq = kitti.load_sequence(root, name, require_images=True, require_imu=True)
    frames = seq.num_frames
    if max_frames is not None:
        if max_frames < 2:
            raise ValueError(f"--max-frames must be at least 2, got {max_frames}")
        frames = min(frames, max_frames)
    times = seq.times[:frames]
    num_imu = (frames - 1) * IMU_PER_FRAME + 1
    imu = seq.imu[:num_imu]
    gnss = None if seq.gnss_lla is None else seq.gnss_lla[:frames]
    gnss_sigma = None if seq.gnss_sigma is None else seq.gnss_sigma[:frames]
    # frames with a GNSS message: all but those without a report (a receiver slower than the camera)
    gnss_frames = [] if gnss is None else [k for k in range(frames) if seq.gnss_status[k] != kitti.GNSS_NO_REPORT]

    frame_ns = BASE_EPOCH_NS + seconds_to_ns(times)
    imu_ns = BASE_EPOCH_NS + seconds_to_ns(imu_times(times, num_imu)) + int(seconds_to_ns(imu_delay))

    # (stamp, rank, index): a total order; sorted() keeps it deterministic
    order = [(int(t), _RANK_IMU, i) for i, t in enumerate(imu_ns)]
    order += [(int(t), _RANK_IMAGE, k) for k, t in enumerate(frame_ns)]
    order += [(int(frame_ns[k]), _RANK_GNSS, k) for k in gnss_frames]
    order.sort()

    compression_type = {
        "zstd": CompressionType.ZSTD,
        "lz4": CompressionType.LZ4,
        "none": CompressionType.NONE,
    }[compression]
    image_topic = TOPIC_IMAGE_RAW if image_format == "raw" else TOPIC_IMAGE_COMPRESSED
    counts = {image_topic: 0, TOPIC_IMU: 0}
    if gnss is not None:
        counts[TOPIC_GNSS] = 0
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    with open(tmp, "wb") as fh:
        writer = Writer(fh, chunk_size=chunk_size, compression=compression_type)
        if image_format == "raw":
            image_schema = writer.register_msgdef("sensor_msgs/msg/Image", IMAGE_DEF)
        else:
            image_schema = writer.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE_DEF)
        imu_schema = writer.register_msgdef("sensor_msgs/msg/Imu", IMU_DEF)
        gnss_schema = writer.register_msgdef("sensor_msgs/msg/NavSatFix", NAVSATFIX_DEF) if gnss is not None else None
        for stamp, rank, index in order:
            if rank == _RANK_IMU:
                topic, schema, msg = TOPIC_IMU, imu_schema, _imu_message(stamp, imu[index])
            elif rank == _RANK_GNSS:
                topic, schema, msg = TOPIC_GNSS, gnss_schema, _gnss_message(stamp, gnss[index], gnss_sigma[index])
            else:
                _, msg = _image_message(seq.image_paths[index], image_format, jpeg_quality, stamp)
                topic, schema = image_topic, image_schema
            writer.write_message(topic, schema, msg, log_time=stamp, publish_time=stamp, sequence=counts[topic])
            counts[topic] += 1
        writer.finish()
    tmp.replace(out)
    return {
        "frames": frames,
        "imu_samples": num_imu,
        "counts": counts,
        "first_ns": order[0][0],
        "last_ns": order[-1][0],
        "image_topic": image_topic,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m dap.data.to_mcap",
        description="Convert a KITTI-layout sequence to an MCAP file with ROS 2 messages.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--sequence", nargs=2, metavar=("ROOT", "NAME"), required=True,
                   help="data root (holding sequences/, imus/, gnss/, poses/) and sequence name")
    p.add_argument("--out", required=True, type=Path, help="output .mcap file")
    p.add_argument("--imu-delay", type=float, default=0.0,
                   help="seconds added to every IMU stamp (positive: IMU stamped late)")
    p.add_argument("--compression", choices=COMPRESSIONS, default="zstd", help="chunk compression")
    p.add_argument("--image-format", choices=IMAGE_FORMATS, default="png",
                   help="raw: sensor_msgs/Image rgb8; png: the PNG files as CompressedImage; "
                        "jpeg: re-encoded CompressedImage")
    p.add_argument("--jpeg-quality", type=int, default=95, help="JPEG quality for --image-format jpeg")
    p.add_argument("--max-frames", type=int, default=None, help="convert only the first N frames")
    p.add_argument("--chunk-size", type=int, default=1024 * 1024, help="MCAP chunk size in bytes")
    return add_debug_flag(p)


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    root, name = args.sequence
    # a malformed sequence (KittiFormatError) or a refused value (ValueError): one line (dap.cli)
    info = convert_sequence(root, name, args.out, imu_delay=args.imu_delay, compression=args.compression,
                            image_format=args.image_format, max_frames=args.max_frames,
                            jpeg_quality=args.jpeg_quality, chunk_size=args.chunk_size)
    counts = ", ".join(f"{t}: {n}" for t, n in info["counts"].items())
    print(f"wrote {args.out}: {info['frames']} frames ({counts})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
