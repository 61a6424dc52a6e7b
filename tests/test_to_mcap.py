"""dap.data.to_mcap: KITTI-layout sequence -> MCAP (ROS 2 CDR), read back with mcap's reader."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from conftest import make_kitti_sequence
from dap.data import kitti
from dap.data import to_mcap
from dap.data.to_mcap import BASE_EPOCH_NS, TOPIC_GNSS, TOPIC_IMAGE_COMPRESSED, TOPIC_IMAGE_RAW, TOPIC_IMU

FRAMES, HEIGHT, WIDTH = 9, 12, 20
OUTAGES = (3, 4)


def _read(path: Path) -> dict[str, list]:
    """topic -> [(log_time, publish_time, schema name, decoded message)] in file order."""
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, message.publish_time, schema.name, decoded))
    return out


def _all_log_times(path: Path) -> list[int]:
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        return [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


@pytest.fixture
def seq_root(tmp_path: Path) -> Path:
    return make_kitti_sequence(tmp_path, "00", FRAMES, HEIGHT, WIDTH, True, 3, gnss_outages=OUTAGES)


def _convert(root: Path, tmp_path: Path, **kwargs) -> tuple[Path, dict]:
    out = tmp_path / f"out_{len(list(tmp_path.glob('*.mcap')))}.mcap"
    info = to_mcap.convert_sequence(root, "00", out, **kwargs)
    return out, info


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_counts_types_and_log_time_order(seq_root: Path, tmp_path: Path, compression: str) -> None:
    out, info = _convert(seq_root, tmp_path, compression=compression, image_format="png")
    topics = _read(out)
    imu_rows = (FRAMES - 1) * 10 + 1
    assert {t: len(v) for t, v in topics.items()} == {TOPIC_IMAGE_COMPRESSED: FRAMES, TOPIC_IMU: imu_rows, TOPIC_GNSS: FRAMES}
    assert info["counts"] == {TOPIC_IMAGE_COMPRESSED: FRAMES, TOPIC_IMU: imu_rows, TOPIC_GNSS: FRAMES}
    assert {v[0][2] for v in topics.values()} == {
        "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Imu", "sensor_msgs/msg/NavSatFix"}
    times = _all_log_times(out)
    assert times == sorted(times), "messages must be written in log-time order"
    for entries in topics.values():
        for log_time, publish_time, _, msg in entries:
            assert log_time == publish_time == _stamp_ns(msg)


def test_stamps_and_imu_values(seq_root: Path, tmp_path: Path) -> None:
    seq = kitti.load_sequence(seq_root, "00")
    out, _ = _convert(seq_root, tmp_path)
    topics = _read(out)
    frame_ns = BASE_EPOCH_NS + np.rint(seq.times * 1e9).astype(np.int64)
    assert [e[0] for e in topics[TOPIC_IMAGE_COMPRESSED]] == frame_ns.tolist()
    assert [e[0] for e in topics[TOPIC_GNSS]] == frame_ns.tolist()
    imu = topics[TOPIC_IMU]
    stamps = np.array([e[0] for e in imu], dtype=np.int64)
    # sample 10k + r at t_k + r (t_(k+1) - t_k) / 10: shared end points with the frames
    assert stamps[::10].tolist() == frame_ns.tolist()
    for n in (1, 7, 13, 39, len(stamps) - 2):
        k, r = divmod(n, 10)
        expected = seq.times[k] + r * (seq.times[k + 1] - seq.times[k]) / 10
        assert abs(int(stamps[n]) - BASE_EPOCH_NS - expected * 1e9) <= 0.5
    assert np.all(np.diff(stamps) > 0)
    for n, (_, _, _, msg) in enumerate(imu):
        got = [msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z,
               msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z]
        assert got == seq.imu[n].tolist()  # exact: float64 all the way
        assert msg.orientation_covariance[0] == -1.0
        assert msg.header.frame_id == "imu"


def test_imu_delay_shifts_imu_stamps_only(seq_root: Path, tmp_path: Path) -> None:
    base, _ = _convert(seq_root, tmp_path)
    delayed, _ = _convert(seq_root, tmp_path, imu_delay=0.037)
    early, _ = _convert(seq_root, tmp_path, imu_delay=-0.02)
    a, b, c = _read(base), _read(delayed), _read(early)
    ta = np.array([e[0] for e in a[TOPIC_IMU]])
    assert (np.array([e[0] for e in b[TOPIC_IMU]]) - ta).tolist() == [37_000_000] * len(ta)
    assert (np.array([e[0] for e in c[TOPIC_IMU]]) - ta).tolist() == [-20_000_000] * len(ta)
    for topic in (TOPIC_IMAGE_COMPRESSED, TOPIC_GNSS):
        assert [e[0] for e in b[topic]] == [e[0] for e in a[topic]]
    times = _all_log_times(delayed)
    assert times == sorted(times)


def test_png_bytes_round_trip(seq_root: Path, tmp_path: Path) -> None:
    seq = kitti.load_sequence(seq_root, "00")
    out, _ = _convert(seq_root, tmp_path, image_format="png")
    images = _read(out)[TOPIC_IMAGE_COMPRESSED]
    for (_, _, _, msg), path in zip(images, seq.image_paths):
        assert msg.format == "png"
        assert bytes(msg.data) == path.read_bytes()
        assert msg.header.frame_id == "camera"


def test_raw_rgb8_round_trip(seq_root: Path, tmp_path: Path) -> None:
    seq = kitti.load_sequence(seq_root, "00")
    out, info = _convert(seq_root, tmp_path, image_format="raw", compression="lz4")
    assert info["image_topic"] == TOPIC_IMAGE_RAW
    images = _read(out)[TOPIC_IMAGE_RAW]
    assert len(images) == FRAMES
    for (_, _, schema, msg), path in zip(images, seq.image_paths):
        assert schema == "sensor_msgs/msg/Image"
        assert (msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step) == (HEIGHT, WIDTH, "rgb8", 0, 3 * WIDTH)
        rgb = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(HEIGHT, WIDTH, 3)
        np.testing.assert_array_equal(rgb, kitti.load_image(path, HEIGHT, WIDTH))


def test_jpeg_decodes_close_to_source(seq_root: Path, tmp_path: Path) -> None:
    seq = kitti.load_sequence(seq_root, "00")
    out, _ = _convert(seq_root, tmp_path, image_format="jpeg", jpeg_quality=100)
    images = _read(out)[TOPIC_IMAGE_COMPRESSED]
    for (_, _, _, msg), path in zip(images, seq.image_paths):
        assert msg.format == "jpeg"
        bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), dtype=np.uint8), cv2.IMREAD_COLOR)
        assert bgr.shape == (HEIGHT, WIDTH, 3)
        # random noise images lose detail in JPEG's chroma subsampling; only check it is the picture
        src = cv2.imread(str(path), cv2.IMREAD_COLOR).astype(np.float64)
        assert np.corrcoef(src.ravel(), bgr.astype(np.float64).ravel())[0, 1] > 0.5


def test_gnss_fixes_and_outages(seq_root: Path, tmp_path: Path) -> None:
    seq = kitti.load_sequence(seq_root, "00")
    out, _ = _convert(seq_root, tmp_path)
    fixes = _read(out)[TOPIC_GNSS]
    assert len(fixes) == FRAMES
    for k, (_, _, _, msg) in enumerate(fixes):
        if k in OUTAGES:
            assert msg.status.status == to_mcap.STATUS_NO_FIX
            assert math.isnan(msg.latitude) and math.isnan(msg.longitude) and math.isnan(msg.altitude)
        else:
            assert msg.status.status == to_mcap.STATUS_FIX
            assert msg.status.service == to_mcap.SERVICE_GPS
            assert [msg.latitude, msg.longitude, msg.altitude] == seq.gnss_lla[k].tolist()
        # a 3-column gnss file states no accuracy
        assert msg.position_covariance_type == to_mcap.COVARIANCE_TYPE_UNKNOWN == 0
        assert list(msg.position_covariance) == [0.0] * 9


def _write_stated_gnss(root: Path) -> tuple[list[int], dict[int, tuple[float, float]]]:
    """Rewrite gnss/00.txt in the 6-column form: frames 3, 4 outages, 6 without a report,
    the others fixes with their own stated accuracy. Returns (status per frame, sigma of the fixes)."""
    path = kitti.gnss_path(root, "00")
    old = path.read_text().splitlines()
    status, sigma, lines = [], {}, []
    for k, line in enumerate(old):
        if k in OUTAGES:
            status.append(0)
            lines.append("nan nan nan 0 nan nan")
        elif k == 6:
            status.append(2)
            lines.append("nan nan nan 2 nan nan")
        else:
            status.append(1)
            sigma[k] = (0.25 + 0.5 * k, 1.5 + k)
            lines.append(f"{line} 1 {sigma[k][0]} {sigma[k][1]}")
    path.write_text("\n".join(lines) + "\n")
    return status, sigma


def test_gnss_status_and_stated_covariance(seq_root: Path, tmp_path: Path) -> None:
    status, sigma = _write_stated_gnss(seq_root)
    seq = kitti.load_sequence(seq_root, "00")
    out, info = _convert(seq_root, tmp_path)
    fixes = _read(out)[TOPIC_GNSS]
    reported = [k for k in range(FRAMES) if status[k] != 2]
    assert info["counts"][TOPIC_GNSS] == len(fixes) == FRAMES - 1
    frame_ns = BASE_EPOCH_NS + to_mcap.seconds_to_ns(seq.times)
    assert [_stamp_ns(m) for *_, m in fixes] == [int(frame_ns[k]) for k in reported], "no message at frame 6"
    for k, (_, _, _, msg) in zip(reported, fixes):
        if status[k] == 0:
            assert msg.status.status == to_mcap.STATUS_NO_FIX == -1
            assert math.isnan(msg.latitude) and math.isnan(msg.longitude) and math.isnan(msg.altitude)
            assert msg.position_covariance_type == 0 and list(msg.position_covariance) == [0.0] * 9
        else:
            assert msg.status.status == to_mcap.STATUS_FIX == 0
            assert [msg.latitude, msg.longitude, msg.altitude] == seq.gnss_lla[k].tolist()
            assert msg.position_covariance_type == to_mcap.COVARIANCE_TYPE_DIAGONAL_KNOWN == 2
            sh, sv = sigma[k]
            np.testing.assert_allclose(np.reshape(msg.position_covariance, (3, 3)), np.diag([sh * sh, sh * sh, sv * sv]), rtol=1e-15)


def test_generated_urban_sequence_round_trip(tmp_path: Path) -> None:
    """generate --gnss-profile urban --gnss-rate 5 -> to_mcap: status and covariance per frame."""
    from dap.data import generate

    root = tmp_path / "urban"
    generate.main(["--out", str(root), "--frames", "700", "--sequences", "00", "--height", "12", "--width", "20",
                   "--supersample", "1", "--gnss-profile", "urban", "--gnss-rate", "5", "--seed", "2", "--quiet"])
    seq = kitti.load_sequence(root, "00")
    assert (seq.gnss_status == kitti.GNSS_OUTAGE).any() and (seq.gnss_status == kitti.GNSS_FIX).any()
    out, _ = _convert(root, tmp_path, image_format="raw")
    fixes = _read(out)[TOPIC_GNSS]
    reported = np.flatnonzero(seq.gnss_status != kitti.GNSS_NO_REPORT)
    assert len(fixes) == len(reported) == 350
    for k, (_, _, _, msg) in zip(reported, fixes):
        if seq.gnss_valid[k]:
            assert msg.status.status == 0 and msg.position_covariance_type == 2
            sh, sv = seq.gnss_sigma[k]
            assert list(msg.position_covariance) == [sh * sh, 0, 0, 0, sh * sh, 0, 0, 0, sv * sv]
        else:
            assert msg.status.status == -1 and msg.position_covariance_type == 0 and math.isnan(msg.latitude)


def test_without_gnss_and_max_frames(tmp_path: Path) -> None:
    root = make_kitti_sequence(tmp_path, "00", FRAMES, HEIGHT, WIDTH, False, 1)
    out, info = _convert(root, tmp_path, max_frames=4, image_format="raw")
    topics = _read(out)
    assert set(topics) == {TOPIC_IMAGE_RAW, TOPIC_IMU}
    assert len(topics[TOPIC_IMAGE_RAW]) == 4 and len(topics[TOPIC_IMU]) == 31
    assert info["frames"] == 4


def test_cli(seq_root: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli.mcap"
    rc = to_mcap.main(["--sequence", str(seq_root), "00", "--out", str(out), "--imu-delay", "0.01",
                       "--compression", "lz4", "--image-format", "raw", "--max-frames", "3"])
    assert rc == 0 and out.is_file()
    assert "3 frames" in capsys.readouterr().out
    assert len(_read(out)[TOPIC_IMU]) == 21
    rc = to_mcap.main(["--sequence", str(seq_root), "nope", "--out", str(tmp_path / "x.mcap")])
    assert rc == 1  # an error of the input (dap.cli.EXIT_ERROR)
    assert "times" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()
