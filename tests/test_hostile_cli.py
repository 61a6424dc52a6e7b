"""`dap-pose` on hostile inputs (issue 12): every case ends with a one-line error naming the
problem and a non-zero exit, never a panic (exit 101), an abort (134) or a hang, and every
child's peak RSS stays under 1 GB. Each file is made here from a minimal one:

- a FIFO as --input or --weights (refused, not opened: opening would block);
- an MCAP whose camera channel has no messages (zero poses);
- weights that load but overflow in the forward pass (NaN poses: warning per frame, exit 1);
- NaN weights and absurd config sizes (`inspect` fails like `run`);
- unindexed MCAP files with a wrapping record length and a zstd decompression bomb.

The binary is target/release/dap-pose, built by the fixture as in test_stream.py (skips
without cargo unless CI=true).
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.writer import Writer
from safetensors.numpy import load_file, save_file
from safetensors import safe_open

from conftest import make_kitti_sequence
from dap.config import load_config
from dap.data.to_mcap import convert_sequence
from dap.export import random_model, save_weights

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target" / "release" / "dap-pose"
FRAMES = 14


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
def setup(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("hostile")
    weights = tmp / "model.safetensors"
    cfg = load_config("tiny")
    # raw IMU in (inertial.normalize off): one variant of the runtime
    cfg["inertial"]["normalize"] = False
    save_weights(random_model(cfg, 2), weights, "random-seed-2")
    root = make_kitti_sequence(tmp, "00", frames=FRAMES, seed=3, height=64, width=128)
    mcap_path = tmp / "seq.mcap"
    convert_sequence(root, "00", mcap_path)
    return {"tmp": tmp, "weights": weights, "root": root, "mcap": mcap_path}


_LAST_RSS = [0]
# Runs the command as its only child and prints that child's peak RSS (KiB) to stderr's
# last line: RUSAGE_CHILDREN in this process would also count other tests' children.
_RSS_WRAPPER = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
                "print('peak-rss-kib', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); "
                "sys.exit(r.returncode if r.returncode >= 0 else 128 - r.returncode)")


def dap(binary: Path, *args: object, timeout: float = 120) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-c", _RSS_WRAPPER, str(binary), *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)
    err_lines = proc.stderr.rstrip("\n").split("\n")
    if err_lines and err_lines[-1].startswith("peak-rss-kib "):
        _LAST_RSS[0] = int(err_lines[-1].split()[1]) * 1024
        proc = subprocess.CompletedProcess(proc.args, proc.returncode, proc.stdout, "\n".join(err_lines[:-1]) + "\n")
    # the wrapper maps death by signal N to exit 128 + N (134 = abort, 137 = kill)
    assert proc.returncode not in (101, 134, 137, -6, -9), f"panic/abort ({proc.returncode}):\n{proc.stderr}"
    return proc


def peak_child_rss() -> int:
    """Peak RSS (bytes) of the last dap-pose run (Linux reports KiB)."""
    return _LAST_RSS[0]


def expect_failure(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode != 0, proc.stderr
    for n in needles:
        assert n in proc.stderr + proc.stdout, f"{n!r} not in:\n{proc.stderr}"
    assert peak_child_rss() < 1 << 30


def run_args(weights: Path, inp: Path, out: Path) -> list[object]:
    return ["run", "--weights", weights, "--input", inp, "--output", out, "--quiet"]


def test_fifo_input_and_weights_are_refused(binary: Path, setup: dict[str, Path]) -> None:
    fifo = setup["tmp"] / "pipe.mcap"
    os.mkfifo(fifo)
    out = setup["tmp"] / "fifo_poses.txt"
    proc = dap(binary, *run_args(setup["weights"], fifo, out), timeout=30)
    expect_failure(proc, "pipe.mcap", "not a regular file (a FIFO, socket or device)")
    proc = dap(binary, "inspect", fifo, timeout=30)
    expect_failure(proc, "not a regular file")


def test_zero_camera_frames_is_an_error(binary: Path, setup: dict[str, Path]) -> None:
    src = setup["mcap"]
    dst = setup["tmp"] / "no_frames.mcap"
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(f_out)
        w.start(profile="ros2", library="hostile-test")
        ids: dict[int, int] = {}
        for s in summary.schemas.values():
            sid = w.register_schema(s.name, s.encoding, s.data)
            for c in summary.channels.values():
                if c.schema_id == s.id:
                    ids[c.id] = w.register_channel(c.topic, c.message_encoding, sid, c.metadata)
        camera = {c.id for c in summary.channels.values() if "camera" in c.topic}
        assert camera
        for _, channel, message in reader.iter_messages():
            if channel.id not in camera:
                w.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
        w.finish()
    out = setup["tmp"] / "no_frames_poses.txt"
    proc = dap(binary, *run_args(setup["weights"], dst, out))
    expect_failure(proc, "no poses: the input has no camera frames")


def test_overflowing_weights_give_non_finite_pose_warnings_and_exit_1(binary: Path, setup: dict[str, Path]) -> None:
    tensors = load_file(setup["weights"])
    with safe_open(setup["weights"], "np") as f:
        meta = f.metadata()
    # finite (under the 1e30 load limit), but the decoder's three layers multiply to inf
    for k in [k for k in tensors if k.startswith("decoder.") and k.endswith("weight")]:
        tensors[k] = np.full_like(tensors[k], 1e29)
    hot = setup["tmp"] / "hot.safetensors"
    save_file(tensors, hot, metadata=meta)
    out = setup["tmp"] / "hot_poses.txt"
    proc = dap(binary, *run_args(hot, setup["root"] / "sequences" / "00", out))
    expect_failure(proc, "[non_finite_pose]", "poses are NaN or infinite")
    assert out.exists() and len(out.read_text().splitlines()) == FRAMES


def test_nan_weights_and_absurd_configs_fail_inspect_and_run(binary: Path, setup: dict[str, Path]) -> None:
    tensors = load_file(setup["weights"])
    with safe_open(setup["weights"], "np") as f:
        meta = f.metadata()
    bad = dict(tensors)
    name = next(k for k in bad if k.endswith("conv.weight"))
    arr = bad[name].copy()
    arr.flat[3] = np.nan
    bad[name] = arr
    nan = setup["tmp"] / "nan.safetensors"
    save_file(bad, nan, metadata=meta)
    expect_failure(dap(binary, "inspect", nan), "FAILED", "bad values", name)
    out = setup["tmp"] / "nan_poses.txt"
    expect_failure(dap(binary, *run_args(nan, setup["mcap"], out)), "bad values", name)
    cfg = json.loads(meta["config"])
    for edit, needle in [
        (lambda c: c["visual"]["channels"].__setitem__(2, 3_000_000), "over this runtime's limit"),
        (lambda c: c.update(offset_min=-1_000_000_000, offset_max=1_000_000_000), "outside this runtime's limit"),
        (lambda c: c["visual"].__setitem__("channels", [8000] * 9), "config does not fit the weights"),
    ]:
        c = json.loads(json.dumps(cfg))
        edit(c)
        p = setup["tmp"] / "cfg.safetensors"
        save_file(tensors, p, metadata={**meta, "config": json.dumps(c)})
        expect_failure(dap(binary, "inspect", p), "FAILED", needle)
        expect_failure(dap(binary, *run_args(p, setup["mcap"], out)), needle)


def _rec(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _unindexed(records: list[bytes]) -> bytes:
    magic = b"\x89MCAP0\r\n"
    return magic + b"".join(records) + _rec(0x0F, b"\0" * 4) + _rec(0x02, b"\0" * 20) + magic


def test_hostile_unindexed_mcap_files(binary: Path, setup: dict[str, Path]) -> None:
    header = _rec(0x01, struct.pack("<I", 4) + b"ros2" + struct.pack("<I", 0))
    # a message record whose length wraps when the record prefix is added
    wrap = _unindexed([header, struct.pack("<BQ", 0x05, 2**64 - 4) + b"\0" * 30])
    # 2 GB of zeros in a zstd chunk that declares 1 MB (a decompression bomb)
    cctx = zstandard.ZstdCompressor(level=1)
    bomb_data = cctx.compress(b"\0" * (256 << 20))
    chunk_body = struct.pack("<QQQI", 0, 2**63, 1 << 20, 0) + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(bomb_data)) + bomb_data
    bomb = _unindexed([header, _rec(0x06, chunk_body)])
    out = setup["tmp"] / "mcap_poses.txt"
    for name, data, needle in [
        ("wrap.mcap", wrap, "claims 18446744073709551612 bytes"),
        ("bomb.mcap", bomb, "does not decompress to the declared 1048576 bytes"),
    ]:
        p = setup["tmp"] / name
        p.write_bytes(data)
        expect_failure(dap(binary, *run_args(setup["weights"], p, out)), name, needle)


@pytest.mark.parametrize("closed", ["stdout", "stderr"])
def test_a_closed_output_pipe_ends_quietly(binary: Path, closed: str) -> None:
    """`dap-pose inspect MODEL | head`: the reader closed the pipe; no panic, no backtrace."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # closed before the first write: every write fails with EPIPE
    try:
        args = [str(binary), "inspect", str(ROOT / "models" / "tiny-semireal.safetensors"), "--tensors"]
        if closed == "stdout":
            proc = subprocess.run(args, stdout=write_end, stderr=subprocess.PIPE, timeout=60)
            assert proc.returncode == 0 and proc.stderr == b"", proc.stderr.decode()
        else:
            # an error message to a closed stderr: the error's exit code, no panic
            proc = subprocess.run([str(binary), "inspect", "/nonexistent.safetensors"], stdout=subprocess.PIPE,
                                  stderr=write_end, timeout=60)
            assert proc.returncode == 1, proc.returncode  # the error's own exit code
            assert proc.stdout == b""
    finally:
        os.close(write_end)
