"""`python -m dap.data.import_kitti` on fabricated KITTI downloads in the exact KITTI formats.

`write_downloads` writes what a user unpacks from KITTI for one odometry sequence: the
odometry colour images, times.txt and poses, and the raw drive's calibration (three
calib_*.txt), unsynced OXTS (~100 Hz, jittered clock, wall-clock stamps with nanoseconds,
30 fields per packet) and the synced camera stamps. The motion is analytic, so the
importer's IMU, GNSS and calibration can be checked against the truth. Tests that use the
real KITTI files in ../shared/kitti skip, saying so, when they are absent.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.io import loadmat

from conftest import GNSS_ORIGIN, SHARED_KITTI, _body_rates, _trajectory
from dap import geometry
from dap.data import import_kitti as ik
from dap.data import kitti
from dap.data.import_kitti import KittiImportError, MissingInputError, import_sequence
from dap.data.to_mcap import imu_times

REPO = Path(__file__).resolve().parents[1]
# the runtime binary: $DAP_POSE_BIN, this checkout's release build, or the main checkout's
DAP_POSE = next((p for p in (Path(os.environ.get("DAP_POSE_BIN", "/nonexistent")),
                             REPO / "target" / "release" / "dap-pose",
                             Path("/work/main/target/release/dap-pose")) if p.is_file()),
                REPO / "target" / "release" / "dap-pose")
GRAVITY = 9.81
START = dt.datetime(2011, 9, 30, 12, 37, 43)  # wall clock of the first OXTS packet

# Calibration in KITTI's files: IMU -> velodyne -> camera 0 -> rectified camera 0.
R_VELO_IMU = geometry.euler_to_matrix(np.array([0.004, -0.002, 0.001]))
T_VELO_IMU = np.array([-0.81, 0.32, -0.80])
R_CAM_VELO = geometry.euler_to_matrix(np.array([-0.003, 0.002, 0.006])) @ geometry.R_CAM_IMU
T_CAM_VELO = np.array([-0.007, -0.075, -0.33])
R_RECT = geometry.euler_to_matrix(np.array([0.004, -0.009, 0.008]))
T_CAM_IMU = geometry.make_pose(R_RECT, np.zeros(3)) @ geometry.make_pose(R_CAM_VELO, T_CAM_VELO) \
    @ geometry.make_pose(R_VELO_IMU, T_VELO_IMU)


def stamp_text(ns: int) -> str:
    """KITTI's wall-clock stamp with nanoseconds."""
    sec, frac = divmod(int(ns), 1_000_000_000)
    return (START + dt.timedelta(seconds=sec)).strftime("%Y-%m-%d %H:%M:%S") + f".{frac:09d}"


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.ravel(values))


@dataclass
class Downloads:
    odometry: Path
    raw: Path
    seq: str
    drive: str
    camera_ns: np.ndarray  # every synced camera frame of the drive, ns from START
    oxts_ns: np.ndarray  # every packet written, ns from START
    oxts: np.ndarray  # (P, 30) the packets' values
    raw_range: ik.RawRange


def oxts_values(t: np.ndarray, seed: int, linear: bool) -> np.ndarray:
    """(T, 30) OXTS packets at seconds t. linear: every field a + b t (a distinct per field),
    so linear interpolation is exact; else the analytic drive of conftest._trajectory."""
    out = np.empty((len(t), 30))
    if linear:
        for i in range(30):
            out[:, i] = (i + 1) * 0.5 + (0.01 * (i + 1)) * t
        out[:, 0] = GNSS_ORIGIN[0] + 1e-5 * t
        out[:, 1] = GNSS_ORIGIN[1] + 2e-5 * t
        return out
    pos, acc, rot = _trajectory(t, seed)
    scale = geometry.mercator_scale(GNSS_ORIGIN[0])
    mx0, my0 = geometry.latlon_to_mercator(np.array(GNSS_ORIGIN[0]), np.array(GNSS_ORIGIN[1]), scale)
    lat, lon = geometry.mercator_to_latlon(mx0 + pos[:, 0], my0 + pos[:, 1], scale)
    euler = geometry.matrix_to_euler(rot)  # roll pitch yaw: OXTS's angles (yaw 0 = east)
    accel = np.einsum("tji,tj->ti", rot, acc + np.array([0.0, 0.0, GRAVITY]))
    rates = _body_rates(t, seed)
    out[:, 0:3] = np.stack([lat, lon, GNSS_ORIGIN[2] + pos[:, 2]], -1)
    out[:, 3:6] = euler
    out[:, 6:11] = 1.0  # velocities: not used
    out[:, 11:14] = accel
    out[:, 14:17] = accel + 0.5  # af al au: a different frame; must not be picked
    out[:, 17:20] = rates
    out[:, 20:23] = rates + 0.1  # wf wl wu
    out[:, 23:25] = 0.05
    out[:, 25:30] = [4, 10, 5, 5, 6]
    return out


def write_downloads(
    tmp: Path,
    *,
    seq: str = "04",
    drive: str = "2011_09_30_drive_0016",
    raw_frames: int = 30,
    start: int = 0,
    end: int | None = None,
    image_size: tuple[int, int] | None = (24, 40),
    linear: bool = False,
    drop: tuple[int, ...] = (),
    duplicate: tuple[int, ...] = (),
    seed: int = 0,
    raw_images: tuple[int, int] | None = None,
) -> Downloads:
    """One odometry sequence = frames start..end of a fabricated synced raw drive."""
    end = raw_frames - 1 if end is None else end
    rng = np.random.default_rng(seed)
    odo, raw = tmp / "odometry" / "dataset", tmp / "raw"
    date_dir = raw / drive[:10]
    # camera: ~9.65 Hz like KITTI's (0.1036 s), jittered, from 0.42 s after the first packet
    cam_s = 0.42 + np.arange(raw_frames) * 0.1036 + rng.uniform(-0.003, 0.003, raw_frames)
    cam_ns = np.rint(cam_s * 1e9).astype(np.int64)
    # OXTS: 100 Hz with jitter, until 0.4 s after the last frame
    n_oxts = int((cam_s[-1] + 0.4) / 0.01)
    ox_ns = np.rint((np.arange(n_oxts) * 0.01 + rng.uniform(-0.001, 0.001, n_oxts)) * 1e9).astype(np.int64)
    ox_ns[0] = 0
    for i in duplicate:
        ox_ns[i] = ox_ns[i - 1]
    values = oxts_values(ox_ns / 1e9, seed, linear)
    keep = np.setdiff1d(np.arange(n_oxts), drop)

    oxts_dir = date_dir / f"{drive}_extract" / "oxts"
    (oxts_dir / "data").mkdir(parents=True)
    (oxts_dir / "timestamps.txt").write_text("".join(stamp_text(ox_ns[i]) + "\n" for i in keep))
    for j, i in enumerate(keep):
        v = values[i]
        text = " ".join(f"{x:.14g}" for x in v[:25]) + " " + " ".join(str(int(x)) for x in v[25:])
        (oxts_dir / "data" / f"{j:010d}.txt").write_text(text + "\n")
    (oxts_dir / "dataformat.txt").write_text("".join(f"{f}: ...\n" for f in ik.OXTS_FIELDS))
    cam_dir = date_dir / f"{drive}_sync" / "image_02"
    cam_dir.mkdir(parents=True)
    (cam_dir / "timestamps.txt").write_text("".join(stamp_text(t) + "\n" for t in cam_ns))
    if raw_images is not None:  # the synced drive's rectified colour images
        (cam_dir / "data").mkdir()
        for i in range(raw_frames):
            cv2.imwrite(str(cam_dir / "data" / f"{i:010d}.png"), rng.integers(0, 256, (*raw_images, 3), dtype=np.uint8))
    (date_dir / "calib_imu_to_velo.txt").write_text(
        f"calib_time: 25-May-2012 16:47:16\nR: {_fmt(R_VELO_IMU)}\nT: {_fmt(T_VELO_IMU)}\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {_fmt(R_CAM_VELO)}\nT: {_fmt(T_CAM_VELO)}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n")
    (date_dir / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 14:00:15\ncorner_dist: 9.950000e-02\n"
        f"S_00: 1.392000e+03 5.120000e+02\nR_00: {_fmt(np.eye(3))}\nR_rect_00: {_fmt(R_RECT)}\n"
        f"P_rect_00: {_fmt(np.eye(3, 4))}\n")

    # odometry: frames start..end; poses of rectified camera 0 from the same motion
    frames = end - start + 1
    seq_dir = odo / "sequences" / seq
    seq_dir.mkdir(parents=True)
    rel_s = (cam_ns[start : end + 1] - cam_ns[start]) / 1e9
    np.savetxt(seq_dir / "times.txt", rel_s, fmt="%.6e")
    (seq_dir / "calib.txt").write_text(f"P0: {_fmt(np.eye(3, 4))}\n")
    pos, _, rot = _trajectory(cam_ns[start : end + 1] / 1e9, seed)
    world_imu = geometry.make_pose(rot, pos)
    world_cam = world_imu @ geometry.invert_pose(T_CAM_IMU)
    poses = geometry.invert_pose(world_cam[0]) @ world_cam
    (odo / "poses").mkdir(parents=True)
    np.savetxt(odo / "poses" / f"{seq}.txt", geometry.poses_to_kitti_rows(poses), fmt="%.9e")
    if image_size is not None:
        (seq_dir / "image_2").mkdir()
        for i in range(frames):
            cv2.imwrite(str(seq_dir / "image_2" / f"{i:06d}.png"), rng.integers(0, 256, (*image_size, 3), dtype=np.uint8))
    return Downloads(odo, raw, seq, drive, cam_ns, ox_ns[keep], values[keep], ik.RawRange(drive, start, end))


def run_import(d: Downloads, out: Path, **kwargs) -> dict:
    return import_sequence(d.seq, d.odometry, d.raw, out, raw_range=d.raw_range, **kwargs)


def expected_imu(d: Downloads, seed: int = 0, linear: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The truth at the layout's grid: IMU samples and lat lon alt at the frames."""
    cam = d.camera_ns[d.raw_range.start : d.raw_range.end + 1]
    grid_s = cam[0] / 1e9 + imu_times((cam - cam[0]) / 1e9, (len(cam) - 1) * 10 + 1)
    truth = oxts_values(grid_s, seed, linear)
    return truth[:, list(ik.IMU_COLUMNS)], oxts_values(cam / 1e9, seed, linear)[:, :3]


# -- formats --------------------------------------------------------------------------------


def test_oxts_field_order_is_the_devkits():
    assert len(ik.OXTS_FIELDS) == 30 and len(set(ik.OXTS_FIELDS)) == 30
    assert ik.OXTS_FIELDS[:6] == ("lat", "lon", "alt", "roll", "pitch", "yaw")
    assert ik.IMU_COLUMNS == (11, 12, 13, 17, 18, 19)  # ax ay az, wx wy wz (0-based)
    assert ik.GNSS_COLUMNS == (0, 1, 2)
    assert ik.OXTS_FIELDS[25:] == ("navstat", "numsats", "posmode", "velmode", "orimode")


def test_timestamp_parsing():
    base = ik.parse_timestamp("2011-09-30 12:37:43.000000000")
    assert ik.parse_timestamp("2011-09-30 12:37:43.123456789") - base == 123_456_789
    assert ik.parse_timestamp("2011-09-30 12:37:43.5") - base == 500_000_000  # short fraction
    assert ik.parse_timestamp("2011-09-30 12:37:43") == base
    assert ik.parse_timestamp("2011-10-01 00:00:00.000000001") - base == (11 * 3600 + 22 * 60 + 17) * 10**9 + 1
    assert base == int(dt.datetime(2011, 9, 30, 12, 37, 43, tzinfo=dt.timezone.utc).timestamp()) * 10**9
    for bad in ("2011-09-30 12:37:43.1234567890", "2011-13-30 12:37:43.0", "2011-09-30T12:37:43.0", "", "12:37:43"):
        with pytest.raises(ValueError):
            ik.parse_timestamp(bad)


def test_timestamps_file_errors_name_the_line(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-30 12:37:43.000000000\n2011-09-30 12:37:43.01x\n")
    with pytest.raises(KittiImportError, match=r"timestamps\.txt:2: not a KITTI timestamp"):
        ik.read_timestamps(path)
    with pytest.raises(MissingInputError, match=r"nope\.txt: missing timestamps file"):
        ik.read_timestamps(tmp_path / "nope.txt")


def test_mapping_frame_ranges():
    # frames per sequence of the odometry benchmark (../shared/kitti/README.md)
    frames = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761,
              "06": 1101, "07": 1101, "08": 4071, "09": 1591, "10": 1201}
    assert {k: r.frames for k, r in ik.ODOMETRY_TO_RAW.items()} == frames
    assert ik.ODOMETRY_TO_RAW["08"] == ik.RawRange("2011_09_30_drive_0028", 1100, 5170)
    assert ik.ODOMETRY_TO_RAW["00"].date == "2011_10_03" and ik.ODOMETRY_TO_RAW["03"].date == "2011_09_26"
    if (SHARED_KITTI / "poses").is_dir():
        for name, r in ik.ODOMETRY_TO_RAW.items():
            assert len(np.loadtxt(SHARED_KITTI / "poses" / f"{name}.txt", ndmin=2)) == r.frames
    else:
        print(f"real KITTI poses not checked: {SHARED_KITTI} absent")


# -- resampling and calibration -------------------------------------------------------------


def test_linear_fields_resample_exactly_on_the_grid(tmp_path):
    d = write_downloads(tmp_path, linear=True, image_size=None)
    report = run_import(d, tmp_path / "out", images="none")
    seq = kitti.load_sequence(tmp_path / "out", "04", require_images=False)
    imu_truth, gnss_truth = expected_imu(d, linear=True)
    assert seq.imu.shape == (291, 6) and report["imu_samples"] == 291
    np.testing.assert_allclose(seq.imu, imu_truth, rtol=0, atol=1e-9)  # fields 11-13, 17-19
    np.testing.assert_allclose(seq.gnss_lla[:, :2], gnss_truth[:, :2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(seq.gnss_lla[:, 2], gnss_truth[:, 2], rtol=0, atol=1e-4)  # %.4f
    assert report["gaps"] == [] and report["oxts_duplicate_lines"] == []
    # times.txt is the odometry file verbatim
    assert kitti.times_path(tmp_path / "out", "04").read_bytes() == kitti.times_path(d.odometry, "04").read_bytes()


def test_drive_resamples_to_the_truth_and_calibration_composes(tmp_path):
    d = write_downloads(tmp_path)
    out = tmp_path / "out"
    report = run_import(d, out)
    seq = kitti.load_sequence(out, "04")
    imu_truth, _ = expected_imu(d)
    # linear interpolation of a smooth drive between 10 ms packets
    np.testing.assert_allclose(seq.imu[:, :3], imu_truth[:, :3], rtol=0, atol=2e-3)
    np.testing.assert_allclose(seq.imu[:, 3:], imu_truth[:, 3:], rtol=0, atol=2e-4)
    assert 9.7 < seq.imu[:, 2].mean() < 9.9  # gravity included, z up
    np.testing.assert_allclose(seq.cam_imu_rotation, T_CAM_IMU[:3, :3], atol=1e-8)
    text = (out / "sequences" / "04" / "calib_imu.txt").read_text().splitlines()
    assert [ln.split(":")[0] for ln in text] == ["R_cam_imu", "T_cam_imu"]
    np.testing.assert_allclose(np.array(text[1].split()[1:], float).reshape(3, 4), T_CAM_IMU[:3], atol=1e-8)
    assert 0.5 < report["cam_imu_angle_to_default_deg"] < 2.0
    # timing check: integrated gyro matches the poses at lag 0, with the calibrated rotation
    lag = report["gyro_pose_lag"]
    assert lag["lag_samples"] == 0.0 and lag["rms_deg"] < 0.01
    worse = ik.gyro_pose_lag(seq.poses, seq.times, seq.imu, geometry.R_CAM_IMU)
    assert worse["rms_deg_at_0"] > 2 * lag["rms_deg_at_0"]
    assert report["gnss_pose_step_rms_m"] < 0.02  # lever arm only
    assert [p.name for p in seq.image_paths] == [f"{i:06d}.png" for i in range(30)]
    assert all(p.is_symlink() for p in seq.image_paths)
    assert (out / "sequences" / "04" / "calib.txt").is_file()
    assert json.loads((out / ik.REPORT_NAME).read_text())["04"]["frames"] == 30


def test_gyro_lag_check_finds_a_delay(tmp_path):
    d = write_downloads(tmp_path, image_size=None)
    run_import(d, tmp_path / "out", images="none")
    seq = kitti.load_sequence(tmp_path / "out", "04", require_images=False)
    delayed = np.concatenate([np.repeat(seq.imu[:1], 4, 0), seq.imu[:-4]])  # stamped 4 samples late
    assert ik.gyro_pose_lag(seq.poses, seq.times, delayed, seq.cam_imu_rotation)["lag_samples"] == 4.0


def test_camera_clock_offset_is_reported(tmp_path):
    d = write_downloads(tmp_path, image_size=None)
    stamps = d.raw / "2011_09_30" / f"{d.drive}_sync" / "image_02" / "timestamps.txt"
    stamps.write_text("".join(stamp_text(t + 40_000_000) + "\n" for t in d.camera_ns))  # 40 ms late
    report = run_import(d, tmp_path / "out", images="none")
    # the IMU grid now leads the poses by 40 ms = 3.86 grid samples of 10.36 ms
    assert report["gyro_pose_lag"]["lag_samples"] in (-4.0, -3.75)
    assert "warning: the IMU looks -3.75 samples off the poses" in ik.format_report("04", report) or \
        "warning: the IMU looks -4.00 samples off the poses" in ik.format_report("04", report)
    assert "warning" not in ik.format_report("04", run_import(write_downloads(tmp_path / "b", image_size=None),
                                                              tmp_path / "b" / "out", images="none"))


def test_mercator_fixes_match_dap_geometry(tmp_path):
    d = write_downloads(tmp_path, image_size=None)
    run_import(d, tmp_path / "out", images="none")
    seq = kitti.load_sequence(tmp_path / "out", "04", require_images=False)
    pos, _, _ = _trajectory(d.camera_ns / 1e9, 0)
    enu = kitti.gnss_enu(seq)
    np.testing.assert_allclose(enu[:, :2], pos[:, :2] - pos[0, :2], rtol=0, atol=1e-3)
    np.testing.assert_allclose(enu[:, 2], pos[:, 2] - pos[0, 2], rtol=0, atol=2e-4)


def test_frame_range_inside_the_drive(tmp_path):
    # sequence = frames 7..26 of a 30-frame drive (08 is 1100-5170 of drive 0028)
    d = write_downloads(tmp_path, seq="08", drive="2011_09_30_drive_0028", start=7, end=26, linear=True,
                        image_size=None)
    run_import(d, tmp_path / "out", images="none")
    seq = kitti.load_sequence(tmp_path / "out", "08", require_images=False)
    assert seq.num_frames == 20 and seq.imu.shape == (191, 6)
    imu_truth, gnss_truth = expected_imu(d, linear=True)
    np.testing.assert_allclose(seq.imu, imu_truth, rtol=0, atol=1e-9)
    np.testing.assert_allclose(seq.gnss_lla[:, :2], gnss_truth[:, :2], rtol=0, atol=1e-10)
    # IMU sample 0 is the stamp of raw frame 7: ax = 6.0 + 0.12 t
    np.testing.assert_allclose(seq.imu[0, 0], 6.0 + 0.12 * d.camera_ns[7] / 1e9, atol=1e-9)


# -- gaps and broken input -------------------------------------------------------------------


def test_short_gaps_interpolated_and_reported(tmp_path):
    d = write_downloads(tmp_path, linear=True, image_size=None, drop=(100, 101, 102, 200), duplicate=(150,))
    report = run_import(d, tmp_path / "out", images="none")
    gaps = report["gaps"]
    # packets 100-102 and 200 dropped; 150 repeats 149's stamp, so it is dropped too
    assert [g["dropped_packets"] for g in gaps] == [3, 1, 1] and all(g["interpolated"] for g in gaps)
    assert gaps[0]["oxts_lines"] == [100, 101]  # lines of timestamps.txt around the gap
    assert report["dropped_packets"] == 5 and report["oxts_duplicate_lines"] == [148]
    assert report["long_gaps_flagged"] == [] and report["gnss_outage_frames"] == 0
    assert report["drive_gaps"]["gaps"] == 3 and report["drive_gaps"]["dropped_packets"] == 5
    seq = kitti.load_sequence(tmp_path / "out", "04", require_images=False)
    np.testing.assert_allclose(seq.imu, expected_imu(d, linear=True)[0], rtol=0, atol=1e-9)


def test_long_gap_refused_then_flagged(tmp_path):
    d = write_downloads(tmp_path, image_size=None, drop=tuple(range(150, 175)))
    with pytest.raises(KittiImportError, match=r"gap longer than --max-interp-gap 0.1 s.*0\.2[5-7]\d s between lines 150 and 151"):
        run_import(d, tmp_path / "out", images="none")
    assert not (tmp_path / "out" / "imus" / "04.mat").exists()
    report = run_import(d, tmp_path / "out", images="none", allow_long_gaps=True)
    flagged = report["long_gaps_flagged"]
    assert len(flagged) == 1 and flagged[0]["dropped_packets"] == 25
    (first, last), = report["flagged_imu_samples"]
    assert 0 < first < last and last - first in (24, 25, 26)
    seq = kitti.load_sequence(tmp_path / "out", "04", require_images=False)
    outages = np.flatnonzero(np.isnan(seq.gnss_lla).any(axis=1))
    assert report["gnss_outage_frames"] == len(outages) in (2, 3)
    assert np.isfinite(seq.imu).all()
    # a larger limit interpolates it silently
    report = run_import(d, tmp_path / "out2", images="none", max_interp_gap=0.3)
    assert report["long_gaps_flagged"] == [] and report["gaps"][0]["interpolated"]


def test_oxts_starting_late_is_refused(tmp_path):
    d = write_downloads(tmp_path, image_size=None, drop=tuple(range(0, 55)))
    with pytest.raises(KittiImportError, match=r"first packet is 0\.1\d+ s after the first camera frame"):
        run_import(d, tmp_path / "out", images="none")


def test_timestamp_jump_back_is_an_error(tmp_path):
    d = write_downloads(tmp_path, image_size=None)
    path = d.raw / "2011_09_30" / f"{d.drive}_extract" / "oxts" / "timestamps.txt"
    lines = path.read_text().splitlines()
    lines[80] = lines[70]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(KittiImportError, match=r"oxts/timestamps\.txt:81: timestamp jumps back by 0\.0[89]\d+ s \(line 80 is later\)"):
        run_import(d, tmp_path / "out", images="none")


def test_malformed_and_missing_files_are_named(tmp_path):
    d = write_downloads(tmp_path, image_size=None)
    out = tmp_path / "out"
    oxts = d.raw / "2011_09_30" / f"{d.drive}_extract" / "oxts"
    packet = oxts / "data" / "0000000042.txt"
    good = packet.read_text()
    packet.write_text(" ".join(good.split()[:29]) + "\n")
    with pytest.raises(KittiImportError, match=r"0000000042\.txt: expected 30 OXTS fields, found 29"):
        run_import(d, out, images="none")
    packet.write_text(good.replace(good.split()[12], "nan", 1))
    with pytest.raises(KittiImportError, match=r"0000000042\.txt: non-finite ay"):
        run_import(d, out, images="none")
    packet.unlink()
    with pytest.raises(MissingInputError, match=r"0000000042\.txt: missing OXTS packet"):
        run_import(d, out, images="none")
    packet.write_text(good)
    calib = d.raw / "2011_09_30" / "calib_velo_to_cam.txt"
    calib.write_text(calib.read_text().replace("R: ", "R: 1 ", 1))
    with pytest.raises(KittiImportError, match=r"calib_velo_to_cam\.txt: R must hold 9 numbers \(10 numbers\)"):
        run_import(d, out, images="none")
    text = calib.read_text()
    calib.unlink()
    with pytest.raises(MissingInputError, match=r"calib_velo_to_cam\.txt: missing calibration file"):
        run_import(d, out, images="none")
    calib.write_text(text.replace("R: 1 ", "R: ", 1))
    with pytest.raises(MissingInputError, match=r"image_2: missing image directory \(data_odometry_color"):
        run_import(d, out)
    assert not out.exists()  # nothing is written before every input is read
    shutil.rmtree(d.raw / "2011_09_30" / f"{d.drive}_sync")
    with pytest.raises(MissingInputError, match=r"2011_09_30_drive_0016_sync/image_02/timestamps\.txt: missing camera"):
        run_import(d, out, images="none")


def test_wrong_frame_count_and_clock_are_caught(tmp_path):
    d = write_downloads(tmp_path, image_size=None)
    with pytest.raises(KittiImportError, match=r"poses/04\.txt: 30 poses but the raw mapping gives 31 frames"):
        import_sequence("04", d.odometry, d.raw, tmp_path / "out", raw_range=ik.RawRange(d.drive, 0, 30))
    with pytest.raises(KittiImportError, match=r"timestamps\.txt: 30 frames, .* needs frame 59"):
        (d.odometry / "poses" / "04.txt").write_text((d.odometry / "poses" / "04.txt").read_text() * 2)
        import_sequence("04", d.odometry, d.raw, tmp_path / "out", raw_range=ik.RawRange(d.drive, 0, 59))
    d = write_downloads(tmp_path / "b", image_size=None)
    np.savetxt(kitti.times_path(d.odometry, "04"), np.arange(30) * 0.1, fmt="%.6e")  # not the camera clock
    with pytest.raises(KittiImportError, match=r"times\.txt: frame \d+ is 0\.\d+ s away from the raw camera stamp"):
        run_import(d, tmp_path / "b" / "out", images="none")


def test_cli_exit_codes_and_skip_missing(tmp_path, capsys):
    d = write_downloads(tmp_path, image_size=None)
    out = tmp_path / "out"
    # 04 maps to drive 0016 frames 0-270: the fabricated 30-frame drive is too short
    assert ik.main(["--odometry", str(d.odometry), "--raw", str(d.raw), "--out", str(out), "--images", "none"]) == 1
    assert "30 poses but the raw mapping gives 271 frames" in capsys.readouterr().err
    assert ik.main(["--odometry", str(d.odometry), "--raw", str(d.raw), "--out", str(out),
                    "--sequences", "05", "--skip-missing"]) == 1
    assert "skipped 05: " in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ik.main(["--odometry", str(d.odometry), "--raw", str(d.raw), "--out", str(d.odometry)])
    assert "--out must differ from --odometry" in capsys.readouterr().err


def test_cli_imports_with_the_devkit_mapping(tmp_path, capsys):
    d = write_downloads(tmp_path, raw_frames=271, image_size=None)  # 04 = drive 0016 frames 0-270
    out = tmp_path / "out"
    assert ik.main(["--odometry", str(d.odometry), "--raw", str(d.raw), "--out", str(out), "--images", "none"]) == 0
    text = capsys.readouterr().out
    assert "04: 2011_09_30_drive_0016 frames 0-270 -> 271 frames, 2701 IMU samples" in text
    assert "gyro vs poses best at +0.00 samples" in text and "imported 1 sequence(s)" in text
    assert json.loads((out / ik.REPORT_NAME).read_text())["04"]["imu_samples"] == 2701


def test_raw_drive_with_poses_from_oxts(tmp_path, capsys):
    d = write_downloads(tmp_path, seq="05", drive="2011_09_26_drive_0005", raw_frames=30, image_size=None,
                        raw_images=(20, 36))
    out = tmp_path / "out"
    assert ik.main(["--drive", d.drive, "--frames", "3-22", "--raw", str(d.raw), "--out", str(out),
                    "--name", "r5"]) == 0
    assert "r5: 2011_09_26_drive_0005 frames 3-22 -> 20 frames, 191 IMU samples" in capsys.readouterr().out
    seq = kitti.load_sequence(out, "r5")
    # the devkit's OXTS -> pose conversion, through the calibration, gives the drive's camera poses
    pos, _, rot = _trajectory(d.camera_ns[3:23] / 1e9, 0)
    world_cam = geometry.make_pose(rot, pos) @ geometry.invert_pose(T_CAM_IMU)
    truth = geometry.invert_pose(world_cam[0]) @ world_cam
    np.testing.assert_allclose(seq.poses[:, :3, 3], truth[:, :3, 3], rtol=0, atol=1e-3)
    np.testing.assert_allclose(seq.poses[:, :3, :3], truth[:, :3, :3], rtol=0, atol=1e-5)
    np.testing.assert_allclose(seq.times, (d.camera_ns[3:23] - d.camera_ns[3]) / 1e9, atol=1e-6)
    assert seq.image_paths[0].resolve().name == "0000000003.png"
    np.testing.assert_allclose(seq.imu, expected_imu(ik_range(d, 3, 22))[0][:, :], rtol=0, atol=2e-3)
    # whole drive by default; argument errors
    assert ik.main(["--drive", d.drive, "--raw", str(d.raw), "--out", str(out), "--images", "none"]) == 0
    assert kitti.load_sequence(out, d.drive, require_images=False).num_frames == 30
    for bad in (["--frames", "5"], ["--frames", "9-4"]):
        with pytest.raises((SystemExit, KittiImportError)):
            if ik.main(["--drive", d.drive, "--raw", str(d.raw), "--out", str(out), *bad]) != 0:
                raise KittiImportError("exit 1")
    with pytest.raises(SystemExit):
        ik.main(["--drive", d.drive, "--raw", str(d.raw), "--out", str(out), "--sequences", "04"])


def ik_range(d: Downloads, start: int, end: int) -> Downloads:
    return Downloads(d.odometry, d.raw, d.seq, d.drive, d.camera_ns, d.oxts_ns, d.oxts, ik.RawRange(d.drive, start, end))


# -- the loader's side of calib_imu.txt -----------------------------------------------------


def test_load_cam_imu_calibration(tmp_path):
    assert kitti.load_cam_imu_calibration(tmp_path) is None
    path = tmp_path / kitti.CAM_IMU_CALIB_FILE
    rot = T_CAM_IMU[:3, :3]
    path.write_text(ik.format_calib_imu(T_CAM_IMU))
    np.testing.assert_allclose(kitti.load_cam_imu_calibration(tmp_path), rot, atol=1e-9)
    path.write_text(f"calib_time: today\n\nR_cam_imu: {_fmt(rot)}\n")  # T optional, other keys ignored
    np.testing.assert_allclose(kitti.load_cam_imu_calibration(tmp_path), rot, atol=1e-9)
    cases = {
        f"T_cam_imu: {_fmt(T_CAM_IMU[:3])}\n": r"no R_cam_imu line",
        f"R_cam_imu: {_fmt(rot[:2])}\n": r":1: R_cam_imu needs 9 numbers, found 6",
        f"R_cam_imu: {_fmt(rot * 1.01)}\n": r":1: R_cam_imu is not a rotation",
        f"R_cam_imu: {_fmt(-rot)}\n": r"not a rotation .*det = -1",
        "R_cam_imu: " + " ".join(_fmt(rot).split()[:8]) + " nan\n": r":1: non-finite value in R_cam_imu",
        f"R_cam_imu: 1 0 0 0 1 0 0 0 x\n": r":1: not a number in R_cam_imu",
        f"R_cam_imu: {_fmt(rot)}\nR_cam_imu: {_fmt(rot)}\n": r":2: R_cam_imu given twice",
        f"R_cam_imu: {_fmt(rot)}\nT_cam_imu: {_fmt(np.eye(3, 4))}\n": r":2: T_cam_imu's rotation differs",
        "R_cam_imu 1 0 0 0 1 0 0 0 1\n": r":1: expected 'key: values'",
    }
    for text, message in cases.items():
        path.write_text(text)
        with pytest.raises(kitti.KittiFormatError, match=message):
            kitti.load_cam_imu_calibration(tmp_path)
    # a sequence without the file keeps the default
    path.unlink()
    assert kitti.load_cam_imu_calibration(tmp_path) is None


# -- real KITTI -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_04() -> Path:
    if not (SHARED_KITTI / "imus" / "04.mat").is_file():
        pytest.skip(f"real KITTI IMU: {SHARED_KITTI}/imus/04.mat not present (set DAP_KITTI_ROOT)")
    return SHARED_KITTI


def test_real_imu_reproduced_from_equivalent_oxts_rows(real_04, tmp_path):
    """OXTS packets carrying the real imus/04.mat samples at the real camera clock's grid
    (three packets dropped) -> the importer gives back the real file: same columns, order,
    units and grid; the dropped samples are the linear interpolation of their neighbours."""
    real = kitti.load_sequence(real_04, "04", require_images=False)
    cam_ns = np.rint(real.times * 1e9).astype(np.int64) + 500_000_000
    grid_ns = cam_ns[0] + np.rint(imu_times(real.times, len(real.imu)) * 1e9).astype(np.int64)
    drop = np.array([333, 1500, 1501])
    keep = np.setdiff1d(np.arange(len(grid_ns)), drop)
    ox_ns = np.concatenate([[0], grid_ns[keep], [grid_ns[-1] + 10_000_000]])  # a packet before and after
    imu = np.concatenate([real.imu[:1], real.imu[keep], real.imu[-1:]])
    values = np.zeros((len(ox_ns), 30))
    values[:, list(ik.IMU_COLUMNS)] = imu
    values[:, :3] = [49.0, 8.4, 110.0]
    odo, raw = tmp_path / "odo", tmp_path / "raw"
    drive = ik.ODOMETRY_TO_RAW["04"].drive
    oxts = raw / drive[:10] / f"{drive}_extract" / "oxts"
    (oxts / "data").mkdir(parents=True)
    (oxts / "timestamps.txt").write_text("".join(stamp_text(t) + "\n" for t in ox_ns))
    for i, v in enumerate(values):
        (oxts / "data" / f"{i:010d}.txt").write_text(" ".join(repr(float(x)) for x in v) + "\n")
    sync = raw / drive[:10] / f"{drive}_sync" / "image_02"
    sync.mkdir(parents=True)
    (sync / "timestamps.txt").write_text("".join(stamp_text(t) + "\n" for t in cam_ns))
    for name, text in (("calib_imu_to_velo", f"R: {_fmt(R_VELO_IMU)}\nT: {_fmt(T_VELO_IMU)}\n"),
                       ("calib_velo_to_cam", f"R: {_fmt(R_CAM_VELO)}\nT: {_fmt(T_CAM_VELO)}\n"),
                       ("calib_cam_to_cam", f"R_rect_00: {_fmt(R_RECT)}\n")):
        (raw / drive[:10] / f"{name}.txt").write_text(text)
    (odo / "poses").mkdir(parents=True)
    (odo / "sequences" / "04").mkdir(parents=True)
    shutil.copy(real_04 / "poses" / "04.txt", odo / "poses" / "04.txt")
    shutil.copy(real_04 / "sequences" / "04" / "times.txt", odo / "sequences" / "04" / "times.txt")
    report = import_sequence("04", odo, raw, tmp_path / "out", images="none")
    got = loadmat(str(tmp_path / "out" / "imus" / "04.mat"))["imu_data_interp"]
    assert got.shape == real.imu.shape == (2701, 6)
    np.testing.assert_allclose(np.delete(got, drop, 0), np.delete(real.imu, drop, 0), rtol=0, atol=1e-9)
    between = 0.5 * (real.imu[[332, 1499]] + real.imu[[334, 1502]])
    np.testing.assert_allclose(got[[333]], between[:1], atol=1e-3)
    np.testing.assert_allclose(got[1500], (2 * real.imu[1499] + real.imu[1502]) / 3, atol=1e-3)
    assert [g["dropped_packets"] for g in report["gaps"]] == [1, 2]
    # the real file's timing against its ground truth (docs/CONVENTIONS.md): the gyro lags the
    # poses by about 5.5 samples, so it is not at lag 0 as an import from raw OXTS would be
    lag = report["gyro_pose_lag"]
    assert 4.5 <= lag["lag_samples"] <= 6.5 and lag["rms_deg"] < 0.6 * lag["rms_deg_at_0"]


# -- round trip through the project's commands -----------------------------------------------


# a 20 m drive has no 100 m KITTI segment: the evaluator warns that t_rel / r_rel are NaN
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_imported_drive_trains_evaluates_converts_and_streams(tmp_path, capsys):
    """A fabricated drive at the tiny config's 64x128 -> dap.train (2 steps), dap.evaluate,
    dap.data.to_mcap and `dap-pose run` on the MCAP (the binary of /work/main, when built)."""
    d = write_downloads(tmp_path, raw_frames=24, image_size=(64, 128))
    data = tmp_path / "data"
    assert ik.main(["--odometry", str(d.odometry), "--raw", str(d.raw), "--out", str(data),
                    "--sequences", "04", "--images", "copy"]) == 1  # the devkit range 0-270 does not fit
    run_import(d, data, images="copy")
    from dap.evaluate import main as evaluate_main
    from dap.data.to_mcap import main as to_mcap_main
    from dap.train import main as train_main

    run = tmp_path / "run"
    assert train_main(["--config", "tiny", "--data", str(data), "--train-sequences", "04", "--test-sequences", "04",
                       "--epochs", "1", "--max-steps", "2", "--batch-size", "2", "--val-fraction", "0.5", "--no-eval",
                       "--quiet", "--out", str(run), "--device", "cpu"]) == 0
    checkpoints = sorted(run.glob("*.pt"))
    assert checkpoints, f"no checkpoint in {run}"
    assert evaluate_main(["--checkpoint", str(checkpoints[0]), "--data", str(data), "--sequences", "04",
                          "--out", str(tmp_path / "eval"), "--quiet"]) == 0
    assert "t_rel" in capsys.readouterr().out and (tmp_path / "eval" / "metrics.json").is_file()
    assert to_mcap_main(["--sequence", str(data), "04", "--out", str(tmp_path / "04.mcap")]) == 0
    assert (tmp_path / "04.mcap").stat().st_size > 0
    if not DAP_POSE.is_file():
        pytest.skip(f"train, evaluate and to_mcap passed; dap-pose run not checked: {DAP_POSE} not built")
    weights = REPO / "models" / "tiny-semireal.safetensors"
    for source in (tmp_path / "04.mcap", data / "sequences" / "04"):
        proc = subprocess.run([str(DAP_POSE), "run", "--weights", str(weights), "--input", str(source),
                               "--output", str(tmp_path / "poses.txt")], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert len(np.loadtxt(tmp_path / "poses.txt", ndmin=2)) == 24
