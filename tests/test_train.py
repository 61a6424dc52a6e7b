"""Training driver: determinism, exact resume after a real kill, DDP over gloo, dry run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import make_kitti_sequence
from dap.train import main as train_main

REPO = Path(__file__).resolve().parents[1]
# Small but real: two training sequences, one test sequence, tiny config.
TRAIN_ARGS = ["--config", "tiny", "--train-sequences", "00", "01", "--test-sequences", "02",
              "--batch-size", "4", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("train-data")
    for i, name in enumerate(("00", "01", "02")):
        root = make_kitti_sequence(base, name, frames=50, seed=i)
    return root


def run_cli(args: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "dap.train", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / "last.pt", map_location="cpu", weights_only=True)["model"]


def test_same_seed_same_loss_curve(data_root: Path, tmp_path: Path) -> None:
    for name in ("a", "b"):
        assert train_main([*TRAIN_ARGS, "--data", str(data_root), "--epochs", "2", "--no-eval",
                           "--out", str(tmp_path / name)]) == 0
    curve_a = (tmp_path / "a" / "metrics.csv").read_text().splitlines()
    curve_b = (tmp_path / "b" / "metrics.csv").read_text().splitlines()
    strip = lambda lines: [",".join(l.split(",")[:2] + l.split(",")[3:]) for l in lines]  # drop wall time
    assert strip(curve_a) == strip(curve_b)
    assert len(curve_a) == 3  # header + 2 epochs
    assert (tmp_path / "a" / "curves.png").stat().st_size > 0
    run = json.loads((tmp_path / "a" / "run.json").read_text())
    assert run["seed"] == 0 and run["git_commit"]


def test_resume_after_kill_matches_uninterrupted_run(data_root: Path, tmp_path: Path) -> None:
    common = [*TRAIN_ARGS, "--data", str(data_root), "--epochs", "2", "--no-eval"]
    reference = run_cli([*common, "--out", str(tmp_path / "ref")])
    assert reference.returncode == 0, reference.stderr

    # A real SIGKILL in the middle of the first epoch, after some step checkpoints exist.
    killed_dir = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "dap.train", *common, "--checkpoint-every", "1",
                             "--out", str(killed_dir)], cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    step = 0
    while time.time() < deadline and proc.poll() is None:
        if (killed_dir / "last.pt").exists():
            try:
                step = torch.load(killed_dir / "last.pt", map_location="cpu", weights_only=True)["global_step"]
            except Exception:  # noqa: BLE001 - only a reader race; the writer renames atomically
                step = 0
            if step >= 2:
                break
        time.sleep(0.2)
    assert proc.poll() is None, "training finished before it could be killed; make the data larger"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert step >= 2
    # A kill mid-write may leave a temp file behind, but last.pt itself is always whole.
    assert torch.load(killed_dir / "last.pt", map_location="cpu", weights_only=True)["global_step"] >= 2

    resumed = run_cli([*TRAIN_ARGS, "--resume", str(killed_dir), "--no-eval"])
    assert resumed.returncode == 0, resumed.stderr
    ref_w, res_w = final_weights(tmp_path / "ref"), final_weights(killed_dir)
    assert ref_w.keys() == res_w.keys()
    for name in ref_w:
        torch.testing.assert_close(res_w[name], ref_w[name], rtol=0, atol=1e-6, msg=name)
    ref_rows = (tmp_path / "ref" / "metrics.csv").read_text().splitlines()
    res_rows = (killed_dir / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[3:] for r in res_rows] == [r.split(",")[3:] for r in ref_rows]


def test_ddp_two_cpu_processes_keep_identical_weights(data_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
           "-m", "dap.train", *TRAIN_ARGS, "--data", str(data_root), "--epochs", "1", "--max-steps", "3",
           "--device", "cpu", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sums = json.loads((out / "ddp_check.json").read_text())["parameter_checksums"]
    assert len(sums) == 2 and sums[0] == sums[1]
    assert torch.load(out / "last.pt", map_location="cpu", weights_only=True)["global_step"] == 3


def test_dry_run_prints_parameter_count(capsys: pytest.CaptureFixture[str]) -> None:
    assert train_main(["--config", "tiny", "--dry-run", "--batch-size", "2"]) == 0
    out = capsys.readouterr().out
    assert "parameters" in out and "pose (2, 10, 6)" in out


def test_run_ends_with_test_set_evaluation(data_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert train_main([*TRAIN_ARGS, "--data", str(data_root), "--epochs", "1", "--out", str(out)]) == 0
    summary = json.loads((out / "eval" / "metrics.json").read_text())
    assert set(summary["sequences"]) == {"02"}
    assert {"untrained", "constant_velocity"} <= set(summary)
    for name in ("02.txt", "02_tum.txt", "02.png"):
        assert (out / "eval" / name).stat().st_size > 0
    printed = capsys.readouterr().out
    assert "held-out test sequences" in printed and "constant-velocity baseline" in printed
