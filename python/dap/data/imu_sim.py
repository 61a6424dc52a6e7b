"""IMU simulation from a continuous vehicle trajectory, and a strapdown integrator.

Output channels follow docs/DESIGN.md section 2: ax ay az (m/s^2, gravity included) wx wy wz
(rad/s) in the IMU body frame x forward, y left, z up. The accelerometer measures the
specific force f = R_nav_body^T (a_nav - g_nav) with g_nav = (0, 0, -GRAVITY), so a level
IMU at rest reads (0, 0, +GRAVITY, 0, 0, 0).

Noise model (per axis, independent), defaults chosen to match the high-frequency residual
of KITTI's OXTS RT3003 stream (sample-to-sample std ~0.03-0.05 m/s^2 and ~0.002 rad/s,
vibration included) with automotive-MEMS-grade biases:

| term | accelerometer | gyroscope |
|---|---|---|
| white noise density | 0.004 m/s^2/sqrt(Hz) (0.04 m/s^2 per 100 Hz sample) | 2e-4 rad/s/sqrt(Hz) (0.002 rad/s per sample, ARW 0.69 deg/sqrt(h)) |
| turn-on bias std | 0.05 m/s^2 (~5 mg) | 5e-4 rad/s (~100 deg/h) |
| bias random walk | 2e-4 m/s^2/sqrt(s) | 2e-5 rad/s/sqrt(s) |

A discrete white-noise sample at rate fs has std = density * sqrt(fs); the bias random
walk adds a N(0, (rw^2) dt) step per sample.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dap.data.trajectory import VehicleTrajectory

GRAVITY = 9.81  # m/s^2; KITTI's OXTS rows at rest read ~9.80-9.82
GRAVITY_NAV = np.array([0.0, 0.0, -GRAVITY])


@dataclass(frozen=True)
class ImuNoiseConfig:
    accel_noise_density: float = 0.004  # m/s^2/sqrt(Hz)
    gyro_noise_density: float = 2e-4  # rad/s/sqrt(Hz)
    accel_bias_std: float = 0.05  # m/s^2, turn-on bias
    gyro_bias_std: float = 5e-4  # rad/s, turn-on bias
    accel_bias_walk: float = 2e-4  # m/s^2/sqrt(s)
    gyro_bias_walk: float = 2e-5  # rad/s/sqrt(s)

    def per_sample_std(self, rate_hz: float) -> dict[str, float]:
        """White-noise std of one sample at `rate_hz` (for the summary)."""
        return {
            "accel_noise_per_sample": self.accel_noise_density * float(np.sqrt(rate_hz)),
            "gyro_noise_per_sample": self.gyro_noise_density * float(np.sqrt(rate_hz)),
        }

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


NOISE_FREE = ImuNoiseConfig(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def ideal_imu(traj: VehicleTrajectory, sample_times: np.ndarray) -> np.ndarray:
    """(n, 6) noise-free IMU readings at `sample_times` (which lie on the 1 kHz grid).

    Both quantities are central differences over +-1 fine step (1 ms): the specific force
    from the velocity (the positions are its trapezoidal integral, so the two agree), the
    angular rate from the attitude increment log(R(t-h)^T R(t+h)) / 2h.
    """
    idx = traj.fine_index(sample_times)
    if idx.min() < 1 or idx.max() > len(traj.time) - 2:
        raise ValueError("sample times outside the trajectory's grid")
    h = traj.dt
    accel_nav = (traj.velocity[idx + 1] - traj.velocity[idx - 1]) / (2.0 * h)
    rot = traj.rotation[idx]
    specific_force = np.einsum("nji,nj->ni", rot, accel_nav - GRAVITY_NAV)
    delta = np.swapaxes(traj.rotation[idx - 1], -1, -2) @ traj.rotation[idx + 1]
    gyro = Rotation.from_matrix(delta).as_rotvec() / (2.0 * h)
    return np.concatenate([specific_force, gyro], axis=1)


def add_imu_noise(ideal: np.ndarray, rate_hz: float, cfg: ImuNoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """White noise plus a bias (turn-on offset + random walk) on every channel."""
    n = ideal.shape[0]
    dt = 1.0 / rate_hz
    white = np.array([cfg.accel_noise_density] * 3 + [cfg.gyro_noise_density] * 3) * np.sqrt(rate_hz)
    bias0 = np.array([cfg.accel_bias_std] * 3 + [cfg.gyro_bias_std] * 3)
    walk = np.array([cfg.accel_bias_walk] * 3 + [cfg.gyro_bias_walk] * 3) * np.sqrt(dt)
    # Draw all three terms in a fixed order so the stream depends on the seed only.
    start = rng.standard_normal(6) * bias0
    steps = rng.standard_normal((n, 6)) * walk
    steps[0] = 0.0
    bias = start + np.cumsum(steps, axis=0)
    return ideal + bias + rng.standard_normal((n, 6)) * white


def strapdown(
    imu: np.ndarray, dt: float, rot0: np.ndarray, vel0: np.ndarray, pos0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate IMU samples (trapezoidal in rate and specific force) from a known state.

    Returns (n, 3, 3) attitudes R_nav_body, (n, 3) velocities and (n, 3) positions at the
    sample times. Used by the tests to check that the simulated IMU reproduces the motion.
    """
    n = imu.shape[0]
    rots = np.empty((n, 3, 3))
    vels = np.empty((n, 3))
    poss = np.empty((n, 3))
    rots[0], vels[0], poss[0] = rot0, vel0, pos0
    for k in range(n - 1):
        omega = 0.5 * (imu[k, 3:] + imu[k + 1, 3:])
        rots[k + 1] = rots[k] @ Rotation.from_rotvec(omega * dt).as_matrix()
        acc_k = rots[k] @ imu[k, :3] + GRAVITY_NAV
        acc_k1 = rots[k + 1] @ imu[k + 1, :3] + GRAVITY_NAV
        vels[k + 1] = vels[k] + 0.5 * (acc_k + acc_k1) * dt
        # Position with the trapezoid of velocity plus the curvature term of a linear
        # acceleration over the step (exact for piecewise-linear acceleration).
        poss[k + 1] = poss[k] + vels[k] * dt + (acc_k / 3.0 + acc_k1 / 6.0) * dt * dt
    return rots, vels, poss
