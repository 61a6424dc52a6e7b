"""Property tests (hypothesis) for the Python readers on malformed files (issue 12).

- `dap.data.kitti.load_sequence` on a valid sequence with one file (times, poses, GNSS,
  IMU .mat) replaced by generated text / bytes: it loads, or raises `KittiFormatError`
  naming that file; never another exception type.
- `dap.metrics` pose readers on generated (ragged, non-numeric, NaN, empty, binary) files:
  valid (F, 4, 4) finite poses or a ValueError naming the file; `python -m dap.metrics` on
  them exits 1 with a one-line "error: ..." message (no traceback), including for an
  empty, one-frame or NaN file.

Few examples and no deadline: each case writes files, so this stays at a few seconds.
"""

from __future__ import annotations

import io
import math
import shutil
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import make_kitti_sequence
from dap import metrics
from dap.data import kitti

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# tokens a hostile or broken text table is made of
TOKENS = st.sampled_from(["0", "1", "-2.5", "1e3", "nan", "inf", "-inf", "1e999", "x", "0x10", "", "1,2", "--", "\t", "1.0.0"])
LINE = st.lists(TOKENS, min_size=0, max_size=14).map(" ".join)
TEXT = st.lists(LINE, min_size=0, max_size=12).map("\n".join)
# a well-formed 12-number row with one token possibly replaced
ROW = st.tuples(st.lists(st.floats(-1e3, 1e3), min_size=12, max_size=12), st.integers(0, 11), TOKENS, st.booleans()).map(
    lambda t: " ".join(t[2] if (t[3] and i == t[1]) else repr(v) for i, v in enumerate(t[0])))
POSE_TEXT = st.one_of(TEXT, st.lists(ROW, min_size=0, max_size=30).map("\n".join),
                      st.binary(max_size=200).map(lambda b: b.decode("latin-1")))


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    return make_kitti_sequence(tmp_path_factory.mktemp("kitti"), "00", frames=6, height=8, width=16)


def _copy(root: Path, tmp: Path) -> Path:
    dst = tmp / "copy"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(root, dst)
    return dst


@SETTINGS
@given(which=st.sampled_from(["times", "poses", "gnss"]), text=POSE_TEXT)
def test_kitti_text_files(sequence: Path, tmp_path: Path, which: str, text: str) -> None:
    root = _copy(sequence, tmp_path)
    path = {"times": kitti.times_path(root, "00"), "poses": kitti.poses_path(root, "00"),
            "gnss": kitti.gnss_path(root, "00")}[which]
    path.write_text(text, encoding="latin-1")
    try:
        seq = kitti.load_sequence(root, "00")
    except kitti.KittiFormatError as exc:
        assert str(path) in str(exc) or str(root) in str(exc), str(exc)
        return
    assert np.isfinite(seq.times).all() and np.isfinite(seq.poses).all()


@SETTINGS
@given(data=st.one_of(st.binary(max_size=400), st.integers(0, 600).map(lambda n: b"MATLAB 5.0 MAT-file" + bytes(n))))
def test_kitti_imu_mat(sequence: Path, tmp_path: Path, data: bytes) -> None:
    root = _copy(sequence, tmp_path)
    path = kitti.imu_path(root, "00")
    original = path.read_bytes()
    # random bytes, or the real file cut / with a flipped byte
    for payload in (data, original[: len(data) % max(len(original), 1)],
                    original[:100] + bytes([original[100] ^ 0xFF]) + original[101:] if len(original) > 101 else original):
        path.write_bytes(payload)
        try:
            kitti.load_sequence(root, "00")
        except kitti.KittiFormatError as exc:
            assert str(path) in str(exc), str(exc)


def _metrics_main(*argv: str) -> tuple[int, str]:
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        code = metrics.main(list(argv))
    return code, err.getvalue()


@SETTINGS
@given(text=POSE_TEXT)
def test_pose_readers_and_cli_on_malformed_files(tmp_path: Path, text: str) -> None:
    est = tmp_path / "est.txt"
    est.write_text(text, encoding="latin-1")
    try:
        poses = metrics.read_kitti_poses(est)
    except ValueError as exc:
        assert str(est) in str(exc), str(exc)
        code, err = _metrics_main("--gt", str(est), "--est", str(est))
        assert code == 1 and err.startswith("error: ") and err.count("\n") == 1, err
        return
    assert poses.ndim == 3 and poses.shape[1:] == (4, 4) and np.isfinite(poses).all()
    code, err = _metrics_main("--gt", str(est), "--est", str(est))
    # a valid but short file: no 100 m segment, so an error (not `t_rel nan` and exit 0)
    assert code in (0, 1)
    if code == 1:
        assert err.startswith("error: ") and err.count("\n") == 1, err


@SETTINGS
@given(text=st.one_of(TEXT, st.binary(max_size=120).map(lambda b: b.decode("latin-1"))))
def test_tum_reader_on_malformed_files(tmp_path: Path, text: str) -> None:
    path = tmp_path / "est.tum"
    path.write_text(text, encoding="latin-1")
    try:
        times, poses = metrics.read_tum_poses(path)
    except ValueError as exc:
        assert str(path) in str(exc), str(exc)
        return
    assert np.isfinite(poses).all() and times.shape[0] == poses.shape[0]


def _write_rows(path: Path, rows: np.ndarray) -> Path:
    np.savetxt(path, rows.reshape(-1, 12), fmt="%.6f")
    return path


def test_metrics_cli_one_line_errors(tmp_path: Path) -> None:
    """The cases of the issue, each from a minimal file written here."""
    eye = np.eye(4)[:3].reshape(12)
    straight = np.stack([eye + np.r_[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2.0 * k] for k in range(120)])
    gt = _write_rows(tmp_path / "gt.txt", straight)
    cases = {
        "empty": ("", "no poses (empty file)"),
        "one frame": (" ".join(map(str, eye)) + "\n", "1 pose"),
        "ragged": ("1 2 3\n", "expected 12 numbers, found 3"),
        "nan": ("\n".join(" ".join(map(str, r)) for r in straight[:-1]) + "\n" + " ".join(["nan"] * 12) + "\n",
                "non-finite value"),
        "short": ("\n".join(" ".join(map(str, r)) for r in straight[:5]) + "\n", "has 120 poses"),
    }
    for name, (text, needle) in cases.items():
        est = tmp_path / f"{name.replace(' ', '_')}.txt"
        est.write_text(text)
        argv = ("--gt", str(est), "--est", str(est)) if name in ("empty", "one frame") else ("--gt", str(gt), "--est", str(est))
        code, err = _metrics_main(*argv)
        assert code == 1, (name, err)
        assert err.startswith("error: ") and err.count("\n") == 1 and needle in err, (name, err)
    # the good pair still scores
    code, err = _metrics_main("--gt", str(gt), "--est", str(gt))
    assert code == 0, err
    # library (evaluation of a diverged model): NaN poses score nan, no SVD LinAlgError
    bad = metrics.as_poses(straight).copy()
    bad[7, 0, 3] = math.nan
    res = metrics.kitti_errors(metrics.as_poses(straight), bad)
    assert math.isnan(res["ate_rmse_se3"]) and math.isnan(res["ate_rmse_sim3"])
