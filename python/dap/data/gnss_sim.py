"""GNSS simulation: noisy, drifting, occasionally missing lat/lon/alt fixes, one per image.

World to ENU (fixed for every generated sequence): the world frame is camera 0 of frame 0
(x right, y down, z forward). The base mapping takes east = x, north = z, up = -y; it is
then turned about the up axis so that camera 0's forward axis points at the compass
heading `heading_deg` (clockwise from north; default 0, i.e. forward = north):

    enu = Rz(-heading) @ C @ p_world,  C = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]

Procedural trajectories start level, so "up" is exactly -y of camera 0; along real KITTI
trajectories camera 0 is level to within a degree or so.

Fixes: true ENU position + Gauss-Markov bias (first-order, std `bias_std_h`/`bias_std_v`,
time constant `bias_tau`) + white noise (`sigma_h` per horizontal axis, `sigma_v` up),
converted to degrees with KITTI's Mercator projection (scale = cos(lat0), er = 6378137 m)
around a fixed geodetic origin (default Karlsruhe, lat 49.0, lon 8.4, alt 110 m).
Outages: each frame starts an outage with probability `outage_prob` (never frame 0, so
every file has a first fix to anchor `dap.geometry.gnss_to_enu`); an outage lasts
`outage_len_s` seconds (uniform range) and its lines read `nan nan nan`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from dap.geometry import latlon_to_mercator, mercator_scale, mercator_to_latlon

# Camera-0 world axes -> (east, north, up) before the heading rotation.
WORLD_TO_ENU_BASE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class GnssConfig:
    sigma_h: float = 0.3  # m, white noise per horizontal axis
    sigma_v: float = 0.6  # m, white noise vertical
    bias_std_h: float = 0.5  # m, Gauss-Markov bias std per horizontal axis
    bias_std_v: float = 1.0  # m, Gauss-Markov bias std vertical
    bias_tau: float = 60.0  # s, bias correlation time
    outage_prob: float = 0.0  # per-frame probability that an outage starts
    outage_len_s: tuple[float, float] = (1.0, 5.0)  # s, outage duration range
    lat0: float = 49.0  # deg, geodetic origin (KITTI, Karlsruhe)
    lon0: float = 8.4  # deg
    alt0: float = 110.0  # m
    heading_deg: float = 0.0  # compass heading of camera 0's forward axis

    def to_dict(self) -> dict:
        return asdict(self)


def world_to_enu_rotation(heading_deg: float) -> np.ndarray:
    """(3, 3) rotation taking camera-0 world coordinates to east/north/up."""
    a = math.radians(-heading_deg)
    rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return rz @ WORLD_TO_ENU_BASE


def gauss_markov(n: int, times: np.ndarray, std: np.ndarray, tau: float, rng: np.random.Generator) -> np.ndarray:
    """(n, len(std)) first-order Gauss-Markov process sampled at `times`, stationary start."""
    out = np.empty((n, len(std)))
    out[0] = rng.standard_normal(len(std)) * std
    dts = np.diff(times)
    for k in range(1, n):
        phi = math.exp(-dts[k - 1] / tau)
        out[k] = phi * out[k - 1] + math.sqrt(1.0 - phi * phi) * std * rng.standard_normal(len(std))
    return out


def outage_mask(times: np.ndarray, cfg: GnssConfig, rng: np.random.Generator) -> np.ndarray:
    """(F,) True where the receiver has no fix (contiguous spans)."""
    n = len(times)
    mask = np.zeros(n, dtype=bool)
    starts = rng.random(n) < cfg.outage_prob
    lengths = rng.uniform(*cfg.outage_len_s, n)
    starts[0] = False
    for k in np.nonzero(starts)[0]:
        mask[(times >= times[k]) & (times < times[k] + lengths[k])] = True
    return mask


def enu_to_lla(enu: np.ndarray, cfg: GnssConfig) -> np.ndarray:
    """(F, 3) metres east/north/up from the origin -> (F, 3) lat, lon (deg), alt (m)."""
    scale = mercator_scale(cfg.lat0)
    mx0, my0 = latlon_to_mercator(np.array(cfg.lat0), np.array(cfg.lon0), scale)
    lat, lon = mercator_to_latlon(mx0 + enu[:, 0], my0 + enu[:, 1], scale)
    return np.stack([lat, lon, cfg.alt0 + enu[:, 2]], -1)


def simulate_gnss(
    positions_world: np.ndarray, times: np.ndarray, cfg: GnssConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Fixes for camera positions (F, 3) in the world frame.

    Returns (lla (F, 3) with NaN rows during outages, true ENU positions (F, 3)).
    """
    n = len(times)
    enu_true = positions_world @ world_to_enu_rotation(cfg.heading_deg).T
    bias = gauss_markov(n, times, np.array([cfg.bias_std_h, cfg.bias_std_h, cfg.bias_std_v]), cfg.bias_tau, rng)
    white = rng.standard_normal((n, 3)) * np.array([cfg.sigma_h, cfg.sigma_h, cfg.sigma_v])
    lla = enu_to_lla(enu_true + bias + white, cfg)
    lla[outage_mask(times, cfg, rng)] = np.nan
    return lla, enu_true


def format_gnss(lla: np.ndarray) -> str:
    """`lat lon alt` lines; 10 decimals of a degree is ~1e-5 m, far below the noise."""
    lines = []
    for lat, lon, alt in lla:
        if np.isnan(lat):
            lines.append("nan nan nan")
        else:
            lines.append(f"{lat:.10f} {lon:.10f} {alt:.4f}")
    return "\n".join(lines) + "\n"
