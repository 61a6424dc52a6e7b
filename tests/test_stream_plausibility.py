"""`dap-pose run` on implausible sensor input (issue 21; docs/STREAMS.md, "Plausibility").

Every stream is written here with the official mcap-ros2 writer from a small generated
sequence (conftest.make_kitti_sequence, the message builders of dap.data.to_mcap), with
one class of bad input: a GNSS fix teleported ~1000 km and back, a receiver that repeats
its first fix while the vehicle turns, one second of 1e30 on all six IMU channels, gyro x
at 1e30 on every sample, a gyro saturated at a constant 30 rad/s, gyro 1e300 for one second
(finite in f64, inf in f32), a fix at altitude 1e300, latitude / longitude / altitude out of
range. Before the plausibility gate each ran with exit 0 and "warnings: none" (or NaN poses
and "check the weights"); now each rejection is a warning and a summary count, and a
rejected sample or fix gives exactly (bit for bit) the poses of the same stream without
it: a rejected sample is a missing sample, a rejected fix a missing fix.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from conftest import make_kitti_sequence
from dap.data import kitti
from dap.data import to_mcap as M
from dap.data.to_mcap import convert_sequence

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "models" / "tiny-semireal.safetensors"  # 64x128 tiny-fusion, VIG
FRAMES = 40
IMU_N = (FRAMES - 1) * M.IMU_PER_FRAME + 1


@dataclass
class Seq:
    """The generated sequence as the converter would write it."""

    root: Path
    times: np.ndarray
    imu: np.ndarray  # (IMU_N, 6)
    lla: np.ndarray  # (FRAMES, 3)
    images: list[Path]


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Seq:
    tmp = tmp_path_factory.mktemp("plausibility")
    root = make_kitti_sequence(tmp, "00", frames=FRAMES, seed=3, height=64, width=128)
    s = kitti.load_sequence(root, "00", require_images=True, require_imu=True)
    return Seq(root, s.times, np.array(s.imu[:IMU_N], dtype=np.float64), np.array(s.gnss_lla, dtype=np.float64),
               list(s.image_paths))


def write_stream(seq: Seq, out: Path, *, imu: np.ndarray | None = None, lla: np.ndarray | None = None,
                 imu_keep=None, gnss_keep=None) -> Path:
    """The converter's recording of `seq` (png, zstd, one fix per frame) with the IMU rows /
    fixes replaced by `imu` / `lla` and only the samples / fixes `imu_keep(i)` /
    `gnss_keep(k)` written (NaN rows of `lla` are NO_FIX outages)."""
    from mcap_ros2.writer import Writer

    imu = seq.imu if imu is None else imu
    lla = seq.lla if lla is None else lla
    frame_ns = M.BASE_EPOCH_NS + M.seconds_to_ns(seq.times)
    imu_ns = M.BASE_EPOCH_NS + M.seconds_to_ns(M.imu_times(seq.times, IMU_N))
    order = [(int(t), 0, i) for i, t in enumerate(imu_ns) if imu_keep is None or imu_keep(i)]
    order += [(int(frame_ns[k]), 1, k) for k in range(FRAMES) if gnss_keep is None or gnss_keep(k)]
    order += [(int(t), 2, k) for k, t in enumerate(frame_ns)]
    order.sort()
    with open(out, "wb") as fh:
        w = Writer(fh)
        image_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", M.COMPRESSED_IMAGE_DEF)
        imu_schema = w.register_msgdef("sensor_msgs/msg/Imu", M.IMU_DEF)
        gnss_schema = w.register_msgdef("sensor_msgs/msg/NavSatFix", M.NAVSATFIX_DEF)
        for stamp, rank, i in order:
            if rank == 0:
                topic, schema, msg = M.TOPIC_IMU, imu_schema, M._imu_message(stamp, imu[i])
            elif rank == 1:
                topic, schema, msg = M.TOPIC_GNSS, gnss_schema, M._gnss_message(stamp, lla[i])
            else:
                _, msg = M._image_message(seq.images[i], "png", 95, stamp)
                topic, schema = M.TOPIC_IMAGE_COMPRESSED, image_schema
            w.write_message(topic, schema, msg, log_time=stamp, publish_time=stamp)
        w.finish()
    return out


@dataclass
class Run:
    proc: subprocess.CompletedProcess
    poses: np.ndarray | None
    summary: dict | None

    def warnings(self, kind: str) -> int:
        return self.summary["warnings"][kind]

    @property
    def plausibility(self) -> dict:
        return self.summary["plausibility"]


def run(binary: Path, mcap: Path, *extra: object, weights: Path = WEIGHTS) -> Run:
    out, summ = mcap.with_suffix(".poses.txt"), mcap.with_suffix(".summary.json")
    for p in (out, summ):
        p.unlink(missing_ok=True)
    proc = subprocess.run([str(binary), "run", "--weights", str(weights), "--input", str(mcap), "--output", str(out),
                           "--summary-json", str(summ), "--threads", "1", *map(str, extra)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode in (0, 1, 2), proc.stderr  # no panic (101) or abort
    poses = np.loadtxt(out, ndmin=2) if out.exists() and out.stat().st_size else None
    summary = json.loads(summ.read_text()) if summ.exists() else None
    return Run(proc, poses, summary)


@pytest.fixture(scope="module")
def binary(dap_pose_binary: Path) -> Path:
    return dap_pose_binary


@pytest.fixture(scope="module")
def clean(binary, seq, tmp_path_factory) -> Run:
    return run(binary, write_stream(seq, tmp_path_factory.mktemp("clean") / "clean.mcap"))


def test_the_test_writer_is_the_converter_and_clean_input_passes(binary, seq, clean, tmp_path):
    conv = tmp_path / "converted.mcap"
    convert_sequence(seq.root, "00", conv)
    ref = run(binary, conv)
    assert clean.proc.returncode == 0 and "warnings: none" in clean.proc.stderr, clean.proc.stderr
    np.testing.assert_array_equal(clean.poses, ref.poses)
    p = clean.plausibility
    assert all(p[k] == 0 for k in ("imu_out_of_range", "imu_stuck", "gnss_out_of_range", "gnss_speed_outlier",
                                   "gnss_static", "gnss_track_reset", "non_finite_poses_contained"))
    assert p["limits"] == {"gyro_range_rad_s": 35.0, "accel_range_m_s2": 160.0, "stuck_samples": 20,
                           "gnss_max_speed_m_s": 100.0, "gnss_altitude_range_m": [-1000.0, 20000.0],
                           "gnss_static_radius_m": 0.02}
    assert "plausibility: IMU 0 out of range" in clean.proc.stderr


def _edited(seq: Seq, rows: slice | np.ndarray, cols, value) -> np.ndarray:
    imu = seq.imu.copy()
    imu[rows, cols] = value
    return imu


IMU_CASES = {
    # name: (edit of the IMU rows, the samples that count as missing, warning kind)
    "all six channels 1e30 for one second": (lambda s: _edited(s, slice(150, 250), slice(0, 6), 1e30), range(150, 250),
                                             "imu_out_of_range"),
    "gyro 1e300 for one second (inf in f32)": (lambda s: _edited(s, slice(150, 250), slice(3, 6), 1e300),
                                               range(150, 250), "imu_out_of_range"),
    "one accel sample at -200 m/s^2": (lambda s: _edited(s, slice(120, 121), 1, -200.0), range(120, 121),
                                       "imu_out_of_range"),
    # the whole run, its first sample included (each sample waits for the next one)
    "gyro z saturated at 30 rad/s for one second": (lambda s: _edited(s, slice(150, 250), 5, 30.0), range(150, 250),
                                                    "imu_stuck"),
}


@pytest.mark.parametrize("case", IMU_CASES)
def test_implausible_imu_samples_are_missing_samples(binary, seq, clean, tmp_path, case):
    edit, missing, kind = IMU_CASES[case]
    bad = run(binary, write_stream(seq, tmp_path / "bad.mcap", imu=edit(seq)))
    gone = set(missing)
    ref = run(binary, write_stream(seq, tmp_path / "ref.mcap", imu_keep=lambda i: i not in gone))
    assert bad.proc.returncode == 0, bad.proc.stderr
    np.testing.assert_array_equal(bad.poses, ref.poses)
    assert np.isfinite(bad.poses).all()
    assert bad.warnings(kind) == bad.plausibility[kind] == len(gone)
    assert f"warning: [{kind}]" in bad.proc.stderr
    assert f"{kind} {len(gone)}" in bad.proc.stderr  # the summary's warnings line
    assert bad.summary["imu_dropped"] == len(gone) and bad.summary["imu_samples"] == IMU_N
    # shown 5 times, then counted
    assert bad.proc.stderr.count(f"warning: [{kind}]") == min(len(gone), 5) + (len(gone) > 5)


def test_a_dead_gyro_channel_rejects_every_sample(binary, seq, clean, tmp_path):
    """gyro x = 1e30 on every sample: the IMU is missing, the frames complete by the input
    timeout, the poses are finite (exit 0: a documented degradation)."""
    bad = run(binary, write_stream(seq, tmp_path / "gx.mcap", imu=_edited(seq, slice(None), 3, 1e30)))
    assert bad.proc.returncode == 0, bad.proc.stderr
    assert bad.plausibility["imu_out_of_range"] == IMU_N and bad.warnings("imu_late") > 0
    assert np.isfinite(bad.poses).all() and len(bad.poses) == FRAMES
    assert "gyro_x = 1e30 rad/s is outside the sensor range +-35 rad/s" in bad.proc.stderr
    # every axis at a constant 30 rad/s: no sample is kept, the same stream as the dead channel's
    sat = run(binary, write_stream(seq, tmp_path / "sat.mcap", imu=_edited(seq, slice(None), slice(3, 6), 30.0)))
    np.testing.assert_array_equal(sat.poses, bad.poses)
    assert sat.plausibility["imu_stuck"] == IMU_N
    assert "gyro_x has held exactly 3e1 for 21 samples" in sat.proc.stderr, sat.proc.stderr


def _fix_edit(k: int, col: int, value: float, add: bool = False):
    def edit(seq: Seq) -> np.ndarray:
        lla = seq.lla.copy()
        lla[k, col] = lla[k, col] + value if add else value
        return lla
    return edit


GNSS_CASES = {
    "teleported ~1000 km and back": (_fix_edit(20, 0, 9.0, add=True), "gnss_speed_outlier"),
    "altitude 1e300": (_fix_edit(20, 2, 1e300), "gnss_out_of_range"),
    "altitude -5000 m": (_fix_edit(20, 2, -5000.0), "gnss_out_of_range"),
    "latitude 95": (_fix_edit(20, 0, 95.0), "gnss_out_of_range"),
    "longitude -200": (_fix_edit(20, 1, -200.0), "gnss_out_of_range"),
}


@pytest.mark.parametrize("case", GNSS_CASES)
def test_implausible_fixes_are_missing_fixes(binary, seq, clean, tmp_path, case):
    edit, kind = GNSS_CASES[case]
    bad = run(binary, write_stream(seq, tmp_path / "bad.mcap", lla=edit(seq)))
    ref = run(binary, write_stream(seq, tmp_path / "ref.mcap", gnss_keep=lambda k: k != 20))
    assert bad.proc.returncode == 0, bad.proc.stderr
    np.testing.assert_array_equal(bad.poses, ref.poses)
    assert bad.plausibility[kind] == bad.warnings(kind) == 1
    assert bad.summary["gnss_dropped"] == 1 and f"warning: [{kind}]" in bad.proc.stderr
    # the fix between two neighbours 0.2 s apart is interpolated: close to the clean run
    assert np.abs(bad.poses - clean.poses).max() < 0.01


def test_a_frozen_receiver_is_not_used(binary, seq, clean, tmp_path):
    """From frame 15 on every fix repeats fix 15 while the vehicle turns: fixes 16.. are not
    used (their pairs are outages), exactly as a stream whose fixes stop at frame 15; from
    the start, only the first fix is used."""
    frozen = seq.lla.copy()
    frozen[15:] = frozen[15]
    bad = run(binary, write_stream(seq, tmp_path / "frozen.mcap", lla=frozen))
    ref = run(binary, write_stream(seq, tmp_path / "upto15.mcap", gnss_keep=lambda k: k <= 15))
    assert bad.proc.returncode == 0, bad.proc.stderr
    np.testing.assert_array_equal(bad.poses, ref.poses)
    assert bad.plausibility["gnss_static"] == FRAMES - 16
    assert bad.summary["gnss_outage_pairs"] == FRAMES - 16
    assert "while the IMU shows motion" in bad.proc.stderr
    # the rule off: the frozen fixes are used (the old behaviour): zero GNSS steps, a vehicle
    # that stopped, further from the truth than the outages' held steps
    off = run(binary, tmp_path / "frozen.mcap", "--gnss-static-radius", "0")
    assert off.plausibility["gnss_static"] == 0 and off.summary["gnss_outage_pairs"] == 0
    err = lambda r: np.abs(r.poses[:, [3, 7, 11]] - clean.poses[:, [3, 7, 11]]).max()
    assert err(bad) < err(off), (err(bad), err(off))
    # frozen from the start
    first = np.repeat(seq.lla[:1], FRAMES, axis=0)
    bad = run(binary, write_stream(seq, tmp_path / "frozen0.mcap", lla=first))
    ref = run(binary, write_stream(seq, tmp_path / "first.mcap", gnss_keep=lambda k: k == 0))
    np.testing.assert_array_equal(bad.poses, ref.poses)
    assert bad.plausibility["gnss_static"] == FRAMES - 1


def test_options_move_the_limits(binary, seq, clean, tmp_path):
    tele = write_stream(seq, tmp_path / "tele.mcap", lla=_fix_edit(20, 0, 0.1, add=True)(seq))  # 11 km
    assert run(binary, tele).plausibility["gnss_speed_outlier"] == 1
    fast = run(binary, tele, "--gnss-max-speed", "1e6")
    assert fast.plausibility["gnss_speed_outlier"] == 0 and np.abs(fast.poses - clean.poses).max() > 100
    assert fast.plausibility["limits"]["gnss_max_speed_m_s"] == 1e6
    sat = write_stream(seq, tmp_path / "sat.mcap", imu=_edited(seq, slice(150, 250), 5, 30.0))
    off = run(binary, sat, "--stuck-samples", "0")
    assert off.plausibility["imu_stuck"] == 0 and off.plausibility["limits"]["stuck_samples"] == 0
    narrow = run(binary, sat, "--gyro-range", "20", "--stuck-samples", "0")
    assert narrow.plausibility["imu_out_of_range"] == 100
    accel = run(binary, write_stream(seq, tmp_path / "clean.mcap"), "--accel-range", "9")  # az ~ 9.81
    assert accel.plausibility["imu_out_of_range"] == IMU_N
    low = run(binary, tmp_path / "clean.mcap", "--gnss-altitude-range", "-10", "50")  # the sequence is at 112 m
    assert low.plausibility["gnss_out_of_range"] == FRAMES
    assert low.plausibility["limits"]["gnss_altitude_range_m"] == [-10.0, 50.0]


@pytest.mark.parametrize("args, needle", [
    (["--gyro-range", "-1"], "--gyro-range"),
    (["--gyro-range", "nan"], "--gyro-range"),
    (["--accel-range", "1e7"], "--accel-range"),
    (["--gnss-max-speed", "0"], "--gnss-max-speed"),
    (["--stuck-samples", "-3"], "--stuck-samples"),
    (["--gnss-altitude-range", "100", "10"], "altitude range"),
    (["--gnss-static-radius", "-1"], "still radius"),
])
def test_bad_limits_are_argument_errors(binary, seq, tmp_path, args, needle):
    r = run(binary, tmp_path / "none.mcap", *args)
    assert r.proc.returncode == 2, r.proc.stderr
    assert needle in r.proc.stderr, r.proc.stderr


def test_non_finite_model_output_is_contained_and_named(binary, seq, clean, tmp_path):
    """Finite weights whose products overflow (the decoder's weights at 1e29): every output
    is NaN; the poses written stay finite (zero motion), each frame is warned with the input
    of its window, and with not one finite output the run fails pointing at the weights."""
    tensors = load_file(WEIGHTS)
    with safe_open(WEIGHTS, "np") as f:
        meta = f.metadata()
    for k in [k for k in tensors if k.startswith("decoder.") and k.endswith("weight")]:
        tensors[k] = np.full_like(tensors[k], 1e29)
    hot = tmp_path / "hot.safetensors"
    save_file(tensors, hot, metadata=meta)
    r = run(binary, write_stream(seq, tmp_path / "s.mcap"), weights=hot)
    assert r.proc.returncode == 1
    assert np.isfinite(r.poses).all() and len(r.poses) == FRAMES
    assert r.plausibility["non_finite_poses_contained"] == FRAMES - 1 == r.summary["non_finite_poses"]
    assert "[non_finite_pose] frame 1 at" in r.proc.stderr
    assert "|gyro| up to" in r.proc.stderr and "GNSS fix" in r.proc.stderr
    assert "was finite and within the plausibility limits" in r.proc.stderr
    assert "poses are NaN or infinite" in r.proc.stderr and "check the weights" in r.proc.stderr


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_property_rejected_input_equals_missing_input(binary, seq, tmp_path, data):
    """Random out-of-range IMU samples (any channel, any magnitude past the range, f32
    overflow included) and teleported fixes: the poses equal those of the stream without
    them, and each is counted once."""
    rows = data.draw(st.sets(st.integers(20, IMU_N - 1), min_size=1, max_size=40), label="imu rows")
    imu = seq.imu.copy()
    for i in rows:
        c = data.draw(st.integers(0, 5), label="channel")
        limit = 160.0 if c < 3 else 35.0
        mag = data.draw(st.one_of(st.floats(limit * 1.001, 1e38), st.floats(1e39, 1e300)), label="magnitude")
        imu[i, c] = mag * data.draw(st.sampled_from([-1.0, 1.0]), label="sign")
    frames = data.draw(st.sets(st.integers(1, FRAMES - 2), max_size=3), label="teleported fixes")
    lla = seq.lla.copy()
    for k in frames:
        lla[k, data.draw(st.integers(0, 1), label="lat or lon")] += data.draw(st.floats(0.01, 20.0), label="degrees")
    tag = abs(hash((tuple(sorted(rows)), tuple(sorted(frames)))))
    bad = run(binary, write_stream(seq, tmp_path / f"p{tag}.mcap", imu=imu, lla=lla))
    ref = run(binary, write_stream(seq, tmp_path / f"r{tag}.mcap", imu_keep=lambda i: i not in rows,
                                   gnss_keep=lambda k: k not in frames))
    np.testing.assert_array_equal(bad.poses, ref.poses)
    assert bad.plausibility["imu_out_of_range"] == len(rows)
    assert bad.plausibility["gnss_speed_outlier"] == len(frames)
