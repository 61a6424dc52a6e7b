"""`dap-pose run` (the Rust stream engine) against the offline evaluator.

The evaluator (`dap.evaluate.predict_sequence`, PyTorch, stride-1 windows: the first window's
N poses, then each window's newest) and the binary run the same random-weight tiny export
(`dap.export.save_weights`, reloaded with `load_exported`) on the same fabricated sequences:
as MCAP recordings (`dap.data.to_mcap`, with and without an IMU delay) and as the KITTI
folder itself. Relative poses per pair and the composed trajectories (aligned at frame 0)
agree within 1e-4, and the per-frame DTA shifts are identical (argmax mode) except where the
PyTorch similarities of the best and second-best valid candidate are within 1e-6 of each
other (random weights give nearly flat similarities, margins of 1e-6..1e-5 are common;
float noise may flip a closer tie: at most 2 such flips are accepted, and the poses must
match there too). Also: outages, resized input, no GNSS, outputs (TUM, PoseStamped MCAP read
with mcap_ros2, JSON lines, summary), robust offset mode and argument errors.

The binary is target/release/dap-pose (scripts/setup_env.sh builds it; the fixture runs
`cargo build --release -p dap-pose` so that it is current, and skips without cargo unless
CI=true).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_kitti_sequence
from dap import geometry
from dap.config import load_config, n_candidates
from dap.data.kitti import load_sequence
from dap.data.to_mcap import convert_sequence
from dap.data.windows import WindowDataset
from dap.evaluate import predict_sequence
from dap.export import load_exported
from dap.golden import random_model
from dap.weights import save_weights

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "release" / "dap-pose"
TOL = 1e-4
TIE = 1e-6
FRAMES = 36
# Random tiny weights (seed 2, like every seed tried: 0-5) pick the range's upper edge +30 on
# 32 of the 35 pairs of the delayed fabricated stream (3, 14 and 24 on the others): the
# candidates that need the most IMU look-ahead, so the look-ahead and the masks at the
# sequence end matter. That the shipped model finds a real delay is tests/test_offset_recovery.py.
MODEL_SEED = 2


@pytest.fixture(scope="module")
def binary() -> Path:
    cargo = shutil.which("cargo")
    if cargo is None:
        if os.environ.get("CI") == "true" or not BIN.exists():
            pytest.fail("cargo not found") if os.environ.get("CI") == "true" else pytest.skip("no cargo, no binary")
        return BIN
    subprocess.run([cargo, "build", "--release", "-p", "dap-pose", "--quiet"], cwd=ROOT, check=True)
    return BIN


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, torch.nn.Module, dict]:
    path = tmp_path_factory.mktemp("model") / "model.safetensors"
    save_weights(random_model(load_config("tiny"), MODEL_SEED), path, f"random-seed-{MODEL_SEED}")
    model, cfg = load_exported(path)
    return path, model.eval(), cfg


def make_sequence(tmp: Path, name: str, uniform: bool, **kwargs) -> Path:
    """A fabricated sequence at the tiny config's 64x128; `uniform` replaces the jittered
    ~10 Hz clock by exact 0.1 s steps (so that a delay in seconds is a whole number of
    grid samples for the trainer and the converter alike)."""
    kwargs.setdefault("height", 64)
    kwargs.setdefault("width", 128)
    root = make_kitti_sequence(tmp, name, frames=FRAMES, seed=kwargs.pop("seed", 3), **kwargs)
    if uniform:
        np.savetxt(root / "sequences" / name / "times.txt", np.arange(FRAMES) * 0.1, fmt="%.6e")
    return root


def emitted_margins(pred: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per emitted pair and DTA head: how far the choice led the runner-up (the evaluator's
    selection_margins; inf where the head is absent, so every difference there fails)."""
    pairs = len(pred["relative"])
    return {f"shift_{b}": pred.get(f"margin_{b}", np.full(pairs, np.inf)) for b in ("v", "g")}


def run(binary: Path, *args, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(binary), "run", *map(str, args)], capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"dap-pose run failed ({proc.returncode}):\n{proc.stderr}")
    return proc


def read_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def compare(tmp: Path, records: list[dict], poses_txt: Path, pred: dict, margins: dict, seq) -> None:
    assert [r["frame"] for r in records] == list(range(len(seq.poses)))
    rel = np.array([r["relative"] for r in records[1:]])
    assert rel.shape == pred["relative"].shape
    np.testing.assert_allclose(rel, pred["relative"], atol=TOL, rtol=0)
    for key in ("shift_v", "shift_g"):
        got = np.array([r[key] for r in records[1:]], dtype=np.float64)
        differ = (got != pred[key]) & ~(np.isnan(got) & np.isnan(pred[key]))  # NaN: no such head
        ties = margins[key] < TIE
        assert not (differ & ~ties).any(), f"{key} differs at pairs {np.where(differ & ~ties)[0]}"
        assert differ.sum() <= 2, f"{key}: {differ.sum()} near ties flipped"
    # the trajectory: KITTI file of the stream, aligned at frame 0 to the evaluator's start
    stream = geometry.poses_from_kitti_rows(np.loadtxt(poses_txt, ndmin=2))
    np.testing.assert_allclose(stream[0], np.eye(4), atol=0)
    aligned = pred["poses"][0] @ stream
    np.testing.assert_allclose(aligned, pred["poses"], atol=TOL, rtol=0)


@pytest.mark.parametrize(
    "uniform, delay_s",
    [(False, 0.0), (True, 0.1), (True, -0.07), (True, 0.25)],
    ids=["jittered-clock", "delay+100ms", "delay-70ms", "delay+250ms"],
)
def test_mcap_matches_evaluator(binary, tiny, tmp_path, uniform, delay_s):
    weights, model, cfg = tiny
    root = make_sequence(tmp_path, "00", uniform, gnss_outages=[5, 6, 20])
    seq = load_sequence(root, "00")
    delay = int(round(delay_s * 100))
    pred = predict_sequence(model, seq, cfg, delay=delay, progress=False)
    margins = emitted_margins(pred)
    rec = tmp_path / "seq.mcap"
    convert_sequence(root, "00", rec, imu_delay=delay_s)
    poses, log = tmp_path / "poses.txt", tmp_path / "frames.jsonl"
    run(binary, "--weights", weights, "--input", rec, "--output", poses, "--log", log, "--quiet", "--threads", 1)
    records = read_log(log)
    compare(tmp_path, records, poses, pred, margins, seq)
    # GNSS outages at frames 5, 6, 20 -> pairs ending at frames 5, 6, 7, 20, 21 get zeros
    assert [r["frame"] for r in records[1:] if not r["gnss_valid"]] == [5, 6, 7, 20, 21]


def test_kitti_folder_matches_evaluator(binary, tiny, tmp_path):
    weights, model, cfg = tiny
    root = make_sequence(tmp_path, "04", True, gnss_outages=[11])
    seq = load_sequence(root, "04")
    pred = predict_sequence(model, seq, cfg, delay=5, progress=False)
    margins = emitted_margins(pred)
    poses, log = tmp_path / "poses.txt", tmp_path / "frames.jsonl"
    # ROOT + --sequence, IMU delayed by 50 ms on the way in
    run(binary, "--weights", weights, "--input", root, "--sequence", "04", "--imu-delay", "0.05",
        "--output", poses, "--log", log, "--quiet")
    compare(tmp_path, read_log(log), poses, pred, margins, seq)
    # ROOT/sequences/XX works too and gives the same bytes
    poses2 = tmp_path / "poses2.txt"
    run(binary, "--weights", weights, "--input", root / "sequences" / "04", "--imu-delay", "0.05", "--output", poses2, "--quiet")
    assert poses2.read_bytes() == poses.read_bytes()


def test_larger_images_are_resized_like_the_trainer(binary, tiny, tmp_path):
    weights, model, cfg = tiny
    root = make_sequence(tmp_path, "00", False, height=128, width=256)  # 2x the model input
    seq = load_sequence(root, "00")
    pred = predict_sequence(model, seq, cfg, delay=0, progress=False)
    margins = emitted_margins(pred)
    rec = tmp_path / "raw.mcap"
    convert_sequence(root, "00", rec, image_format="raw", compression="lz4")
    poses, log = tmp_path / "poses.txt", tmp_path / "frames.jsonl"
    run(binary, "--weights", weights, "--input", rec, "--output", poses, "--log", log, "--quiet")
    compare(tmp_path, read_log(log), poses, pred, margins, seq)


def test_smaller_images_are_an_error(binary, tiny, tmp_path):
    weights, _, _ = tiny
    root = make_sequence(tmp_path, "00", False, height=32, width=64)
    proc = run(binary, "--weights", weights, "--input", root / "sequences" / "00", "--output", tmp_path / "p.txt",
               "--quiet", check=False)
    assert proc.returncode == 1
    assert "32x64" in proc.stderr and "64x128" in proc.stderr, proc.stderr


def test_no_gnss_needs_allow_no_gnss(binary, tiny, tmp_path):
    weights, model, cfg = tiny
    root = make_sequence(tmp_path, "00", False, with_gnss=False)
    seq = load_sequence(root, "00")
    rec = tmp_path / "nognss.mcap"
    convert_sequence(root, "00", rec)
    proc = run(binary, "--weights", weights, "--input", rec, "--output", tmp_path / "p.txt", "--quiet", check=False)
    assert proc.returncode == 1 and "--allow-no-gnss" in proc.stderr, proc.stderr
    # with it: zeros, as the trainer feeds a sequence without gnss/
    pred = predict_sequence(model, seq, cfg, delay=0, progress=False)
    margins = emitted_margins(pred)
    poses, log = tmp_path / "poses.txt", tmp_path / "frames.jsonl"
    proc = run(binary, "--weights", weights, "--input", rec, "--allow-no-gnss", "--output", poses, "--log", log, "--quiet")
    assert "zeros" in proc.stderr
    records = read_log(log)
    compare(tmp_path, records, poses, pred, margins, seq)
    assert not any(r["gnss_valid"] for r in records)


def test_outputs_tum_pose_mcap_log_summary(binary, tiny, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    weights, _, _ = tiny
    root = make_sequence(tmp_path, "00", True)
    rec = tmp_path / "seq.mcap"
    convert_sequence(root, "00", rec, imu_delay=0.03)
    tum, kitti, log, pmcap, summ = (tmp_path / n for n in ("p_tum.txt", "p.txt", "f.jsonl", "poses.mcap", "s.json"))
    run(binary, "--weights", weights, "--input", rec, "--output", tum, "--format", "tum", "--log", log,
        "--pose-mcap", pmcap, "--frame-id", "odom", "--summary-json", summ, "--quiet")
    run(binary, "--weights", weights, "--input", rec, "--output", kitti, "--quiet")
    records = read_log(log)
    base_ns = 1_600_000_000 * 10**9
    # TUM: seconds with the recording's stamps, same poses as the KITTI file
    data = np.loadtxt(tum, comments="#")
    assert tum.read_text().startswith("# timestamp tx ty tz qx qy qz qw\n")
    assert data.shape == (FRAMES, 8)
    np.testing.assert_allclose(data[:, 0] - 1.6e9, np.arange(FRAMES) * 0.1, atol=1e-6)
    kpos = geometry.poses_from_kitti_rows(np.loadtxt(kitti))
    np.testing.assert_allclose(data[:, 1:4], kpos[:, :3, 3], atol=1e-9)
    assert (data[:, 7] >= 0).all()
    # PoseStamped MCAP, decoded by the official ROS 2 decoder
    with open(pmcap, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        msgs = list(reader.iter_decoded_messages())
    assert len(msgs) == FRAMES
    for (schema, channel, message, pose), r in zip(msgs, records):
        assert schema.name == "geometry_msgs/msg/PoseStamped" and channel.topic == "/dap/pose"
        assert pose.header.frame_id == "odom"
        assert pose.header.stamp.sec * 10**9 + pose.header.stamp.nanosec == r["stamp_ns"] == message.log_time
        p, q = pose.pose.position, pose.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], r["t"], atol=1e-12)
        np.testing.assert_allclose([q.x, q.y, q.z, q.w], r["q"], atol=1e-12)
    # JSON lines: every field per frame; shifts in samples and seconds
    first, last = records[0], records[-1]
    assert first["relative"] is None and first["stamp_ns"] == base_ns
    for key in ("pose", "t", "q", "relative", "shift_v", "shift_g", "shift_v_s", "shift_g_s", "robust_v", "robust_g",
                "robust_v_s", "robust_g_s", "selected_v", "selected_g", "gnss_valid", "valid_candidates", "timings_ms"):
        assert key in last, key
    assert last["shift_v_s"] == pytest.approx(last["shift_v"] * 0.01)
    assert set(last["timings_ms"]) == {"decode", "visual", "inertial", "dta_v", "gnss", "bcf", "decoder", "total"}
    summary = json.loads(summ.read_text())
    assert summary["frames_in"] == FRAMES and summary["poses"] == FRAMES
    assert summary["latency_ms"]["frames"] == FRAMES - cfg_seq_len(weights) + 1
    assert summary["latency_ms"]["p99"] >= summary["latency_ms"]["mean"] > 0
    assert summary["offset_robust_v_ms"] == pytest.approx(10 * last["robust_v"])
    assert all(v == 0 for v in summary["warnings"].values())


def cfg_seq_len(weights: Path) -> int:
    return load_exported(weights)[1]["seq_len"]


def test_robust_mode_uses_the_running_median(binary, tiny, tmp_path):
    weights, _, _ = tiny
    root = make_sequence(tmp_path, "00", True)
    rec = tmp_path / "seq.mcap"
    convert_sequence(root, "00", rec, imu_delay=0.04)
    log = tmp_path / "f.jsonl"
    run(binary, "--weights", weights, "--input", rec, "--output", tmp_path / "p.txt", "--log", log,
        "--offset-mode", "robust", "--offset-window", "9", "--quiet")
    records = read_log(log)[1:]
    shifts = [r["shift_v"] for r in records]
    every_candidate = n_candidates(load_exported(weights)[1])
    checked = 0
    for i, r in enumerate(records):
        med = float(np.median(shifts[max(0, i - 8): i + 1]))
        assert r["robust_v"] == med
        assert r["robust_v_s"] == pytest.approx(med * 0.01)
        # the candidate used is the one nearest to the median (when every candidate is valid)
        if r["valid_candidates"] == every_candidate:
            assert abs(r["selected_v"] - med) <= 0.5
            checked += 1
    assert checked >= len(records) // 2, (checked, len(records))


def test_argument_errors(binary, tiny, tmp_path):
    weights, _, _ = tiny
    root = make_sequence(tmp_path, "00", True)
    rec = tmp_path / "seq.mcap"
    convert_sequence(root, "00", rec)
    out = tmp_path / "p.txt"
    cases = [
        (["--input", rec, "--imu-delay", "0.1"], "KITTI folder"),
        (["--input", root], "--sequence"),
        (["--input", rec, "--image-topic", "/nope"], "/nope"),
        (["--input", tmp_path / "missing.mcap"], "missing.mcap"),
        (["--input", rec, "--threads", "0"], "--threads"),
    ]
    for extra, needle in cases:
        proc = run(binary, "--weights", weights, "--output", out, "--quiet", *extra, check=False)
        assert proc.returncode == 1, (extra, proc.stderr)
        assert needle in proc.stderr, (extra, proc.stderr)
    proc = run(binary, "--weights", tmp_path / "none.safetensors", "--input", rec, "--output", out, check=False)
    assert proc.returncode == 1 and "none.safetensors" in proc.stderr
