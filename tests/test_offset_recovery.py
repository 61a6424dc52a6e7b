"""The headline feature on the shipped model: it finds an injected IMU delay by itself.

A semi-real sequence (the real KITTI 07 trajectory and 100 Hz IMU, rendered images,
simulated GNSS; 07 is a test sequence, never trained on) is delayed by -0.1 s and +0.1 s;
the stream estimate of the offset after 30 s must sit within 2 samples of the injected
delay plus the data's own lag (measured from the ground truth), in the evaluator and in
`dap-pose run` on the MCAP stream. Needs the KITTI ground truth + IMU
(../shared/kitti or $DAP_KITTI_ROOT): skipped, saying where it looked, without it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import SHARED_KITTI
from dap.baselines import measure_imu_lag
from dap.data.kitti import load_sequence
from dap.evaluate import evaluate_sequences
from dap.export import load_exported

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "models" / "tiny-semireal.safetensors"
FRAMES = 360  # 35 s: the 30 s estimate plus margin
DELAYS_S = (-0.1, 0.1)
TOLERANCE = 2  # samples (10 ms each)


@pytest.fixture(scope="module")
def semireal_07(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not (SHARED_KITTI / "imus" / "07.mat").is_file():
        pytest.skip(f"real KITTI ground truth + IMU: {SHARED_KITTI / 'imus' / '07.mat'} not present")
    out = tmp_path_factory.mktemp("semireal")
    subprocess.run([sys.executable, "-m", "dap.data.generate", "--from-kitti", str(SHARED_KITTI), "--sequences", "07",
                    "--max-frames", str(FRAMES), "--out", str(out), "--quiet"], check=True, cwd=ROOT)
    return out


@pytest.mark.parametrize("delay_s", DELAYS_S)
def test_the_shipped_model_recovers_the_delay_in_the_evaluator(semireal_07: Path, delay_s: float) -> None:
    model, cfg = load_exported(WEIGHTS)
    seq = load_sequence(semireal_07, "07")
    delay = round(delay_s * 100)
    lag = measure_imu_lag(seq)
    assert 3 <= lag <= 9, lag  # the deep-VIO KITTI IMU files lag their poses by ~6 samples
    row = evaluate_sequences(model, [seq], cfg, delay=delay, progress=False)["sequences"]["07"]
    assert abs(row["shift_v_stream_30s"] - (delay + lag)) <= TOLERANCE, (row["shift_v_stream_30s"], delay, lag)


@pytest.fixture(scope="module")
def binary(dap_pose_binary: Path) -> Path:
    return dap_pose_binary


@pytest.mark.parametrize("delay_s", DELAYS_S)
def test_dap_pose_run_recovers_the_delay_on_the_stream(semireal_07: Path, binary: Path, tmp_path: Path,
                                                       delay_s: float) -> None:
    seq = load_sequence(semireal_07, "07")
    want = round(delay_s * 100) + measure_imu_lag(seq)
    stream = tmp_path / "07.mcap"
    subprocess.run([sys.executable, "-m", "dap.data.to_mcap", "--sequence", str(semireal_07), "07", "--imu-delay",
                    str(delay_s), "--out", str(stream)], check=True, cwd=ROOT)
    log = tmp_path / "frames.jsonl"
    subprocess.run([str(binary), "run", "--weights", str(WEIGHTS), "--input", str(stream), "--output",
                    str(tmp_path / "poses.txt"), "--log", str(log), "--quiet"], check=True, timeout=600)
    records = [json.loads(line) for line in log.read_text().splitlines()]
    t0 = records[0]["stamp_ns"]
    after_30s = next(r for r in records if r["stamp_ns"] - t0 >= 30 * 10**9 and r["robust_v"] is not None)
    # The running median of the per-frame estimates (what the summary reports) after 30 s.
    assert abs(after_30s["robust_v"] - want) <= TOLERANCE, (after_30s["robust_v"], want)
    summary_shifts = np.array([r["shift_v"] for r in records[1:]], dtype=np.float64)
    assert np.isfinite(summary_shifts).all()
