"""Every `python -m dap.<command>` ends an error of the input in one line (issue 21, item 4).

- dap.cli: what is reported in one line (the project's ValueErrors, UserError, path OSErrors)
  and what keeps its traceback (other types, numpy's LinAlgError); `--debug` re-raises.
- Each command, run as a subprocess on a missing path: exit 1, one line `error: ...` on
  stderr, no "Traceback"; with --debug the traceback (a few commands as subprocesses, all
  in-process).
- The known cases: dap.evaluate on a 1e300 rad/s gyro sample; dap.train --data without a
  split on a set that lacks the KITTI sequences; dap.data.import_kitti on stamps in 2300 /
  0001, a non-UTF-8 packet, lat 95, wx 1e300 (one line naming the input file and packet,
  nothing left in or beside the output); dap.metrics on rotation blocks that are not
  rotations. Hypothesis for the stamp parser, the OXTS packet values and the rotation check.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import importlib
import io
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.io import loadmat, savemat
from scipy.spatial.transform import Rotation

from conftest import make_kitti_sequence
from dap import cli, metrics
from dap.data import import_kitti as ik
from dap.data import kitti
from test_import_kitti import write_downloads

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "python" / "dap"
FIXTURE_WEIGHTS = ROOT / "tests" / "fixtures" / "model_tiny_vig.safetensors"
COMMANDS = ("dap.train", "dap.evaluate", "dap.export", "dap.experiments", "dap.eskf", "dap.metrics",
            "dap.data.generate", "dap.data.to_mcap", "dap.data.import_kitti", "dap.data.combine")
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def command_modules() -> set[str]:
    """The modules of python/dap with an `if __name__ == "__main__":` block."""
    found = set()
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        if any(isinstance(n, ast.If) and "__main__" in ast.unparse(n.test) for n in tree.body):
            found.add(".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts))
    return found


def run(*args: object, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *map(str, args)], capture_output=True, text=True, timeout=300,
                          cwd=cwd, env={**os.environ, "PYTHONWARNINGS": "ignore"})


def one_line(stderr: str, *needles: str) -> str:
    assert "Traceback" not in stderr, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def expect_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    assert proc.returncode == cli.EXIT_ERROR, (proc.returncode, proc.stderr)
    return one_line(proc.stderr, *needles)


def call_main(module: str, argv: list[str]) -> tuple[int, str]:
    """The command's main in-process: (exit code, stderr)."""
    main = importlib.import_module(module).main
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    return code, err.getvalue()


# -- dap.cli ------------------------------------------------------------------------------


def _wrapped(exc: BaseException | None):
    @cli.command
    def main(argv: list[str] | None = None) -> int:
        parser = cli.add_debug_flag(argparse.ArgumentParser())
        parser.parse_args(argv)
        if exc is not None:
            raise exc
        return 0

    return main


@pytest.mark.parametrize("exc, text", [
    (ValueError("bad.txt:3: not a number"), "error: bad.txt:3: not a number"),
    (kitti.KittiFormatError("x/times.txt: missing times file"), "error: x/times.txt: missing times file"),
    (cli.UserError("--data d: no such directory\n(second line)"), "error: --data d: no such directory (second line)"),
    (FileNotFoundError(2, "No such file or directory", "/no/file"), "error: /no/file: No such file or directory"),
    (NotADirectoryError(20, "Not a directory", "/a/file/x"), "error: /a/file/x: Not a directory"),
])
def test_input_errors_are_one_line(exc, text, capsys):
    assert _wrapped(exc)([]) == cli.EXIT_ERROR
    assert capsys.readouterr().err == text + "\n"
    with pytest.raises(type(exc)):
        _wrapped(exc)(["--debug"])
    with pytest.raises(type(exc)):
        _wrapped(exc)(["--deb"])  # argparse's abbreviations reach the same action


@pytest.mark.parametrize("exc", [TypeError("bug"), KeyError("bug"), RuntimeError("bug"), OverflowError("bug"),
                                 np.linalg.LinAlgError("SVD did not converge"), OSError(28, "No space left")])
def test_bugs_keep_their_traceback(exc):
    with pytest.raises(type(exc)):
        _wrapped(exc)([])


def test_the_debug_flag_is_per_call(capsys):
    with pytest.raises(ValueError):
        _wrapped(ValueError("x"))(["--debug"])
    assert _wrapped(ValueError("x"))([]) == cli.EXIT_ERROR  # the earlier --debug does not stick
    assert _wrapped(None)([]) == 0
    with pytest.raises(SystemExit) as info:  # usage errors stay argparse's (exit 2)
        _wrapped(None)(["--nope"])
    assert info.value.code == 2


def test_every_command_uses_the_helper_and_has_debug():
    assert command_modules() == set(COMMANDS), "a new `python -m` command: add it here and wrap its main"
    for module in COMMANDS:
        main = importlib.import_module(module).main
        assert getattr(main, "__wrapped__", None) is not None, f"{module}.main is not wrapped by dap.cli.command"
        out = io.StringIO()
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
            main(["--help"])
        assert "--debug" in out.getvalue(), module


# -- every command on a missing path ------------------------------------------------------

MISSING_CASES = {
    "dap.train": (["--data", "{nope}"], "--data {nope}: no such directory"),
    "dap.evaluate": (["--weights", "{nope}", "--data", "{tmp}"], "weights file not found: {nope}"),
    "dap.export": (["--checkpoint", "{nope}", "--out", "{tmp}/o"], "{nope}: checkpoint not found"),
    "dap.experiments": (["--data", "{nope}", "--out", "{tmp}/exp"], "--data {nope}: no sequence 00"),
    "dap.eskf": (["--data", "{nope}"], "{nope}/sequences/05/times.txt: missing times file"),
    "dap.metrics": (["--gt", "{nope}", "--est", "{nope}"], "{nope}: cannot read"),
    "dap.data.generate": (["--from-kitti", "{nope}", "--out", "{tmp}/g"], "--from-kitti {nope}: no sequence"),
    "dap.data.to_mcap": (["--sequence", "{nope}", "00", "--out", "{tmp}/x.mcap"], "{nope}/sequences/00/times.txt"),
    "dap.data.import_kitti": (["--odometry", "{nope}", "--raw", "{nope}", "--out", "{tmp}/k"],
                              "no poses/XX.txt for sequences 00-10 under {nope}"),
    "dap.data.combine": (["--out", "{tmp}/c", "{nope}"], "{nope}/sequences: no sequences directory"),
}


def _fill(items: list[str], tmp: Path) -> list[str]:
    return [s.format(nope=tmp / "nope", tmp=tmp) for s in items]


@pytest.mark.parametrize("module", COMMANDS)
def test_each_command_on_a_missing_path(module, tmp_path):
    argv, needle = MISSING_CASES[module]
    expect_error(run(module, *_fill(argv, tmp_path), cwd=tmp_path), *_fill([needle], tmp_path))
    # --debug: the same error, raised with its traceback (in-process here; subprocesses below)
    with contextlib.redirect_stdout(io.StringIO()), pytest.raises(Exception) as info:
        importlib.import_module(module).main([*_fill(argv, tmp_path), "--debug"])
    assert cli.is_input_error(info.value) and _fill([needle], tmp_path)[0] in str(info.value)


@pytest.mark.parametrize("module, exception", [("dap.train", "dap.cli.UserError"),
                                               ("dap.evaluate", "dap.export.ExportError"),
                                               ("dap.data.import_kitti", "dap.cli.UserError")])
def test_debug_shows_the_traceback(module, exception, tmp_path):
    argv, needle = MISSING_CASES[module]
    proc = run(module, *_fill(argv, tmp_path), "--debug", cwd=tmp_path)
    assert proc.returncode == 1 and "Traceback (most recent call last)" in proc.stderr, proc.stderr
    assert f"{exception}: {_fill([needle], tmp_path)[0]}" in proc.stderr, proc.stderr


# -- dap.evaluate on an absurd IMU sample ---------------------------------------------------


def test_evaluate_names_an_absurd_gyro_sample(tmp_path):
    root = make_kitti_sequence(tmp_path, "00", frames=8, height=8, width=16)
    mat = loadmat(kitti.imu_path(root, "00"))[kitti.IMU_KEY]
    mat[30, 3] = 1e300  # was: numpy LinAlgError "SVD did not converge" from the pose writer
    savemat(kitti.imu_path(root, "00"), {kitti.IMU_KEY: mat})
    proc = run("dap.evaluate", "--weights", FIXTURE_WEIGHTS, "--data", root, "--sequences", "00", "--out",
               tmp_path / "eval", "--quiet", cwd=tmp_path)
    expect_error(proc, f"{kitti.imu_path(root, '00')}: IMU value 1e+300 rad/s at row 31 (channel wx)")
    mat[30, 3], mat[5, 1] = 0.0, -2e4  # and an accelerometer
    savemat(kitti.imu_path(root, "00"), {kitti.IMU_KEY: mat})
    with pytest.raises(kitti.KittiFormatError, match=r"IMU value -20000 m/s\^2 at row 6 \(channel ay\)"):
        kitti.load_sequence(root, "00")


def test_loader_refuses_coordinates_off_the_globe(tmp_path):
    root = make_kitti_sequence(tmp_path, "00", frames=5, height=8, width=16)
    path = kitti.gnss_path(root, "00")
    lines = path.read_text().splitlines()
    for bad, message in (("95 8.4 110", r":3: latitude 95 is outside \[-90, 90\]"),
                         ("49 -181 110", r":3: longitude -181 is outside \[-180, 180\]"),
                         ("49 8.4 1e300", r":3: altitude 1e\+300 is outside"),
                         ("95 8.4 110 1 0.5 1", r":3: latitude 95 is outside")):
        path.write_text("\n".join((lines[:2] + [bad] + lines[3:]) if len(bad.split()) == 3 else
                                  [ln + " 1 0.5 1" for ln in lines[:2]] + [bad]
                                  + [ln + " 1 0.5 1" for ln in lines[3:]]) + "\n")
        with pytest.raises(kitti.KittiFormatError, match=message):
            kitti.load_sequence(root, "00")


# -- dap.train --data without a split ---------------------------------------------------------


def _sequences(root: Path, *names: str) -> Path:
    for name in names:
        kitti.sequence_dir(root, name).mkdir(parents=True, exist_ok=True)
        kitti.times_path(root, name).write_text("0\n0.1\n")
    return root


def _split(argv: list[str]) -> tuple[argparse.Namespace, str]:
    from dap.train import build_parser, choose_split

    args = build_parser().parse_args(argv)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        choose_split(args)
    return args, err.getvalue()


def test_train_split_from_what_the_data_set_has(tmp_path):
    from dap.train import KITTI_TEST, KITTI_TRAIN

    full = _sequences(tmp_path / "full", *KITTI_TRAIN, *KITTI_TEST, "03")
    args, note = _split(["--data", str(full)])
    assert (args.train_sequences, args.test_sequences, note) == (KITTI_TRAIN, KITTI_TEST, "")
    part = _sequences(tmp_path / "part", "00", "02", "05")
    args, note = _split(["--data", str(part)])
    assert (args.train_sequences, args.test_sequences) == (["00", "02"], ["05"])
    assert note.startswith(f"note: --data {part} lacks KITTI sequence(s) 01 04 06 08 09 07 10: training on 00 02, "
                           "testing on 05") and note.count("\n") == 1
    generated = _sequences(tmp_path / "gen", "00", "01")
    with pytest.raises(cli.UserError, match=r"has none of the KITTI test sequences 05 07 10 \(it has 00 01\); "
                                            r"pass the split, e.g. --train-sequences 00 --test-sequences 01"):
        _split(["--data", str(generated)])
    with pytest.raises(cli.UserError, match=r"--test-sequences: --data .* has no sequence 07 \(it has 00 01\)"):
        _split(["--data", str(generated), "--train-sequences", "00", "--test-sequences", "07"])
    args, note = _split(["--data", str(generated), "--train-sequences", "00", "--test-sequences", "01"])
    assert (args.train_sequences, args.test_sequences, note) == (["00"], ["01"], "")
    (tmp_path / "empty").mkdir()
    with pytest.raises(kitti.KittiFormatError, match="no sequences directory"):
        _split(["--data", str(tmp_path / "empty")])
    # the command: one line, exit 1 (was: KittiFormatError traceback on sequences/02/times.txt)
    expect_error(run("dap.train", "--data", generated, cwd=tmp_path), "--train-sequences 00 --test-sequences 01")


def test_train_split_one_side_given(tmp_path):
    part = _sequences(tmp_path / "part", "00", "02", "05", "07")
    args, _ = _split(["--data", str(part), "--train-sequences", "05"])
    assert (args.train_sequences, args.test_sequences) == (["05"], ["07"])
    args, _ = _split(["--data", str(part), "--test-sequences", "00"])
    assert (args.train_sequences, args.test_sequences) == (["02"], ["00"])
    with pytest.raises(cli.UserError, match="none of the KITTI test sequences"):
        _split(["--data", str(_sequences(tmp_path / "one", "05")), "--train-sequences", "05"])


# -- dap.data.import_kitti ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def downloads(tmp_path_factory):
    return write_downloads(tmp_path_factory.mktemp("downloads"), image_size=None)


def _oxts(d) -> Path:
    return d.raw / "2011_09_30" / f"{d.drive}_extract" / "oxts"


def _cam_stamps(d) -> Path:
    return d.raw / "2011_09_30" / f"{d.drive}_sync" / "image_02" / "timestamps.txt"


@contextlib.contextmanager
def altered(path: Path, data: bytes):
    original = path.read_bytes()
    path.write_bytes(data)
    try:
        yield path
    finally:
        path.write_bytes(original)


def _year(path: Path, year: str) -> bytes:
    lines = path.read_text().splitlines()
    lines[5] = year + lines[5][4:]
    return ("\n".join(lines) + "\n").encode()


def _field(packet: Path, name: str, text: str) -> bytes:
    fields = packet.read_text().split()
    fields[ik.OXTS_FIELDS.index(name)] = text
    return (" ".join(fields) + "\n").encode()


def _import_drive(d, out: Path) -> tuple[int, str]:
    return call_main("dap.data.import_kitti", ["--drive", d.drive, "--raw", str(d.raw), "--out", str(out),
                                               "--images", "none"])


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".import-" in p.name)


def test_import_one_line_errors_name_the_input(downloads, tmp_path):
    d = downloads
    packet = _oxts(d) / "data" / "0000000042.txt"
    cases = [
        (_oxts(d) / "timestamps.txt", lambda p: _year(p, "2300"), ":6: year 2300 is outside 1970-2199"),
        (_oxts(d) / "timestamps.txt", lambda p: _year(p, "0001"), ":6: year 1 is outside 1970-2199"),
        (_cam_stamps(d), lambda p: _year(p, "2300"), "image_02/timestamps.txt:6: year 2300 is outside"),
        (packet, lambda p: b"\xff\xfe" + p.read_bytes(), "0000000042.txt:1: OXTS packet is not text (byte 0"),
        (packet, lambda p: _field(p, "lat", "95"), "0000000042.txt: lat = 95 is outside [-90, 90] (packet 42, line 43"),
        (packet, lambda p: _field(p, "wx", "1e300"), "0000000042.txt: wx = 1e+300 is outside [-100, 100] (packet 42"),
        (packet, lambda p: _field(p, "yaw", "-40"), "0000000042.txt: yaw = -40 is outside"),
    ]
    for i, (path, change, needle) in enumerate(cases):
        out = tmp_path / f"out{i}"
        with altered(path, change(path)):
            code, err = _import_drive(d, out)
        assert code == cli.EXIT_ERROR, err
        one_line(err, str(path) + needle if needle.startswith(":") else needle)
        assert not out.exists() and _leftovers(tmp_path) == [], (needle, list(tmp_path.iterdir()))
    # the same as a subprocess: no traceback (was OverflowError), and with --debug the traceback
    with altered(_oxts(d) / "timestamps.txt", _year(_oxts(d) / "timestamps.txt", "2300")):
        argv = ["--drive", d.drive, "--raw", d.raw, "--out", tmp_path / "o", "--images", "none"]
        expect_error(run("dap.data.import_kitti", *argv, cwd=tmp_path), "year 2300")
        proc = run("dap.data.import_kitti", *argv, "--debug", cwd=tmp_path)
        assert "Traceback" in proc.stderr and "KittiImportError" in proc.stderr, proc.stderr


def test_import_stages_next_to_the_output_and_moves_on_success(downloads, tmp_path, monkeypatch):
    d = downloads
    out = tmp_path / "data"
    assert ik.import_drive(d.drive, d.raw, out, name="first", images="none")["frames"] == 30
    assert _leftovers(tmp_path) == []
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def fail(*args, **kwargs):
        raise ik.KittiImportError("late failure")

    # a failure after the files are staged (here: in the checks) leaves OUT as it was
    monkeypatch.setattr(ik, "gnss_pose_step_rms", fail)
    with pytest.raises(ik.KittiImportError, match="late failure"):
        ik.import_drive(d.drive, d.raw, out, name="second", images="none")
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before and _leftovers(tmp_path) == []
    monkeypatch.undo()
    # staged files the loader refuses: named by where they would have gone, nothing written
    monkeypatch.setattr(ik, "format_gnss", lambda lla: "1 2\n")
    with pytest.raises(ik.KittiImportError, match=rf"nothing was written: {out}/gnss/second\.txt:1: expected 3"):
        ik.import_drive(d.drive, d.raw, out, name="second", images="none")
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before and _leftovers(tmp_path) == []
    monkeypatch.undo()
    # a re-import replaces the sequence's files, images included (copy mode, then none)
    d2 = write_downloads(tmp_path / "d2", seq="05", drive="2011_09_26_drive_0005", image_size=None,
                         raw_images=(20, 36))
    ik.import_drive(d2.drive, d2.raw, out, name="first", images="copy")
    assert len(list(kitti.image_dir(out, "first").glob("*.png"))) == 30
    assert kitti.load_sequence(out, "first").num_frames == 30 and _leftovers(tmp_path) == []


@SETTINGS
@given(field=st.sampled_from(list(ik.OXTS_LIMITS)),
       value=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                       st.sampled_from([95.0, -90.0, 180.0, 181.0, 1e300, -1e300, 6.3, 99.0, 1001.0, 0.0])))
def test_import_any_packet_value(downloads, tmp_path, field, value):
    """Any value in one field of one packet: imported with every used value in range, or one
    KittiImportError naming that packet; never another exception, nothing left behind."""
    d = downloads
    packet = _oxts(d) / "data" / "0000000100.txt"
    out = Path(tempfile.mkdtemp(dir=tmp_path)) / "out"
    with altered(packet, _field(packet, field, repr(value))):
        try:
            ik.import_drive(d.drive, d.raw, out, images="none")
        except ik.KittiImportError as exc:
            assert "0000000100.txt" in str(exc) and "\n" not in str(exc), str(exc)
            assert not out.exists() and _leftovers(out.parent) == []
            return
    low, high = ik.OXTS_LIMITS[field]
    assert low <= value <= high
    seq = kitti.load_sequence(out, d.drive, require_images=False)
    assert np.isfinite(seq.imu).all() and np.isfinite(seq.poses).all()


@settings(max_examples=300, deadline=None, derandomize=True)
@given(year=st.integers(0, 99999), month=st.integers(0, 99), day=st.integers(0, 99), frac=st.integers(0, 10**9 - 1))
def test_stamp_parser_never_overflows(year, month, day, frac):
    text = f"{year:04d}-{month:02d}-{day:02d} 12:00:00.{frac:09d}"
    try:
        ns = ik.parse_timestamp(text)
    except ValueError:
        return
    assert ik.STAMP_YEARS[0] <= year <= ik.STAMP_YEARS[1] and -(2**63) <= ns < 2**63
    np.array([ns], dtype=np.int64)  # what read_timestamps stores it in


# -- dap.metrics: rotation blocks --------------------------------------------------------------


def _track(frames: int = 120) -> np.ndarray:
    rows = np.tile(np.eye(4)[:3].reshape(12), (frames, 1))
    rows[:, 11] = 2.0 * np.arange(frames)
    return rows


def _write(path: Path, rows: np.ndarray, header: str = "") -> Path:
    path.write_text(header + "".join(" ".join(f"{v:.10e}" for v in row) + "\n" for row in rows))
    return path


ROTATION = [0, 1, 2, 4, 5, 6, 8, 9, 10]


def test_metrics_refuses_non_rotations(tmp_path):
    gt = _write(tmp_path / "gt.txt", _track())
    zero, scaled, mirrored = _track(), _track(), _track()
    zero[:, ROTATION] = 0  # was: t_rel 0.000 %, exit 0
    scaled[:, ROTATION] *= 3  # was: r_rel 0.000, exit 0
    mirrored[40:, 0] = -1  # det -1 from frame 40 on
    cases = {"zero": (zero, "est.txt:2: the rotation block", "det = 0; 120 of 120 poses fail"),
             "scaled": (scaled, "est.txt:2: the rotation block", "max |R R^T - I| = 8"),
             "mirrored": (mirrored, "est.txt:42: the rotation block", "det = -1; 80 of 120 poses fail")}
    for name, (rows, *needles) in cases.items():
        est = _write(tmp_path / "est.txt", rows, header="# a comment line: line numbers count it\n")
        code, err = call_main("dap.metrics", ["--gt", str(gt), "--est", str(est)])
        assert code == cli.EXIT_ERROR, (name, err)
        one_line(err, *needles)
    expect_error(run("dap.metrics", "--gt", gt, "--est", _write(tmp_path / "est.txt", zero), cwd=tmp_path),
                 "est.txt:1: the rotation block")
    assert call_main("dap.metrics", ["--gt", str(gt), "--est", str(gt)])[0] == 0


@settings(max_examples=60, deadline=None, derandomize=True)
@given(quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4), scale=st.floats(0.0, 3.0),
       flip=st.booleans())
def test_rotation_check_property(tmp_path_factory, quat, scale, flip):
    """A block R * scale (R a rotation, mirrored when flip) is read iff it is a rotation."""
    assume(np.linalg.norm(quat) > 1e-3)
    error = abs(scale * scale - 1)
    assume(abs(error - metrics.ROTATION_TOLERANCE) > 1e-6)
    rot = Rotation.from_quat(quat).as_matrix() * scale
    if flip:
        rot[:, 0] *= -1
    rows = _track(3)
    rows[1, ROTATION] = rot.reshape(-1)
    path = _write(tmp_path_factory.mktemp("rot") / "est.txt", rows)
    try:
        poses = metrics.read_kitti_poses(path)
    except ValueError as exc:
        assert f"{path}:2: the rotation block" in str(exc)
        assert flip or error > metrics.ROTATION_TOLERANCE
        return
    assert not flip and error <= metrics.ROTATION_TOLERANCE and math.isfinite(poses.sum())
