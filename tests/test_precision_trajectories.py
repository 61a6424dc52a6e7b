"""scripts/precision_trajectories.py: the bf16-vs-fp32 trajectory report of the deployment
binary (docs/RUNTIME.md, "bf16"), on a fabricated KITTI-layout sequence and the shipped
model. On a CPU without AVX512-BF16 the binary refuses bf16 and the script must say so
(exit 2); with it, the report must hold consistent numbers."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "precision_trajectories.py"
WEIGHTS = ROOT / "models" / "tiny-semireal.safetensors"


def cpu_has_bf16() -> bool:
    try:
        return "avx512_bf16" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


@pytest.fixture(scope="module")
def binary(dap_pose_binary: Path) -> Path:
    return dap_pose_binary


def test_report_compares_the_two_precisions(binary: Path, kitti_factory, tmp_path: Path) -> None:
    frames = 150
    root = kitti_factory("00", frames=frames, height=64, width=128)
    out = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--weights", str(WEIGHTS), "--data", str(root), "--sequences", "00",
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    if not cpu_has_bf16():
        assert proc.returncode == 2, proc.stderr
        assert "bf16 needs a CPU with AVX512-BF16" in proc.stderr
        assert not out.exists()
        return
    assert proc.returncode == 0, proc.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert row["sequence"] == "00" and row["frames"] == frames
    # Measured on Zen 4 (AVX512-BF16), shipped tiny-fusion model, this generator's seeds
    # 0 (this test) / 1 / 2: 0 / 14 / 3 of 149 choices flipped, relative poses within
    # 2.2e-4 / 5.6e-3 / 2.1e-4, t_rel change -0.02 / -2.8 / -0.04 % (the gyro + GNSS-prior
    # model before it: 0 / 3 / 3 flips, 0 / 4.8e-4 / 1.3e-3, 0 / 1.7 / 0.07 %).
    assert row["dta_pairs"] == frames - 1 and row["dta_pairs"] - 5 <= row["dta_agree"] <= row["dta_pairs"]
    for key in ("t_rel_fp32", "t_rel_bf16", "r_rel_fp32", "r_rel_bf16"):
        assert math.isfinite(row[key]) and row[key] > 0, (key, row)
    assert row["t_rel_change_rel"] == pytest.approx((row["t_rel_bf16"] - row["t_rel_fp32"]) / row["t_rel_fp32"])
    # the binary's own summary says what ran
    assert row["kernels"]["fp32"].startswith("fp32")
    assert row["kernels"]["bf16"] in ("bf16 (amx)", "bf16 (avx512_bf16)")
    # bf16 moves the poses through the learned correction and through flipped DTA choices
    assert 0 <= row["relative_pose_max_abs_diff"] < 0.01
    assert abs(row["t_rel_change_rel"]) < 0.02  # the bf16 accuracy target (docs/RUNTIME.md)
    assert "| 00 | 150 |" in proc.stdout
