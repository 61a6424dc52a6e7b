"""dap.ins.EskfFrame, the stream's own GNSS/INS filter behind prior.camera_step "eskf",
on hand-made drives: a vehicle on the ground with a consistent noise-free IMU (FLU body:
specific force (a_long, v w, g), gyro (0, 0, w)) and noisy GNSS fixes in ENU."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from dap import geometry, ins

DT_FRAME = 0.1
PER_FRAME = 10
# the tuned vehicle geometry (camera pitched against the travel, rear-axle lever) is the
# real car's; these drives travel exactly along the camera axis about the IMU point
PARAMS = replace(ins.TUNED, vehicle_pitch_deg=0.0, nhc_lever_m=0.0)
C = geometry.R_CAM_IMU


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def drive(pairs: int, speed0: float, yaw_rate, accel, noise: float, seed: int = 0,
          outage: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """Ground truth and sensor streams of a drive: yaw_rate(t), accel(t) in rad/s, m/s^2.
    Integrated at the IMU rate; fix k is frame k's true position plus white noise, NaN in
    the outage frames [a, b)."""
    steps = pairs * PER_FRAME
    h = DT_FRAME / PER_FRAME
    psi, v, p = 0.3, speed0, np.zeros(3)
    imu = np.zeros((steps + 1, 6))
    pos, heading = [p.copy()], [psi]
    for i in range(steps + 1):
        t = i * h
        w, a = yaw_rate(t), accel(t)
        imu[i] = [a, v * w, 9.81, 0.0, 0.0, w]
        if i == steps:
            break
        # exact enough: midpoint heading over the 10 ms step
        w_next, a_next = yaw_rate(t + h), accel(t + h)
        v_next = v + 0.5 * (a + a_next) * h
        psi_mid = psi + 0.5 * (0.5 * (w + w_next)) * h
        p = p + 0.5 * (v + v_next) * h * np.array([math.cos(psi_mid), math.sin(psi_mid), 0.0])
        psi += 0.5 * (w + w_next) * h
        v = v_next
        if (i + 1) % PER_FRAME == 0:
            pos.append(p.copy())
            heading.append(psi)
    pos, heading = np.array(pos), np.array(heading)
    rng = np.random.default_rng(seed)
    fixes = pos + rng.normal(0.0, noise, pos.shape) * np.array([1.0, 1.0, 2.0])
    if outage is not None:
        fixes[outage[0]:outage[1]] = math.nan
    cam = np.stack([rz(a) @ C.T for a in heading])  # R_ENU_cam
    rel = np.einsum("kji,kjl->kil", cam[:-1], cam[1:])  # camera k -> k+1
    true_steps = np.einsum("kji,kj->ki", cam[:-1], np.diff(pos, axis=0))
    return {"imu": imu, "fixes": fixes, "rel": rel, "pos": pos, "cam": cam, "true_steps": true_steps}


def run(d: dict[str, np.ndarray], frame, variance: float | None):
    """Every pair's camera-frame step from `frame` (an EskfFrame or a GnssFrame)."""
    fixes = d["fixes"]
    out = []
    for k in range(len(d["rel"])):
        a, b = fixes[k], fixes[k + 1]
        valid = bool(np.isfinite(a).all() and np.isfinite(b).all())
        enu_step = b - a if valid else np.zeros(3)
        if isinstance(frame, ins.EskfFrame):
            stated = None if variance is None else (variance, 4.0 * variance)
            out.append(frame.step(d["rel"][k], enu_step, valid, d["imu"][PER_FRAME * k:PER_FRAME * (k + 1) + 1],
                                  DT_FRAME, b, stated))
        else:
            out.append(frame.step(d["rel"][k], enu_step, valid))
    return np.array(out)


def track(d: dict[str, np.ndarray], steps: np.ndarray) -> np.ndarray:
    """World (ENU) positions composed from camera-frame steps with the true orientations."""
    return np.concatenate([d["pos"][:1], d["pos"][0] + np.cumsum(np.einsum("kij,kj->ki", d["cam"][:-1], steps), 0)])


def test_straight_drive_steps_far_below_the_fix_noise():
    d = drive(600, 8.0, lambda t: 0.0, lambda t: 0.0, noise=0.5)
    frame = ins.EskfFrame(params=PARAMS)
    steps = run(d, frame, variance=0.25)
    gnss = run(d, geometry.GnssFrame(), None)
    assert frame.filter is not None and frame.restarts == 0
    late = slice(200, None)  # the filter has started and settled
    err = np.sqrt(np.mean(np.sum((steps[late] - d["true_steps"][late]) ** 2, axis=1)))
    err_gnss = np.sqrt(np.mean(np.sum((gnss[late] - d["true_steps"][late]) ** 2, axis=1)))
    assert err_gnss > 0.5  # differenced 0.5 m fixes: sqrt(2) 0.5 per axis
    assert err < 0.05, err


def smoothed_gnss_frame(d: dict[str, np.ndarray], stated: tuple[float, float]) -> np.ndarray:
    """What EskfFrame's steps are before its filter starts: GnssFrame fed FixSmoother's
    position changes (the raw difference on the first pair, where it has none yet)."""
    smoother, gnss = ins.FixSmoother(), geometry.GnssFrame()
    cov = ins.EskfFrame(params=PARAMS).fix_covariance(stated)
    out = []
    for k in range(len(d["rel"])):
        a, b = d["fixes"][k], d["fixes"][k + 1]
        smoothed = smoother.step(b, cov, DT_FRAME)
        out.append(gnss.step(d["rel"][k], b - a if smoothed is None else smoothed, True))
    return np.array(out)


def test_start_waits_for_pairs_and_distance_and_until_then_is_the_smoothed_gnss_frame():
    d = drive(200, 8.0, lambda t: 0.02, lambda t: 0.0, noise=0.5)
    frame = ins.EskfFrame(params=PARAMS)
    before_start = smoothed_gnss_frame(d, (0.25, 1.0))
    raw = run(d, geometry.GnssFrame(), None)
    started = None
    for k in range(len(d["rel"])):
        a, b = d["fixes"][k], d["fixes"][k + 1]
        out = frame.step(d["rel"][k], b - a, True, d["imu"][PER_FRAME * k:PER_FRAME * (k + 1) + 1], DT_FRAME, b,
                         (0.25, 1.0))
        if frame.filter is None or started is None:
            np.testing.assert_array_equal(out, before_start[k])
        if frame.filter is not None and started is None:
            started = k
    # 8 m/s: 50 m from the first fix (frame 1) after ~63 pairs, later than the 30-pair minimum
    assert started is not None and 60 <= started <= 68, started
    assert ins.START_MIN_PAIRS > 10  # longer than any window (DAPPose.window_gnss_cam)
    # the smoothed steps before the start: far below the differenced 0.5 m fixes' 0.7 m
    early = slice(10, started)
    rms = lambda s: float(np.sqrt(np.mean(np.sum((s[early] - d["true_steps"][early]) ** 2, axis=1))))  # noqa: E731
    assert rms(raw) > 0.6, rms(raw)
    assert rms(before_start) < 0.25, rms(before_start)


def test_fix_smoother_starts_restarts_and_survives_hostile_input():
    cov = np.eye(3) * 0.25
    s = ins.FixSmoother()
    assert s.step(None, cov, 0.1) is None  # no fix yet
    assert s.step(np.zeros(3), cov, 0.1) is None  # its first fix: no change yet
    for k in range(1, 50):
        change = s.step(np.array([0.8 * k, 0.0, 0.0]), cov, 0.1)
    assert change is not None and abs(change[0] - 0.8) < 0.05 and abs(change[1]) < 0.05
    coast = s.step(None, cov, 0.1)  # an outage: it predicts on its velocity
    assert coast is not None and abs(coast[0] - 0.8) < 0.05
    # a fix 300 m off its prediction: it starts again there (no change) instead of a 100 m step
    assert s.step(np.array([340.0, 0.0, 0.0]), cov, 0.1) is None
    assert s.step(np.array([340.8, 0.0, 0.0]), cov, 0.1) is not None
    for dt in (math.nan, math.inf, 1e300):
        # non-finite arithmetic: no change, then it starts again at a fix and goes on
        assert s.step(np.array([341.0, 0.0, 0.0]), cov, dt) is None
        after = [s.step(np.array([341.0, 0.0, 0.0]), cov, 0.1) for _ in range(2)]
        assert after[1] is not None and np.abs(after[1]).max() < 1.0, after
    assert s.step(np.array([1e300, 0.0, 0.0]), cov, 0.1) is None  # an absurd fix: starts there
    change = s.step(np.array([1e300, 0.0, 0.0]), cov, 0.1)
    assert change is None or np.isfinite(change).all()


def test_outage_while_accelerating_is_bridged_by_the_imu():
    # an arc at 8 m/s; a 20 s outage (frames 301..499, 30-50 s) in which the car speeds up by
    # 5 m/s (32-42 s)
    accel = lambda t: 0.5 if 32.0 <= t < 42.0 else 0.0  # noqa: E731
    d = drive(560, 8.0, lambda t: 0.03, accel, noise=0.5, outage=(301, 500))
    frame = ins.EskfFrame(params=PARAMS)
    steps = run(d, frame, variance=0.25)
    held = run(d, geometry.GnssFrame(), None)
    end = 500
    err = np.linalg.norm(track(d, steps)[end] - d["pos"][end])
    err_held = np.linalg.norm(track(d, held)[end] - d["pos"][end])
    # Hand count: the held step misses 1/2 0.5 10^2 + 5 x 8 = 65 m of travel. The filter
    # enters with a velocity good to a few cm/s and a tilt / accelerometer bias good to
    # ~0.01 m/s^2: 0.05 x 20 + 1/2 0.01 x 20^2 = 3 m at most.
    assert err_held > 50.0, err_held
    assert err < 3.0, err
    assert frame.restarts == 0


def test_lost_filter_restarts_and_never_raises():
    d = drive(400, 8.0, lambda t: 0.01, lambda t: 0.0, noise=0.5)
    d["fixes"][250:] += np.array([300.0, 0.0, 0.0])  # the fixes jump 300 m (spoofed, or a new datum)
    d["imu"][PER_FRAME * 320 + 3] = math.nan  # and non-finite or absurd IMU samples later on
    d["imu"][PER_FRAME * 380 + 5, 5] = math.inf
    d["imu"][PER_FRAME * 390 + 2, 3] = 1e300
    frame = ins.EskfFrame(params=PARAMS)
    steps = run(d, frame, variance=0.25)
    assert frame.restarts >= 1
    assert np.isfinite(steps).all()


def test_fix_covariance_from_stated_variances_or_the_tuned_sigmas():
    frame = ins.EskfFrame()
    p = ins.TUNED
    np.testing.assert_allclose(np.diag(frame.fix_covariance((0.25, 1.0))),
                               [0.25 * p.gnss_stated_scale_h ** 2] * 2 + [1.0 * p.gnss_stated_scale_v ** 2])
    for unknown in (None, (math.nan, math.nan), (0.0, 1.0), (0.25, -1.0)):
        np.testing.assert_allclose(np.diag(frame.fix_covariance(unknown)),
                                   [p.gnss_sigma_h ** 2] * 2 + [p.gnss_sigma_v ** 2])


@pytest.mark.parametrize("source", ["gnss", "eskf"])
def test_camera_step_source_read_and_checked(source):
    assert ins.camera_step_source({"prior": {"camera_step": source}}) == source
    assert ins.camera_step_source({"prior": {}}) == "gnss"
    with pytest.raises(ValueError, match="camera_step"):
        ins.camera_step_source({"prior": {"camera_step": "kalman"}})


def test_training_refuses_the_fix_noise_augmentation_on_filter_steps():
    from dap.cli import UserError
    from dap.config import load_config
    from dap.train import refuse_filter_step_augmentation

    cfg = load_config("tiny-fusion")  # the shipped config: eskf steps, augmentation off
    refuse_filter_step_augmentation(cfg)
    for key in ("gnss_noise_prob", "gnss_dropout"):
        bad = {**cfg, "train": {**cfg["train"], key: 0.5}}
        with pytest.raises(UserError, match="camera_step 'eskf'"):
            refuse_filter_step_augmentation(bad)
    gnss = {**cfg, "prior": {**cfg["prior"], "camera_step": "gnss"}, "train": {**cfg["train"], "gnss_dropout": 0.5}}
    refuse_filter_step_augmentation(gnss)


def test_export_camera_step_is_checked_by_the_config_rules(tmp_path):
    from dap.export import main

    # tiny-nodta's prior is the GNSS-speed chord: an eskf source needs gnss_step
    with pytest.raises(SystemExit) as exc:
        main(["--config", "tiny-nodta", "--camera-step", "eskf", "--out", str(tmp_path), "--no-onnx"])
    assert exc.value.code == 2
    assert not (tmp_path / "model.safetensors").exists()


def test_the_stated_step_log_var_follows_the_filter_state():
    """EskfFrame.step_log_var: log(dt^2 trace(P_vv)) of the smoother before the start (wide:
    1 m fixes), of the ESKF while it runs (narrow), growing through an outage; the constant
    NO_FIX_STEP_LOG_VAR before the first fix."""
    d = drive(560, 8.0, lambda t: 0.03, lambda t: 0.0, noise=0.5, outage=(301, 500))
    frame = ins.EskfFrame(params=PARAMS)
    assert frame.step_log_var == ins.NO_FIX_STEP_LOG_VAR == math.log(3.0)  # Rust's literal (ins.rs tests)
    log_var, running = [], []
    for k in range(len(d["rel"])):
        a, b = d["fixes"][k], d["fixes"][k + 1]
        valid = bool(np.isfinite(a).all() and np.isfinite(b).all())
        frame.step(d["rel"][k], b - a if valid else np.zeros(3), valid,
                   d["imu"][PER_FRAME * k:PER_FRAME * (k + 1) + 1], DT_FRAME, b, (0.25, 1.0))
        log_var.append(frame.step_log_var)
        running.append(frame.filter is not None)
    log_var, running = np.array(log_var), np.array(running)
    start = int(np.argmax(running))
    sigma = np.exp(0.5 * log_var)
    assert np.isfinite(log_var).all()
    assert np.median(sigma[5:start]) > 3 * np.median(sigma[start + 50:300])  # smoother >> running filter
    assert sigma[499] > 1.5 * sigma[300]  # the 20 s outage: dead reckoning widens it (0.009 -> 0.016 m)
    assert sigma[540] < sigma[499]  # the fixes are back
