"""`dap-pose run`'s pose-uncertainty outputs (issue 24 item 4; docs/STREAMS.md, "Pose
uncertainty outputs"; the convention in docs/CONVENTIONS.md, "Pose uncertainty").

The committed tiny_fuse fixture (a model with decoder.covariance) runs on its stream
(tests/fixtures/stream_tiny_fuse, turned into an MCAP by dap.data.to_mcap so that the stamps
are ROS times). What the binary writes is checked against what this file recomputes with
numpy / scipy from the engine's own numbers in the JSON-lines log and the --covariance file:

- the --covariance file: one row per frame, the log's diagonal, and the covariance
  dap.uncertainty.propagate gives from the log's relative poses and log-variances;
- geometry_msgs/msg/PoseWithCovarianceStamped and nav_msgs/msg/Odometry decoded by the
  official mcap_ros2 decoder: frame ids, stamps, the pose, the covariance in ROS order and
  parent axes (reorder (phi, rho) -> (rho, phi), rotate both blocks by the pose's R) to 1e-9
  of its scale, the twist (R^T t / dt, rotation vector / dt in the child axes) and its
  covariance (diag(exp(log_var)) / dt^2, ROS order);
- a model without the head (tiny_rot) writes no covariance topics, null log fields, and
  refuses --covariance.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dap import geometry, uncertainty

FIXTURES = Path(__file__).resolve().parent / "fixtures"
HEAD_MODEL = FIXTURES / "model_tiny_fuse.safetensors"
HEAD_STREAM = FIXTURES / "stream_tiny_fuse" / "kitti"
PLAIN_MODEL = FIXTURES / "model_tiny_rot.safetensors"
PLAIN_STREAM = FIXTURES / "stream_tiny_rot" / "kitti"
POSE_TOPIC, COV_TOPIC, ODOM_TOPIC = "/dap/pose", "/dap/pose_with_covariance", "/dap/odometry"
REL = 1e-9


def run(binary: Path, *args, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(binary), "run", "--threads", "1", *map(str, args)], capture_output=True, text=True,
                          timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"dap-pose run failed ({proc.returncode}):\n{proc.stderr}")
    return proc


def read_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def read_mcap(path: Path) -> dict[str, list]:
    """topic -> [(schema name, log_time, decoded message)] with the official ROS 2 decoder
    (mcap_ros2's DecoderFactory behind mcap's reader: what mcap_ros2.reader wraps)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, msg))
    return out


def stamp_ns(header) -> int:
    return header.stamp.sec * 10**9 + header.stamp.nanosec


def ros_pose_covariance(pose_row: list[float], cov36: np.ndarray) -> np.ndarray:
    """Our (phi, rho) right-perturbation covariance in the camera's axes -> ROS (x y z rotX
    rotY rotZ) in the parent axes: reorder to (rho, phi), then B = blockdiag(R, R)."""
    rot = np.asarray(pose_row, dtype=np.float64).reshape(3, 4)[:, :3]
    c = np.asarray(cov36, dtype=np.float64).reshape(6, 6)
    order = [3, 4, 5, 0, 1, 2]
    c = c[np.ix_(order, order)]
    b = np.zeros((6, 6))
    b[:3, :3] = rot
    b[3:, 3:] = rot
    return b @ c @ b.T


def assert_close_scaled(got, want, what: str) -> None:
    """Equal within REL of the matrix's largest entry (off-diagonal zeros included)."""
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    scale = max(np.abs(want).max(), 1e-300)
    np.testing.assert_allclose(got, want, rtol=0, atol=REL * scale, err_msg=what)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    from dap.data.to_mcap import convert_sequence

    out = tmp_path_factory.mktemp("cov_stream") / "fuse.mcap"
    convert_sequence(HEAD_STREAM, "00", out)
    return out


@pytest.fixture(scope="module")
def outputs(dap_pose_binary, recording, tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("cov_out")
    paths = {k: d / n for k, n in (("poses", "p.txt"), ("log", "f.jsonl"), ("mcap", "p.mcap"), ("cov", "c.txt"))}
    proc = run(dap_pose_binary, "--weights", HEAD_MODEL, "--input", recording, "--output", paths["poses"],
               "--log", paths["log"], "--pose-mcap", paths["mcap"], "--covariance", paths["cov"],
               "--frame-id", "odom", "--child-frame-id", "cam0", "--quiet")
    log = read_log(paths["log"])
    assert len(log) > 10
    return {"paths": paths, "log": log, "cov": np.loadtxt(paths["cov"]), "mcap": read_mcap(paths["mcap"]),
            "stderr": proc.stderr}


def test_covariance_file_is_the_propagated_log(outputs):
    log, cov = outputs["log"], outputs["cov"]
    assert outputs["paths"]["cov"].read_text().startswith("# frame stamp c00 c01 ")
    assert cov.shape == (len(log), 38)
    np.testing.assert_array_equal(cov[:, 0], [r["frame"] for r in log])
    np.testing.assert_allclose(cov[:, 1], [r["stamp_ns"] * 1e-9 for r in log], rtol=0, atol=1e-6)
    assert log[0]["stamp_ns"] >= 1_600_000_000 * 10**9  # ROS time, from the MCAP
    full = cov[:, 2:].reshape(-1, 6, 6)
    # the log's fields agree with the file (the same f64 values)
    assert log[0]["log_var"] is None and log[0]["pair_variance"] is None
    np.testing.assert_array_equal(full[0], 0.0)
    for r, c in zip(log, full):
        np.testing.assert_array_equal(r["covariance_diag"], np.diag(c))
    lv = np.array([r["log_var"] for r in log[1:]])
    assert lv.shape == (len(log) - 1, 6)
    np.testing.assert_allclose([r["pair_variance"] for r in log[1:]], np.exp(lv), rtol=1e-15, atol=0)
    # dap.uncertainty.propagate on the log's relative poses and log-variances
    rel = np.array([r["relative"] for r in log[1:]])
    steps = geometry.euler_trans_to_pose(rel[:, :3], rel[:, 3:])
    want = uncertainty.propagate(steps, uncertainty.diagonal_covariance(lv))
    for k, (got, w) in enumerate(zip(full, want)):
        assert_close_scaled(got, w, f"frame {k}")
        np.testing.assert_allclose(got, got.T, rtol=0, atol=REL * np.abs(got).max() + 1e-300)
        assert np.linalg.eigvalsh((got + got.T) / 2).min() >= -REL * max(np.abs(got).max(), 1e-300)


def test_pose_with_covariance_messages(outputs):
    log, full, mcap = outputs["log"], outputs["cov"][:, 2:], outputs["mcap"]
    msgs = mcap[COV_TOPIC]
    assert len(msgs) == len(log) == len(mcap[POSE_TOPIC])
    for (schema, log_time, m), r, c in zip(msgs, log, full):
        assert schema == "geometry_msgs/msg/PoseWithCovarianceStamped"
        assert m.header.frame_id == "odom"
        assert stamp_ns(m.header) == r["stamp_ns"] == log_time
        p, q = m.pose.pose.position, m.pose.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], r["t"], rtol=0, atol=1e-12)
        np.testing.assert_allclose([q.x, q.y, q.z, q.w], r["q"], rtol=0, atol=1e-12)
        got = np.array(m.pose.covariance).reshape(6, 6)
        if r["frame"] == 0:
            np.testing.assert_array_equal(got, 0.0)
        else:
            assert_close_scaled(got, ros_pose_covariance(r["pose"], c), f"frame {r['frame']}")
            # ROS order: the position block is the rotated rho block, its trace kept
            c6 = c.reshape(6, 6)
            assert np.trace(got[:3, :3]) == pytest.approx(np.trace(c6[3:, 3:]), rel=1e-12)
            assert np.trace(got[3:, 3:]) == pytest.approx(np.trace(c6[:3, :3]), rel=1e-12)


def test_odometry_messages(outputs):
    log, full, mcap = outputs["log"], outputs["cov"][:, 2:], outputs["mcap"]
    msgs = mcap[ODOM_TOPIC]
    assert len(msgs) == len(log) - 1  # from the first pair on
    for (schema, log_time, m), prev, r, c in zip(msgs, log, log[1:], full[1:]):
        assert schema == "nav_msgs/msg/Odometry"
        assert (m.header.frame_id, m.child_frame_id) == ("odom", "cam0")
        assert stamp_ns(m.header) == r["stamp_ns"] == log_time
        np.testing.assert_allclose([m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z], r["t"],
                                   rtol=0, atol=1e-12)
        assert_close_scaled(np.array(m.pose.covariance).reshape(6, 6), ros_pose_covariance(r["pose"], c), "pose")
        dt = (r["stamp_ns"] - prev["stamp_ns"]) * 1e-9
        rel = np.asarray(r["relative"], dtype=np.float64)
        rot = geometry.euler_to_matrix(rel[:3])
        lin, ang = m.twist.twist.linear, m.twist.twist.angular
        np.testing.assert_allclose([lin.x, lin.y, lin.z], rot.T @ rel[3:] / dt, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose([ang.x, ang.y, ang.z], Rotation.from_matrix(rot).as_rotvec() / dt,
                                   rtol=1e-9, atol=1e-12)
        var = np.exp(np.asarray(r["log_var"], dtype=np.float64))
        want = np.diag(np.concatenate([var[3:], var[:3]])) / dt**2
        assert_close_scaled(np.array(m.twist.covariance).reshape(6, 6), want, f"twist {r['frame']}")


def test_topics_and_frame_options(dap_pose_binary, recording, tmp_path):
    out = tmp_path / "p.mcap"
    run(dap_pose_binary, "--weights", HEAD_MODEL, "--input", recording, "--output", tmp_path / "p.txt",
        "--pose-mcap", out, "--pose-topic", "/a", "--pose-covariance-topic", "/b", "--odometry-topic", "/c", "--quiet")
    mcap = read_mcap(out)
    assert set(mcap) == {"/a", "/b", "/c"}
    assert {s for s, _, _ in mcap["/a"]} == {"geometry_msgs/msg/PoseStamped"}
    # the defaults: parent "map", child "camera"
    assert mcap["/b"][0][2].header.frame_id == "map"
    assert (mcap["/c"][0][2].header.frame_id, mcap["/c"][0][2].child_frame_id) == ("map", "camera")
    # three channels need three names
    proc = run(dap_pose_binary, "--weights", HEAD_MODEL, "--input", recording, "--output", tmp_path / "q.txt",
               "--pose-mcap", tmp_path / "q.mcap", "--odometry-topic", POSE_TOPIC, "--quiet", check=False)
    assert proc.returncode == 1 and "three names" in proc.stderr


def test_model_without_the_head_writes_no_covariance(dap_pose_binary, tmp_path):
    args = ["--weights", PLAIN_MODEL, "--input", PLAIN_STREAM, "--sequence", "00", "--output", tmp_path / "p.txt"]
    proc = run(dap_pose_binary, *args, "--pose-mcap", tmp_path / "p.mcap", "--log", tmp_path / "f.jsonl")
    assert "no uncertainty head" in proc.stderr
    mcap = read_mcap(tmp_path / "p.mcap")
    assert set(mcap) == {POSE_TOPIC}
    log = read_log(tmp_path / "f.jsonl")
    assert len(log) == len(mcap[POSE_TOPIC]) > 0
    assert all(r["log_var"] is None and r["pair_variance"] is None and r["covariance_diag"] is None for r in log)
    proc = run(dap_pose_binary, *args, "--covariance", tmp_path / "c.txt", check=False)
    assert proc.returncode == 1
    assert "--covariance" in proc.stderr and "no uncertainty head" in proc.stderr
