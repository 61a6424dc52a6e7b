"""Cross-language parity of the stream's own GNSS/INS filter: the Rust `EskfFrame`
(rust/dap-runtime/src/model/ins.rs, through the bindings' `dap_runtime.eskf_frame_steps`)
against python's `dap.ins.EskfFrame`, pair by pair on a synthetic stream; and the config
rules of `prior.camera_step` in python (the Rust twin's: model/config.rs's tests).

The stream: a vehicle on a constant-curvature arc at 8 m/s with a consistent IMU (FLU body:
specific force R^T (a - g) = (0, v w, 9.81) with g = (0, 0, -9.81) ENU, gyro (0, 0, w)) plus
white noise, GNSS fixes with 0.5 m noise, a 20 s outage, some fixes without stated
variances, one fix 100 m off (the filter is lost and restarts) and one non-finite IMU
sample (lost again). The filter's accuracy is tests/test_ins_filter.py's subject.

The bindings are built by scripts/setup_env.sh. Without them the parity test skips, except
under CI=true, where a missing module is a failure.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import pytest

from dap import geometry
from dap.config import ConfigError, copy_config, load_config
from dap.ins import START_MIN_PAIRS, EskfFrame

try:
    import dap_runtime
    _IMPORT_ERROR: Exception | None = None
except ImportError as exc:  # pragma: no cover - depends on the set-up
    dap_runtime = None
    _IMPORT_ERROR = exc

PAIRS = 1200
PER_FRAME = 10
SPEED = 8.0  # m/s
YAW_RATE = 0.02  # rad/s: a 400 m radius
OUTAGE = (500, 700)  # frames without a fix: 20 s
GLITCH = 900  # frame whose fix is 100 m off
BAD_IMU = 1050  # pair with a NaN gyro sample


@pytest.fixture(scope="module")
def rt() -> Any:
    """The dap_runtime module with eskf_frame_steps; skip if not built (fail under CI=true)."""
    msg = None
    if dap_runtime is None:
        msg = f"the Rust runtime's Python module dap_runtime is not built ({_IMPORT_ERROR})"
    elif not hasattr(dap_runtime, "eskf_frame_steps"):
        msg = "the dap_runtime module predates eskf_frame_steps"
    if msg is not None:
        msg += "; bash scripts/setup_env.sh builds it (maturin develop in rust/dap-py)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg, pytrace=False)
        pytest.skip(msg)
    return dap_runtime


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def synthetic_stream(seed: int = 0) -> dict[str, np.ndarray]:
    """Per pair k: rotation (the integrated gyro of its window), ENU step and validity, IMU
    window (PER_FRAME + 1, 6), interval (a float32, as the evaluator's), frame k+1's fix and
    stated variances (horizontal, vertical)."""
    rng = np.random.default_rng(seed)
    dt = (0.1 + rng.uniform(-2e-3, 2e-3, PAIRS)).astype(np.float32).astype(np.float64)
    times = np.concatenate([[0.0], np.cumsum(dt)])
    psi0, radius = 0.7, SPEED / YAW_RATE
    psi = psi0 + YAW_RATE * times
    truth = np.stack([radius * (np.sin(psi) - np.sin(psi0)), -radius * (np.cos(psi) - np.cos(psi0)),
                      np.zeros_like(psi)], axis=1)
    imu = np.zeros((PAIRS, PER_FRAME + 1, 6))
    imu[..., 1] = SPEED * YAW_RATE
    imu[..., 2] = 9.81
    imu[..., 5] = YAW_RATE
    imu[..., :3] += rng.normal(0.0, 0.02, imu[..., :3].shape)
    imu[..., 3:] += rng.normal(0.0, 2e-4, imu[..., 3:].shape)
    fixes = truth + rng.normal(0.0, 0.5, truth.shape)
    fixes[OUTAGE[0]:OUTAGE[1]] = np.nan
    fixes[GLITCH, 0] += 100.0
    stated = np.tile([0.25, 1.0], (PAIRS + 1, 1))
    stated[::3] = np.nan  # every third fix states no accuracy
    stated[1::7, 1] = np.nan  # and some state only half of it
    valid = np.isfinite(fixes[:-1]).all(1) & np.isfinite(fixes[1:]).all(1)
    steps = np.where(valid[:, None], fixes[1:] - fixes[:-1], 0.0)
    rotations = geometry.integrate_gyro(imu, dt)
    imu[BAD_IMU, 4, 5] = np.nan
    return {"rotations": rotations, "enu_steps": steps, "valid": valid, "imu": imu, "pair_dt": dt,
            "fixes": fixes[1:], "stated": stated[1:]}


def python_steps(s: dict[str, np.ndarray], start: np.ndarray | None) -> tuple[np.ndarray, int, list[bool], np.ndarray]:
    """dap.ins.EskfFrame over the stream as the evaluator runs it (sequence_gnss_cam):
    steps, restarts and per pair whether the filter ran."""
    frame = EskfFrame(start)
    out, running, log_var = np.empty((PAIRS, 3)), [], np.empty(PAIRS)
    for k in range(PAIRS):
        running.append(frame.filter is not None)
        out[k] = frame.step(s["rotations"][k], s["enu_steps"][k], bool(s["valid"][k]), s["imu"][k],
                            float(s["pair_dt"][k]), s["fixes"][k], (float(s["stated"][k, 0]), float(s["stated"][k, 1])))
        log_var[k] = frame.step_log_var
    return out, frame.restarts, running, log_var


@pytest.mark.parametrize("tilt_deg", [0.0, 1.5])
def test_rust_eskf_frame_equals_python(rt: Any, tilt_deg: float) -> None:
    s = synthetic_stream()
    # the start rotation (world from camera 0): identity, or camera 0 pitched
    a = math.radians(tilt_deg)
    start = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])
    want, restarts, running, want_log_var = python_steps(s, start)
    got, rust_restarts, got_log_var = rt.eskf_frame_steps(s["rotations"], s["enu_steps"], s["valid"], s["imu"],
                                                          s["pair_dt"], s["fixes"], s["stated"], start)
    # the stated step log-variances too: the smoother's, then the filter's, both restarts
    assert got_log_var.shape == (PAIRS,) and np.isfinite(want_log_var).all()
    assert np.abs(got_log_var - want_log_var).max() < 1e-9
    assert want_log_var[~np.array(running)].mean() > want_log_var[np.array(running)].mean() + 2.0
    assert got.shape == (PAIRS, 3) and got.dtype == np.float64
    # the stream exercises every path: the glitch and the NaN sample each lose the filter,
    # which runs through most of the stream, the outage included
    assert restarts == 2, restarts
    assert rust_restarts == restarts
    assert sum(running) > PAIRS // 2 and all(running[OUTAGE[0]:OUTAGE[1]])
    assert np.isfinite(want).all()
    diff = np.abs(got - want).max()
    assert diff < 1e-9, f"max |rust - python| = {diff:.3g} m"
    print(f"max |rust - python| = {diff:.3g} m")
    # the filter's steps are not GnssFrame's (the outage is dead-reckoned, not held)
    held = geometry.gnss_camera_steps(s["rotations"], s["enu_steps"], s["valid"], start)
    assert np.abs(want - held)[OUTAGE[0]:OUTAGE[1]].max() > 1e-3
    # before the start they are GnssFrame's on FixSmoother's fixes: the raw difference on the
    # first pair only (the smoother has no change yet), smoothed ones after it
    assert np.array_equal(want[:1], held[:1])
    assert np.abs(want - held)[1:START_MIN_PAIRS].max() > 1e-3


def test_rust_eskf_frame_default_start_and_bad_shapes(rt: Any) -> None:
    s = synthetic_stream(seed=1)
    want, restarts, _, _ = python_steps(s, None)
    got, rust_restarts, _ = rt.eskf_frame_steps(s["rotations"], s["enu_steps"], s["valid"], s["imu"], s["pair_dt"],
                                            s["fixes"], s["stated"])
    assert rust_restarts == restarts and np.abs(got - want).max() < 1e-9
    args = [s["rotations"], s["enu_steps"], s["valid"], s["imu"], s["pair_dt"], s["fixes"], s["stated"]]
    for i, bad in [(0, s["rotations"][:, :2]), (3, s["imu"][:, :1]), (5, s["fixes"][:-1]), (6, s["stated"][:, :1])]:
        broken = list(args)
        broken[i] = bad
        with pytest.raises(ValueError):
            rt.eskf_frame_steps(*broken)


def test_camera_step_config_rules() -> None:
    """prior.camera_step: "gnss" (absent) or "eskf"; "eskf" needs the gnss_step prior and
    windows shorter than the filter's START_MIN_PAIRS (the Rust twin: config.rs's
    camera_step_source_and_its_rules, with the same messages)."""
    cfg = load_config("tiny")
    assert "camera_step" not in cfg["prior"]
    assert copy_config(cfg, **{"prior.camera_step": "eskf"})["prior"]["camera_step"] == "eskf"
    copy_config(cfg, **{"prior.camera_step": "eskf", "seq_len": START_MIN_PAIRS})
    copy_config(cfg, **{"prior.camera_step": "gnss", "seq_len": START_MIN_PAIRS + 1, "prior.translation": "gnss_speed"})
    with pytest.raises(ConfigError, match="prior.camera_step must be one of gnss, eskf, got 'ins'"):
        copy_config(cfg, **{"prior.camera_step": "ins"})
    with pytest.raises(ConfigError, match="prior.camera_step 'eskf' needs prior.translation 'gnss_step'"):
        copy_config(cfg, **{"prior.camera_step": "eskf", "prior.translation": "gnss_speed"})
    with pytest.raises(ConfigError, match=r"prior.camera_step 'eskf' needs seq_len - 1 < 30"):
        copy_config(cfg, **{"prior.camera_step": "eskf", "seq_len": START_MIN_PAIRS + 1})
