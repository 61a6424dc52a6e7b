"""The strapdown error-state Kalman filter (15 states), one sample at a time.

Two users run this one filter (Sola 2017, "Quaternion kinematics for the error-state
Kalman filter"; Groves 2013, ch. 14):

- the learning-free anchor `dap.eskf` (whole sequences, start state and frame alignment
  given from the ground truth: the oracle baseline the evaluator prints);
- `EskfFrame`, the "eskf" camera-step source of the motion prior (config
  `prior.camera_step`): a stream's own filter, started from nothing but the stream, fed
  each pair's DTA-selected IMU candidate, whose camera-frame steps replace GnssFrame's
  differenced fixes. The Rust twin is rust/dap-runtime/src/model/ins.rs.

Filter: nominal state p, v, R = R_N_IMU (N the navigation frame: the world of dap.eskf,
ENU for EskfFrame), gyro bias b_g, accelerometer bias b_a; error state (15): dp, dv,
dtheta (body frame, R_true = R Exp(dtheta)), db_g, db_a. Propagation at the IMU rate,
midpoint rule: w = w_m - b_g, a = f_m - b_a, v += (R a + g) dt, p += v dt + (R a + g)
dt^2 / 2, R = R Exp(w dt); F = I + A dt, white accelerometer / gyro noise and bias random
walks. Updates: the land-vehicle non-holonomic constraint (no vertical velocity in the
vehicle frame, a lateral one only from the yaw rate about the rear axle), then a GNSS
position fix when there is one. Joseph-form covariance updates.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dap import geometry

STATE_DIM = 15
P_, V_, TH_, BG_, BA_ = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


@dataclass(frozen=True)
class EskfParams:
    """Noise model of the filter (one sigma each)."""

    accel_noise: float = 0.02  # m/s^2/sqrt(Hz): accelerometer white noise (velocity random walk)
    gyro_noise: float = 2e-4  # rad/s/sqrt(Hz): gyro white noise (angle random walk)
    accel_bias_walk: float = 1e-3  # m/s^2/sqrt(s)
    gyro_bias_walk: float = 2e-5  # rad/s/sqrt(s)
    gnss_sigma_h: float = 0.6  # m per horizontal axis (white 0.3 + the unmodelled bias)
    gnss_sigma_v: float = 1.2  # m vertical
    # A fix that states its 1-sigma accuracy (6-column gnss/XX.txt) is weighted with that
    # accuracy times these factors instead; tune() sets them to the tuned sigmas over the
    # tuning data's stated ones, so the two agree there.
    gnss_stated_scale_h: float = 1.029  # = gnss_sigma_h / 0.5831, the open-sky stated sigma
    gnss_stated_scale_v: float = 1.029  # = gnss_sigma_v / 1.1662
    nhc_sigma: float = 0.1  # m/s: lateral / vertical vehicle-frame velocity
    init_accel_bias: float = 0.1  # m/s^2
    init_gyro_bias: float = 1e-3  # rad/s
    init_attitude_deg: float = 0.2  # deg per axis (the start pose is given)
    init_velocity: float = 0.1  # m/s per axis (the start velocity is given)
    init_position: float = 0.3  # m per axis (the start position is given; the fixes' bias is not)
    vehicle_pitch_deg: float = 0.0  # the direction of travel, up from the camera's z axis
    nhc_lever_m: float = 0.0  # camera ahead of the point with no lateral velocity (rear axle)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


# Tuned once on the semi-real training sequences 00 01 02 04 06 08 09 (never 05/07/10) by
# `python -m dap.eskf --tune` (dap.eskf.TUNE_COMMAND: coordinate search from the EskfParams
# defaults, objective t_rel + r_rel + 20 RPE(1), true offset, no delay; 1800 s on the shared
# 2-core VM). Means of the 7 from 0.967 % / 0.374 deg/100m / 0.0397 m at the start to
# 0.740 / 0.281 / 0.0342. The gyro-bias terms went to ~0: the OXTS output is already
# bias-compensated. Data: `python -m dap.data.generate --from-kitti /work/shared/kitti --out
# data/semireal-64x128 --seed 0` (open-sky GNSS stating 0.5831 / 1.1662 m).
TUNED = EskfParams(accel_noise=0.005, gyro_noise=0.0008, accel_bias_walk=0.00025, gyro_bias_walk=6.25e-07,
                   gnss_sigma_h=0.851, gnss_sigma_v=2.4, gnss_stated_scale_h=1.46, gnss_stated_scale_v=2.06,
                   nhc_sigma=0.2, init_accel_bias=0.0125, init_gyro_bias=3.92e-06, init_attitude_deg=0.2,
                   init_velocity=0.1, init_position=0.212, vehicle_pitch_deg=1.12, nhc_lever_m=0.835)


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    theta = math.sqrt(float(phi @ phi))
    k = skew(phi)
    if theta < 1e-8:
        return np.eye(3) + k + 0.5 * (k @ k)
    return np.eye(3) + (math.sin(theta) / theta) * k + ((1.0 - math.cos(theta)) / (theta * theta)) * (k @ k)


def vehicle_constraint_rows(rot_cam_imu: np.ndarray, pitch_deg: float) -> np.ndarray:
    """(2, 3) rows in the IMU frame orthogonal to the vehicle's forward axis (lateral,
    vertical): the non-holonomic constraint says they see no velocity."""
    a = math.radians(pitch_deg)
    forward_cam = np.array([0.0, -math.sin(a), math.cos(a)])  # camera y is down: up = -y
    u = rot_cam_imu.T @ forward_cam
    lateral = np.cross(np.array([0.0, 0.0, 1.0]), u)  # IMU z is up
    lateral /= np.linalg.norm(lateral)
    return np.stack([lateral, np.cross(u, lateral)])


class Eskf:
    """The filter's state and its three steps (module docstring). Everything float64, in
    the navigation frame N whose gravity vector is given."""

    def __init__(self, rotation_imu: np.ndarray, position: np.ndarray, velocity: np.ndarray,
                 gravity: np.ndarray, rot_cam_imu: np.ndarray, params: EskfParams,
                 sigma_position: float, sigma_velocity: float, sigma_attitude_deg: float) -> None:
        self.params = params
        self.c = np.asarray(rot_cam_imu, dtype=np.float64)
        self.rot = np.asarray(rotation_imu, dtype=np.float64)  # R_N_IMU
        self.pos = np.asarray(position, dtype=np.float64).copy()
        self.vel = np.asarray(velocity, dtype=np.float64).copy()
        self.bg, self.ba = np.zeros(3), np.zeros(3)
        self.g = np.asarray(gravity, dtype=np.float64)
        self.cov = np.zeros((STATE_DIM, STATE_DIM))
        self.cov[P_, P_] = np.eye(3) * sigma_position ** 2
        self.cov[V_, V_] = np.eye(3) * sigma_velocity ** 2
        self.cov[TH_, TH_] = np.eye(3) * math.radians(sigma_attitude_deg) ** 2
        self.cov[BG_, BG_] = np.eye(3) * params.init_gyro_bias ** 2
        self.cov[BA_, BA_] = np.eye(3) * params.init_accel_bias ** 2
        self.nhc_rows = vehicle_constraint_rows(self.c, params.vehicle_pitch_deg)
        self.nhc_cov = np.eye(2) * params.nhc_sigma ** 2
        self.eye = np.eye(STATE_DIM)
        self.h_gnss = np.zeros((3, STATE_DIM))
        self.h_gnss[:, P_] = np.eye(3)
        self.q_diag = np.zeros(STATE_DIM)

    def propagate(self, imu: np.ndarray, dt: np.ndarray) -> None:
        """imu (n+1, 6) ax ay az wx wy wz samples bounding n intervals of lengths dt (n,)."""
        p = self.params
        for i in range(len(dt)):
            h = float(dt[i])
            w = 0.5 * (imu[i, 3:] + imu[i + 1, 3:]) - self.bg
            a = 0.5 * (imu[i, :3] + imu[i + 1, :3]) - self.ba
            step = so3_exp(w * h)
            rot_mid = self.rot @ so3_exp(w * (0.5 * h))
            acc = rot_mid @ a + self.g
            self.pos = self.pos + self.vel * h + 0.5 * h * h * acc
            self.vel = self.vel + acc * h
            self.rot = self.rot @ step
            # error-state transition F = I + A dt (Sola 2017, eq. 269)
            f = self.eye.copy()
            f[P_, V_] = np.eye(3) * h
            f[V_, TH_] = -rot_mid @ skew(a) * h
            f[V_, BA_] = -rot_mid * h
            f[TH_, TH_] = step.T
            f[TH_, BG_] = -np.eye(3) * h
            self.q_diag[V_] = p.accel_noise ** 2 * h
            self.q_diag[TH_] = p.gyro_noise ** 2 * h
            self.q_diag[BG_] = p.gyro_bias_walk ** 2 * h
            self.q_diag[BA_] = p.accel_bias_walk ** 2 * h
            self.cov = f @ self.cov @ f.T
            self.cov[np.diag_indices(STATE_DIM)] += self.q_diag

    def update(self, h: np.ndarray, residual: np.ndarray, noise: np.ndarray) -> None:
        ph = self.cov @ h.T
        gain = np.linalg.solve(h @ ph + noise, ph.T).T
        dx = gain @ residual
        ikh = self.eye - gain @ h
        self.cov = ikh @ self.cov @ ikh.T + gain @ noise @ gain.T  # Joseph form: stays symmetric positive
        self.pos = self.pos + dx[P_]
        self.vel = self.vel + dx[V_]
        self.rot = self.rot @ so3_exp(dx[TH_])
        self.bg = self.bg + dx[BG_]
        self.ba = self.ba + dx[BA_]

    def constrain(self, yaw_rate_measured: float) -> None:
        """Non-holonomic constraint: no vertical velocity in the vehicle frame, and a lateral
        one only from the yaw rate (the gyro's z, bias removed here) about the rear axle,
        nhc_lever_m behind the camera."""
        v_body = self.rot.T @ self.vel
        yaw_rate = float(yaw_rate_measured - self.bg[2])
        h_nhc = np.zeros((2, STATE_DIM))
        h_nhc[:, V_] = self.nhc_rows @ self.rot.T
        h_nhc[:, TH_] = self.nhc_rows @ skew(v_body)
        expected = np.array([yaw_rate * self.params.nhc_lever_m, 0.0])
        self.update(h_nhc, expected - self.nhc_rows @ v_body, self.nhc_cov)

    def fix(self, position: np.ndarray, cov: np.ndarray) -> None:
        self.update(self.h_gnss, position - self.pos, cov)

    def camera_rotation(self) -> np.ndarray:
        """R_N_cam = R_N_IMU C^T."""
        return self.rot @ self.c.T


# ---------------------------------------------------------------------------------------
# the stream's own filter: the motion prior's "eskf" camera steps

CAMERA_STEP_SOURCES = ("gnss", "eskf")


def camera_step_source(cfg: dict[str, Any] | None) -> str:
    """Where the "gnss_step" prior's camera-frame steps come from (prior.camera_step):
    "gnss" the differenced fixes (dap.geometry.GnssFrame, the default), "eskf" the stream's
    own GNSS/INS filter (EskfFrame below). Both are computed outside the network."""
    source = str(((cfg or {}).get("prior") or {}).get("camera_step", "gnss"))
    if source not in CAMERA_STEP_SOURCES:
        raise ValueError(f"prior.camera_step must be one of {', '.join(CAMERA_STEP_SOURCES)}, got {source!r}")
    return source


GRAVITY_ENU = np.array([0.0, 0.0, -9.81])
# Horizontal distance (m) of a fix from the stream's first fix before the filter starts:
# the heading GnssFrame fits from the camera's forward axes and the fixes is then good to a
# few degrees with 1 m fixes (a path length of noisy steps grows while standing still).
START_DISTANCE_M = 50.0
# Pairs since the stream's start before the filter may start (3 s at 10 Hz): longer than any
# window, so the filter never runs in a window that is a stream of its own
# (DAPPose.window_gnss_cam). Such a window takes GnssFrame's raw steps under either
# camera-step source: its inputs hold the fixes' differences, not their stated variances,
# which FixSmoother would need.
START_MIN_PAIRS = 30
# Pairs with a fix whose mean camera-frame step gives the start velocity (1 s at 10 Hz).
START_VELOCITY_PAIRS = 10
# Start uncertainty: the tilt is camera 0 taken as level (KITTI's is 1-3.5 degrees off),
# the heading a fit of noisy steps, the velocity a 1 s mean of them.
START_ATTITUDE_DEG = 5.0
START_VELOCITY = 2.0  # m/s per axis
# A fix this far (m, horizontal) from the filter's prediction means the filter is lost (an
# urban 40 s outage dead-reckons to a few metres): it starts again as at the stream's start.
LOST_INNOVATION_M = 50.0
# White acceleration (m/s^2 per axis: east, north, up) of FixSmoother's constant-velocity
# model: a car's longitudinal and lateral accelerations, little vertical motion. Not tuned:
# on the training sequences steps from 0.5 to 2 m/s^2 differ by under 3 mm rms.
SMOOTHER_ACCEL = (1.0, 1.0, 0.3)
# FixSmoother's velocity uncertainty at its first fix (m/s per axis): it knows nothing of it.
SMOOTHER_START_VELOCITY = 10.0
# The step log-variance stated for a window that is a stream of its own (its steps are
# GnssFrame's raw differenced fixes, DAPPose.window_gnss_cam): the trace of two fixes'
# covariances at the tuned sigmas, log(2 (2 sigma_h^2 + sigma_v^2)).
WINDOW_STEP_LOG_VAR = math.log(2.0 * (2.0 * TUNED.gnss_sigma_h * TUNED.gnss_sigma_h + TUNED.gnss_sigma_v * TUNED.gnss_sigma_v))
# The step log-variance EskfFrame states before its smoother has a fix: the start velocity
# uncertainty of all three axes over a 0.1 s pair, log((10^2 * 3) * 0.1^2) = log 3.
NO_FIX_STEP_LOG_VAR = math.log(3.0 * SMOOTHER_START_VELOCITY ** 2 * 0.01)


class FixSmoother:
    """A constant-velocity Kalman filter on the fixes alone (state ENU position and
    velocity): what EskfFrame gives GnssFrame instead of the raw differenced fixes, so the
    steps before the strapdown filter starts (and after a restart) are smoothed ones. On the
    semi-real training sequences, GT rotations, those pairs' error fell from 0.87-1.10 m rms
    to 0.15-0.36 m (open-sky). It starts at its first fix with zero velocity, and starts again
    at a fix LOST_INNOVATION_M off its prediction or when its arithmetic goes non-finite."""

    def __init__(self) -> None:
        self.state: np.ndarray | None = None  # (6,) p, v
        self.cov = np.zeros((6, 6))
        self.accel_var = np.square(np.asarray(SMOOTHER_ACCEL, dtype=np.float64))
        self.h = np.hstack([np.eye(3), np.zeros((3, 3))])

    def _start(self, fix: np.ndarray, fix_cov: np.ndarray) -> None:
        self.state = np.concatenate([fix, np.zeros(3)])
        self.cov = np.zeros((6, 6))
        self.cov[:3, :3] = fix_cov
        self.cov[3:, 3:] = np.eye(3) * SMOOTHER_START_VELOCITY ** 2

    def step(self, fix: np.ndarray | None, fix_cov: np.ndarray, dt: float) -> np.ndarray | None:
        """Predict over dt (s), update with the fix (ENU, None in an outage) -> the smoothed
        position change (3,), or None when there is none (before its first fix, at a
        restart)."""
        if self.state is None:
            if fix is not None:
                self._start(fix, fix_cov)
            return None
        f = np.eye(6)
        f[:3, 3:] = np.eye(3) * dt
        g = np.vstack([np.eye(3) * (0.5 * dt * dt), np.eye(3) * dt])
        before = self.state[:3].copy()
        state = f @ self.state
        cov = f @ self.cov @ f.T + (g * self.accel_var) @ g.T
        if fix is not None:
            innovation = fix - state[:3]
            if not math.hypot(innovation[0], innovation[1]) <= LOST_INNOVATION_M:
                self._start(fix, fix_cov)
                return None
            try:
                gain = np.linalg.solve(cov[:3, :3] + fix_cov, cov[:3, :]).T  # (6, 3): P H^T S^-1
            except np.linalg.LinAlgError:
                self.state = None
                return None
            state = state + gain @ innovation
            ikh = np.eye(6) - gain @ self.h
            cov = ikh @ cov @ ikh.T + gain @ fix_cov @ gain.T  # Joseph form
        if not (np.isfinite(state).all() and np.isfinite(cov).all()):
            self.state = None
            return None
        self.state, self.cov = state, cov
        return state[:3] - before


class EskfFrame:
    """Causal camera-frame steps of a stream from its own GNSS/INS filter.

    Until START_MIN_PAIRS pairs have passed and a fix lies START_DISTANCE_M from the
    stream's first one, a pair's step is GnssFrame's, fed FixSmoother's position changes
    where both frames have a fix (the smoothed fixes turned into the camera frame by the
    composed prior rotations and a causally fitted heading; the raw difference on the
    stream's first pair). Then an `Eskf` starts in ENU from that orientation and
    heading (tilt: camera 0 level), the newest fix and the mean of the last steps, and
    every later pair k is: propagate over the pair's IMU window (the candidate its prior
    rotation uses), the vehicle constraint, the fix of frame k+1 when there is one; the
    step is the filter's position change in its camera-k frame, R_N_cam(k)^T (p(k+1) -
    p(k)). In a GNSS outage the filter dead-reckons on the IMU and the constraint, where
    GnssFrame could only hold a mean step. A lost filter (LOST_INNOVATION_M, or non-finite
    arithmetic from hostile input) starts again from GnssFrame's state (`restarts`).
    """

    def __init__(self, start_rotation: np.ndarray | None = None, params: EskfParams = TUNED,
                 rot_cam_imu: np.ndarray | None = None) -> None:
        self.gnss = geometry.GnssFrame(start_rotation)
        self.smoother = FixSmoother()
        self.params = params
        self.c = geometry.R_CAM_IMU if rot_cam_imu is None else np.asarray(rot_cam_imu, dtype=np.float64)
        self.filter: Eskf | None = None
        self.first_fix: np.ndarray | None = None
        self.pairs = 0
        self.restarts = 0
        self.step_log_var = NO_FIX_STEP_LOG_VAR

    def fix_covariance(self, stated: tuple[float, float] | None) -> np.ndarray:
        """(3, 3) ENU covariance of a fix from its stated (horizontal per axis, vertical)
        variances (m^2; NavSatFix position_covariance[0] and [8]) times the tuned factors
        squared, or the tuned sigmas squared when it states none (None, non-finite, or not
        positive: a zero or negative variance would make the update overconfident or
        undefined)."""
        p = self.params
        if stated is None or not all(math.isfinite(s) and s > 0.0 for s in stated):
            h2, v2 = p.gnss_sigma_h * p.gnss_sigma_h, p.gnss_sigma_v * p.gnss_sigma_v
        else:
            h2 = stated[0] * (p.gnss_stated_scale_h * p.gnss_stated_scale_h)
            v2 = stated[1] * (p.gnss_stated_scale_v * p.gnss_stated_scale_v)
        return np.diag([h2, h2, v2])

    def step(self, relative_rotation: np.ndarray, enu_step: np.ndarray, valid: bool, imu: np.ndarray,
             pair_dt: float, fix: np.ndarray | None, stated: tuple[float, float] | None = None) -> np.ndarray:
        """Pair k: its prior rotation (camera k -> k+1), ENU step and whether both frames have
        a fix (GnssFrame's inputs), its IMU window (imu_per_frame + 1, 6), its length (s), and
        frame k+1's fix (ENU, None or NaN in an outage) with its stated variances -> (3,).
        Sets `step_log_var` (see _state_step_log_var)."""
        has_fix = fix is not None and bool(np.isfinite(fix).all())
        fix = np.asarray(fix, dtype=np.float64) if has_fix else None
        smoothed = self.smoother.step(fix, self.fix_covariance(stated), float(pair_dt))
        if valid and smoothed is not None:
            enu_step = smoothed
        # GnssFrame runs all along, on the smoothed steps: it holds the orientation and
        # heading a (re)start needs, and its steps are the pair's until the filter runs
        held = self.gnss.step(relative_rotation, enu_step, valid)
        if self.filter is not None:
            out = self._running_pair(held, np.asarray(imu, dtype=np.float64), pair_dt, fix, stated)
        else:
            out = self._waiting_pair(held, fix, stated, pair_dt)
        self.step_log_var = self._state_step_log_var(float(pair_dt))
        return out

    def _running_pair(self, held: np.ndarray, imu: np.ndarray, pair_dt: float, fix: np.ndarray | None,
                      stated: tuple[float, float] | None) -> np.ndarray:
        """A pair of the running filter: its step, or when it is lost GnssFrame's `held` (and
        the start conditions count again from zero)."""
        out = self._filter_step(imu, pair_dt, fix, stated)
        if out is not None:
            return out
        # lost (a fix far off its prediction, or arithmetic gone non-finite): start again
        self.filter, self.first_fix, self.pairs = None, None, 0
        self.restarts += 1
        return held

    def _waiting_pair(self, held: np.ndarray, fix: np.ndarray | None, stated: tuple[float, float] | None,
                      pair_dt: float) -> np.ndarray:
        """A pair before the filter runs: GnssFrame's `held` step; the filter starts once the
        start rules hold."""
        self.pairs += 1
        if fix is not None:
            if self.first_fix is None:
                self.first_fix = fix
            elif (self.pairs >= START_MIN_PAIRS and len(self.gnss.recent)
                  and math.hypot(*(fix - self.first_fix)[:2]) >= START_DISTANCE_M):
                self._start(fix, stated, pair_dt)
        return held

    def _state_step_log_var(self, pair_dt: float) -> float:
        """The log-variance (m^2) the filter states for the step it just gave: the pair
        interval squared times the trace of the velocity covariance of the running ESKF, or of
        FixSmoother before the start; NO_FIX_STEP_LOG_VAR before the smoother has a fix. The
        position errors at the pair's two frames are mostly common, so their difference is the
        velocity error over the pair. A non-finite or non-positive value (hostile input) is
        stated as NO_FIX_STEP_LOG_VAR."""
        if self.filter is not None:
            velocity_cov = self.filter.cov[V_, V_]
        elif self.smoother.state is not None:
            velocity_cov = self.smoother.cov[3:6, 3:6]
        else:
            return NO_FIX_STEP_LOG_VAR
        var = float(np.trace(velocity_cov)) * pair_dt * pair_dt
        return math.log(var) if math.isfinite(var) and var > 0.0 else NO_FIX_STEP_LOG_VAR

    def _filter_step(self, imu: np.ndarray, pair_dt: float, fix: np.ndarray | None,
                     stated: tuple[float, float] | None) -> np.ndarray | None:
        """One pair of the running filter -> its camera-frame step, None when it is lost."""
        f = self.filter
        rot_cam, before = f.camera_rotation(), f.pos
        intervals = imu.shape[0] - 1
        try:
            f.propagate(imu, np.full(intervals, pair_dt / intervals))
            f.constrain(float(imu[-1, 5]))
            if fix is not None:
                fix = np.asarray(fix, dtype=np.float64)
                if math.hypot(*(fix - f.pos)[:2]) > LOST_INNOVATION_M:
                    return None
                f.fix(fix, self.fix_covariance(stated))
        except (np.linalg.LinAlgError, ValueError, OverflowError):
            # a singular solve, or math.sin of an infinite angle (an inf or 1e300 sample)
            return None
        step = rot_cam.T @ (f.pos - before)
        finite = np.isfinite(step).all() and np.isfinite(f.vel).all() and np.isfinite(f.rot).all() \
            and np.isfinite(f.cov).all()
        return step if finite else None

    def _start(self, fix: np.ndarray, stated: tuple[float, float] | None, pair_dt: float) -> None:
        g = self.gnss
        psi = math.atan2(g.cross, g.dot)
        c, s = math.cos(psi), math.sin(psi)
        enu_from_world = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ geometry.WORLD_TO_ENU_LEVEL
        rot_cam = enu_from_world @ g.rotation  # R_ENU_cam of the newest frame
        recent = list(g.recent)[-START_VELOCITY_PAIRS:]
        velocity = rot_cam @ (np.sum(recent, axis=0) / len(recent)) / pair_dt
        sigma_fix = math.sqrt(float(self.fix_covariance(stated)[0, 0]))
        self.filter = Eskf(rot_cam @ self.c, fix, velocity, GRAVITY_ENU, self.c, self.params,
                           sigma_position=sigma_fix, sigma_velocity=START_VELOCITY,
                           sigma_attitude_deg=START_ATTITUDE_DEG)


def eskf_camera_steps(rotations: np.ndarray, enu_steps: np.ndarray, valid: np.ndarray, imu: np.ndarray,
                      pair_dt: np.ndarray, fixes: np.ndarray, stated_variance: np.ndarray,
                      start_rotation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) float64 camera-frame steps of an EskfFrame run over a whole stream (the "eskf"
    twin of dap.geometry.gnss_camera_steps): per pair k its rotation (P, 3, 3), ENU step (P,
    3, anything where not valid), both-fixes flag (P,), IMU window (P, L, 6), interval (P,)
    s; per frame the fixes (P+1, 3) ENU with NaN rows in outages and their stated
    (horizontal, vertical) variances (P+1, 2), NaN where not stated. Also returns (P,) float64
    each step's stated log-variance (EskfFrame.step_log_var)."""
    frame = EskfFrame(start_rotation)
    pairs = len(rotations)
    out = np.empty((pairs, 3))
    log_var = np.empty(pairs)
    for k in range(pairs):
        v = bool(valid[k])
        out[k] = frame.step(np.asarray(rotations[k], dtype=np.float64),
                            np.asarray(enu_steps[k], dtype=np.float64) if v else np.zeros(3), v, imu[k],
                            float(pair_dt[k]), fixes[k + 1],
                            (float(stated_variance[k + 1, 0]), float(stated_variance[k + 1, 1])))
        log_var[k] = frame.step_log_var
    return out, log_var
