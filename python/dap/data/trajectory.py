"""Procedural vehicle trajectories for the synthetic data generator.

A trajectory is built in two steps:

1. A *route*: road geometry as smooth functions of arc length s (metres): curvature
   (straights, clothoid-ramped turns and a gentle weave), road grade (slopes) and bank,
   speed limits per zone, and stop points (traffic lights, junctions).
2. A *driver*: a jerk-limited speed controller that follows the speed limits, slows down
   for curves (lateral acceleration limit) and comes to rest at the stop points. It runs at
   1 kHz, so that the sampled 100 Hz IMU sees a continuous motion rather than the knots
   of an interpolant.

Frames
- nav frame: local level frame, x = initial heading, y = left, z = up (gravity is -z).
- body (IMU) frame: x forward, y left, z up; R_nav_body = Rz(yaw) Ry(pitch) Rx(roll).
  The vehicle moves along the road tangent; the body additionally pitches with the
  longitudinal acceleration, rolls with the lateral acceleration (suspension) and heaves,
  pitches and rolls a little with the road surface (0.8-3 Hz, growing with speed; sized so
  the IMU's spread matches KITTI's: az std ~0.4 m/s^2, wx/wy std ~0.02-0.03 rad/s).
The trajectory starts level and on a straight, so camera 0 of frame 0 is level; the
generator uses that to define the ENU frame of the simulated GNSS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator, make_interp_spline

from dap.geometry import R_CAM_IMU, euler_to_matrix, invert_pose, make_pose

FINE_RATE_HZ = 1000.0  # integration rate of the driver and the kinematics


@dataclass(frozen=True)
class TrajectoryConfig:
    """Vehicle and route parameters (SI units)."""

    max_speed: float = 20.0  # m/s, upper bound of every speed limit
    accel_max: float = 2.0  # m/s^2, comfortable acceleration
    decel_max: float = 3.5  # m/s^2, firm braking
    jerk_max: float = 3.0  # m/s^3
    speed_gain: float = 1.0  # 1/s, proportional gain of the speed controller
    plan_decel: float = 1.5  # m/s^2, deceleration the driver plans for curves and stops
    lat_accel_max: float = 2.5  # m/s^2, sets the curve speed sqrt(a_lat / |kappa|)
    min_radius: float = 12.0  # m, tightest turn (urban junction)
    max_radius: float = 400.0  # m, widest curve
    straight_min: float = 30.0  # m
    straight_max: float = 250.0  # m
    stop_spacing: tuple[float, float] = (200.0, 700.0)  # m between stop points
    stop_wait: tuple[float, float] = (2.0, 8.0)  # s standing at a stop
    grade_std: float = 0.03  # rad, road slope std; clipped to +-grade_max
    grade_max: float = 0.08  # rad
    bank_std: float = 0.01  # rad
    pitch_per_accel: float = 0.005  # rad per m/s^2 (nose dips when braking)
    roll_per_lat_accel: float = 0.007  # rad per m/s^2 (body rolls out of a turn)
    suspension_tau: float = 0.25  # s, lag of the pitch response
    # Road-induced body motion (heave, pitch, roll), band-limited to 0.8-3 Hz (body modes
    # of the suspension) and scaled with speed: min(v / vibration_ref_speed, 1.5).
    heave_std: float = 0.0015  # m
    pitch_vibration_std: float = 0.0016  # rad
    roll_vibration_std: float = 0.0012  # rad
    vibration_ref_speed: float = 8.0  # m/s
    initial_speed: tuple[float, float] = (0.0, 12.0)  # m/s


@dataclass
class Route:
    """Road geometry as functions of arc length s (metres)."""

    length: float
    curvature: object  # callable s -> kappa (1/m), left turn positive
    heading: object  # callable s -> yaw (rad), the exact integral of curvature
    grade: object  # callable s -> slope angle (rad), uphill positive
    grade_rate: object  # callable s -> d grade / ds
    bank: object  # callable s -> road bank (rad), right side down positive
    speed_limit_s: np.ndarray  # (K,) zone start positions
    speed_limit_v: np.ndarray  # (K,) zone limits (m/s)
    stops: list[tuple[float, float]]  # (s_stop, wait seconds)


@dataclass
class VehicleTrajectory:
    """The vehicle's motion on a 1 kHz grid; fine index 1 is t = 0 (index 0 pads for
    central differences)."""

    dt: float
    time: np.ndarray  # (n,) seconds
    arc_length: np.ndarray  # (n,) metres
    speed: np.ndarray  # (n,) m/s along the road tangent
    accel: np.ndarray  # (n,) m/s^2 longitudinal (driver's command, as realised)
    position: np.ndarray  # (n, 3) nav frame
    velocity: np.ndarray  # (n, 3) nav frame
    rotation: np.ndarray  # (n, 3, 3) R_nav_body

    def fine_index(self, t: np.ndarray | float) -> np.ndarray:
        """Grid index of times that lie on the grid (t = 0 is index 1)."""
        return np.rint(np.asarray(t) / self.dt).astype(np.int64) + 1


def _rng_choice_speed(rng: np.random.Generator, max_speed: float) -> float:
    # German urban / suburban / rural limits (30, 50, 60, 70 km/h), capped by the config.
    limits = np.array([30.0, 50.0, 50.0, 60.0, 70.0]) / 3.6
    return float(min(rng.choice(limits), max_speed))


def make_route(length: float, rng: np.random.Generator, cfg: TrajectoryConfig) -> Route:
    """Random road of at least `length` metres: straights and turns, slopes, zones, stops."""
    # Curvature knots: piecewise linear (clothoid ramps), so heading is C1 in s.
    s_knots = [0.0]
    k_knots = [0.0]
    s = rng.uniform(40.0, 120.0)  # initial straight: the sequence starts level and straight
    s_knots.append(s)
    k_knots.append(0.0)
    while s < length:
        radius = math.exp(rng.uniform(math.log(cfg.min_radius), math.log(cfg.max_radius)))
        angle = math.radians(rng.uniform(15.0, 95.0))
        kappa = (1.0 if rng.random() < 0.5 else -1.0) / radius
        arc = angle * radius
        ramp = min(15.0, 0.5 * arc)
        hold = max(arc - ramp, 0.0)
        for ds, kk in ((ramp, kappa), (hold, kappa), (ramp, 0.0)):
            s += max(ds, 0.5)
            s_knots.append(s)
            k_knots.append(kk)
        s += rng.uniform(cfg.straight_min, cfg.straight_max)
        s_knots.append(s)
        k_knots.append(0.0)
    total = s + 50.0
    s_knots.append(total)
    k_knots.append(0.0)
    turns = make_interp_spline(np.array(s_knots), np.array(k_knots), k=1)

    # A gentle weave (lane keeping, road bends) as a cubic spline with knots every 25 m,
    # zero over the first 30 m so the start stays straight.
    weave_s = np.arange(0.0, total + 25.0, 25.0)
    weave_k = rng.normal(0.0, 1.0 / 1500.0, weave_s.shape)
    weave_k[weave_s < 30.0] = 0.0
    weave = make_interp_spline(weave_s, weave_k, k=3, bc_type="clamped")

    turns_int = turns.antiderivative()
    weave_int = weave.antiderivative()

    def curvature(x):
        return turns(x) + weave(x)

    def heading(x):
        return (turns_int(x) - turns_int(0.0)) + (weave_int(x) - weave_int(0.0))

    # Grade and bank: monotone-preserving cubic (no overshoot beyond the knot values), level
    # for the first 20 m.
    grade_s = np.concatenate([[0.0, 20.0], np.cumsum(rng.uniform(40.0, 120.0, int(total / 40.0) + 2)) + 20.0])
    grade_v = np.clip(rng.normal(0.0, cfg.grade_std, grade_s.shape), -cfg.grade_max, cfg.grade_max)
    grade_v[:2] = 0.0
    grade = PchipInterpolator(grade_s, grade_v)
    bank_v = np.clip(rng.normal(0.0, cfg.bank_std, grade_s.shape), -3 * cfg.bank_std, 3 * cfg.bank_std)
    bank_v[:2] = 0.0
    bank = PchipInterpolator(grade_s, bank_v)

    zone_s = [0.0]
    while zone_s[-1] < total:
        zone_s.append(zone_s[-1] + rng.uniform(150.0, 600.0))
    zone_v = [_rng_choice_speed(rng, cfg.max_speed) for _ in zone_s]

    stops = []
    s_stop = rng.uniform(60.0, 300.0)
    while s_stop < total:
        stops.append((s_stop, rng.uniform(*cfg.stop_wait)))
        s_stop += rng.uniform(*cfg.stop_spacing)

    return Route(
        length=total,
        curvature=curvature,
        heading=heading,
        grade=grade,
        grade_rate=grade.derivative(),
        bank=bank,
        speed_limit_s=np.array(zone_s),
        speed_limit_v=np.array(zone_v),
        stops=stops,
    )


def allowed_speed_profile(route: Route, cfg: TrajectoryConfig, ds: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Speed the driver may have at each s: zone limit, curve limit, and a backward pass so
    that every limit ahead can be met by braking at cfg.plan_decel."""
    s = np.arange(0.0, route.length + ds, ds)
    zone = np.searchsorted(route.speed_limit_s, s, side="right") - 1
    v = route.speed_limit_v[np.clip(zone, 0, len(route.speed_limit_v) - 1)].copy()
    kappa = np.abs(route.curvature(s))
    v = np.minimum(v, np.sqrt(cfg.lat_accel_max / np.maximum(kappa, 1e-9)))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * cfg.plan_decel * ds))
    return s, v


def simulate_driver(
    route: Route, duration: float, rng: np.random.Generator, cfg: TrajectoryConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length, speed and acceleration on the 1 kHz grid from t = -dt to duration + dt.

    The loop is plain Python floats (fast enough: 1e5 steps/s) because the stop logic is
    a state machine that does not vectorise.
    """
    dt = 1.0 / FINE_RATE_HZ
    n = int(round(duration * FINE_RATE_HZ)) + 3
    grid_s, grid_v = allowed_speed_profile(route, cfg)
    grid_ds = float(grid_s[1] - grid_s[0])
    grid_v = grid_v.tolist()
    last = len(grid_v) - 1
    stops = list(route.stops)

    s_out = np.empty(n)
    v_out = np.empty(n)
    a_out = np.empty(n)
    s = 0.0
    v = float(min(rng.uniform(*cfg.initial_speed), grid_v[0]))
    a = 0.0
    wait_left = 0.0
    braking = False  # committed to stopping at stops[0]
    jerk_step = cfg.jerk_max * dt
    for i in range(n):
        s_out[i], v_out[i], a_out[i] = s, v, a
        if wait_left > 0.0:
            wait_left -= dt
            if wait_left <= 0.0:
                stops.pop(0)
            continue
        target = grid_v[min(int(s / grid_ds), last)]
        a_des = min(max(cfg.speed_gain * (target - v), -cfg.decel_max), cfg.accel_max)
        if stops:
            # Constant deceleration that ends exactly at the stop point; once it exceeds the
            # planned deceleration the driver commits to it, so the speed reaches zero in
            # finite time instead of creeping up to the line.
            dist = stops[0][0] - s
            a_stop = -cfg.decel_max if dist <= 0.05 else -(v * v) / (2.0 * dist)
            braking = braking or a_stop <= -cfg.plan_decel
            if braking:
                a_des = max(min(a_des, a_stop, -0.2), -cfg.decel_max)
        a += min(max(a_des - a, -jerk_step), jerk_step)
        v_new = v + a * dt
        if v_new <= 0.0:
            # Standing still: speed exactly zero, so the IMU reads gravity only. The step in
            # acceleration is the small jolt a real car gives when it comes to rest.
            v_new, a = 0.0, 0.0
            if stops and (braking or stops[0][0] - s < 5.0):
                wait_left = stops[0][1]
                braking = False
        s += 0.5 * (v + v_new) * dt
        v = v_new
    return s_out, v_out, a_out


def _lowpass(x: np.ndarray, tau: float, dt: float) -> np.ndarray:
    """First-order lag (suspension response), started at the first value."""
    from scipy.signal import lfilter

    alpha = dt / (tau + dt)
    y, _ = lfilter([alpha], [1.0, alpha - 1.0], x, zi=[x[0] * (1.0 - alpha)])
    return y


def vehicle_trajectory(
    frames: int, frame_dt: float, rng: np.random.Generator, cfg: TrajectoryConfig | None = None
) -> VehicleTrajectory:
    """A random drive covering `frames` camera frames `frame_dt` seconds apart."""
    cfg = cfg or TrajectoryConfig()
    duration = (frames - 1) * frame_dt
    route = make_route(cfg.max_speed * duration + 200.0, rng, cfg)
    s, v, a = simulate_driver(route, duration, rng, cfg)
    return trajectory_from_route(route, s, v, a, cfg, road_vibration(len(s), rng))


def road_vibration(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) unit-std noise band-limited to 0.8-3 Hz on the 1 kHz grid (heave, pitch,
    roll shapes). An 8th-order band-pass: its roll-off keeps the accelerations and rates
    it implies smooth at the 100 Hz IMU rate."""
    from scipy.signal import butter, sosfilt

    sos = butter(4, [0.8, 3.0], btype="band", fs=FINE_RATE_HZ, output="sos")
    burn_in = int(10 * FINE_RATE_HZ)  # let the filter reach its stationary state
    x = sosfilt(sos, rng.standard_normal((n + burn_in, 3)), axis=0)[burn_in:]
    return x / np.maximum(x.std(axis=0), 1e-12)


def trajectory_from_route(
    route: Route, s: np.ndarray, v: np.ndarray, a: np.ndarray, cfg: TrajectoryConfig, vibration: np.ndarray | None = None
) -> VehicleTrajectory:
    """Position, velocity and attitude on the fine grid from the driver's s, v, a, plus
    road-induced body motion from `vibration` (unit shapes from road_vibration)."""
    dt = 1.0 / FINE_RATE_HZ
    time = (np.arange(len(s)) - 1) * dt
    yaw = route.heading(s)
    grade = route.grade(s)
    kappa = route.curvature(s)
    # Body attitude = road attitude + suspension response (pitch lags the acceleration).
    pitch = -grade - cfg.pitch_per_accel * _lowpass(a, cfg.suspension_tau, dt)
    roll = route.bank(s) + cfg.roll_per_lat_accel * v**2 * kappa
    heave = np.zeros_like(s)
    if vibration is not None:
        # Zero at rest, growing with speed; faded in over the first second so that the
        # drive (and camera 0) starts exactly level.
        ramp = np.clip(time, 0.0, 1.0)
        gain = np.minimum(v / cfg.vibration_ref_speed, 1.5) * ramp * ramp * (3.0 - 2.0 * ramp)
        heave = cfg.heave_std * gain * vibration[:, 0]
        pitch = pitch + cfg.pitch_vibration_std * gain * vibration[:, 1]
        roll = roll + cfg.roll_vibration_std * gain * vibration[:, 2]
    rotation = euler_to_matrix(np.stack([roll, pitch, yaw], -1))

    # The vehicle moves along the road tangent (no side slip), plus the vertical heave.
    tangent = np.stack([np.cos(grade) * np.cos(yaw), np.cos(grade) * np.sin(yaw), np.sin(grade)], -1)
    velocity = v[:, None] * tangent
    position = np.zeros_like(velocity)
    position[1:] = np.cumsum(0.5 * (velocity[1:] + velocity[:-1]) * dt, axis=0)
    position[:, 2] += heave
    velocity[:, 2] += np.gradient(heave, dt)
    position -= position[1]  # t = 0 at the origin
    return VehicleTrajectory(dt, time, s, v, a, position, velocity, rotation)


def camera_poses_world(traj: VehicleTrajectory, frame_times: np.ndarray) -> np.ndarray:
    """(F, 4, 4) KITTI poses: camera of frame k -> camera 0 of frame 0.

    Camera and IMU share an origin; their axes differ by R_CAM_IMU (p_cam = R_CAM_IMU p_imu),
    so R_nav_cam = R_nav_body R_CAM_IMU^T.
    """
    idx = traj.fine_index(frame_times)
    t_nav_cam = make_pose(traj.rotation[idx] @ R_CAM_IMU.T, traj.position[idx])
    return invert_pose(t_nav_cam[0]) @ t_nav_cam


def path_length(positions: np.ndarray) -> float:
    """Length (m) of a polyline of positions."""
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
