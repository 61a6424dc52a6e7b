"""GNSS simulation: noisy, drifting, occasionally missing lat/lon/alt fixes, at most one per image.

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
Outages, two processes whose union is the outage mask (frame 0 always has a fix, so every
file has a first fix to anchor `dap.geometry.gnss_to_enu`):
- per frame (`outage_prob`, default 0): each frame starts an outage with that probability,
  lasting `outage_len_s` seconds (uniform range); outages may overlap and merge;
- alternating (`outage_fraction` f > 0, the "urban" profile): fix periods and outages take
  turns; an outage lasts U(`outage_len_s`) seconds (mean m), a fix period
  U(0.5 g, 1.5 g) with g = m (1 - f) / f, so outages cover a share f of the time and never
  merge (>= 0.5 g apart); the first fix period is the residual of one, U(0, 1) x U(0.5 g,
  1.5 g).

Fix rate: `rate_hz` None is one fix per camera frame; otherwise fix epochs t_0 + n / rate
and the first frame at or after each epoch (1 us tolerance) reports, the other frames
report nothing (`STATUS_NO_REPORT`). Errors are simulated at every frame and kept at the
reporting ones, so the rate does not change the error process.

Each reported fix states a 1-sigma accuracy per horizontal axis and vertically: the
process's own marginal error std, sqrt(sigma^2 + bias_std^2) (`stated_sigma`), constant
for a configuration.

Profiles (`PROFILES`, `--gnss-profile`): "open-sky" (the defaults of `GnssConfig`, the
generator's behaviour before profiles existed) and "urban" (white 1 m / 2 m, bias
1.5 m / 3 m with tau 30 s, outages of 10-40 s covering 25 % of the time).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from dap.geometry import latlon_to_mercator, mercator_scale, mercator_to_latlon

# Camera-0 world axes -> (east, north, up) before the heading rotation.
WORLD_TO_ENU_BASE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


# Per-frame status of gnss/XX.txt (its 4th column; docs/CONVENTIONS.md "Generator").
STATUS_OUTAGE = 0  # the receiver reports that it has no fix (NavSatFix STATUS_NO_FIX)
STATUS_FIX = 1  # a fix, with its stated accuracy
STATUS_NO_REPORT = 2  # no report at this frame: the receiver's rate is below the camera's
FIX_RATES_HZ = (1.0, 5.0, 10.0)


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
    outage_fraction: float = 0.0  # share of time in alternating outages (0: none)
    rate_hz: float | None = None  # fix rate; None: one fix per camera frame
    profile: str = "open-sky"  # the profile the values came from (recorded only)

    def __post_init__(self) -> None:
        if not 0.0 <= self.outage_fraction < 1.0:
            raise ValueError(f"outage fraction {self.outage_fraction} outside [0, 1)")
        lo, hi = self.outage_len_s
        if not 0.0 < lo <= hi:
            raise ValueError(f"outage length range {self.outage_len_s}: need 0 < min <= max")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"GNSS rate {self.rate_hz} Hz must be positive")
        for name in ("sigma_h", "sigma_v", "bias_std_h", "bias_std_v"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.bias_tau > 0:
            raise ValueError(f"bias time constant must be positive, got {self.bias_tau}")

    @property
    def stated_sigma(self) -> tuple[float, float]:
        """(horizontal per axis, vertical) 1-sigma accuracy stated with every fix (m)."""
        return math.hypot(self.sigma_h, self.bias_std_h), math.hypot(self.sigma_v, self.bias_std_v)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["stated_sigma_h"], d["stated_sigma_v"] = self.stated_sigma
        return d


# Profile -> GnssConfig values (fields not named keep GnssConfig's defaults).
PROFILES: dict[str, dict] = {
    "open-sky": {},
    "urban": {
        "sigma_h": 1.0, "sigma_v": 2.0, "bias_std_h": 1.5, "bias_std_v": 3.0, "bias_tau": 30.0,
        "outage_fraction": 0.25, "outage_len_s": (10.0, 40.0),
    },
}


def profile_config(profile: str = "open-sky", **overrides) -> GnssConfig:
    """The profile's GnssConfig with `overrides` (None values are ignored) applied on top."""
    if profile not in PROFILES:
        raise ValueError(f"GNSS profile {profile!r}: expected one of {sorted(PROFILES)}")
    values = {**PROFILES[profile], **{k: v for k, v in overrides.items() if v is not None}}
    if "outage_len_s" in values:
        values["outage_len_s"] = tuple(float(x) for x in values["outage_len_s"])
    return replace(GnssConfig(), profile=profile, **values)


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
    """(F,) True where the receiver has no fix (contiguous spans); frame 0 always has one."""
    n = len(times)
    mask = np.zeros(n, dtype=bool)
    starts = rng.random(n) < cfg.outage_prob
    lengths = rng.uniform(*cfg.outage_len_s, n)
    starts[0] = False
    for k in np.nonzero(starts)[0]:
        mask[(times >= times[k]) & (times < times[k] + lengths[k])] = True
    if cfg.outage_fraction > 0:
        for a, b in alternating_outages(float(times[0]), float(times[-1]), cfg, rng):
            mask[(times >= a) & (times < b)] = True
    mask[0] = False
    return mask


def alternating_outages(t0: float, t1: float, cfg: GnssConfig, rng: np.random.Generator) -> list[tuple[float, float]]:
    """[(start, end)] s of the alternating outage process over [t0, t1] (module docs)."""
    f = cfg.outage_fraction
    mean_len = 0.5 * (cfg.outage_len_s[0] + cfg.outage_len_s[1])
    gap = mean_len * (1.0 - f) / f
    spans = []
    t = t0 + rng.uniform() * rng.uniform(0.5 * gap, 1.5 * gap)
    while t <= t1:
        length = rng.uniform(*cfg.outage_len_s)
        spans.append((t, t + length))
        t += length + rng.uniform(0.5 * gap, 1.5 * gap)
    return spans


def reporting_frames(times: np.ndarray, rate_hz: float | None) -> np.ndarray:
    """(F,) True at the frames that carry the receiver's report (module docs)."""
    if rate_hz is None:
        return np.ones(len(times), dtype=bool)
    slot = np.floor((times - times[0]) * rate_hz + 1e-6 * rate_hz)
    report = np.ones(len(times), dtype=bool)
    report[1:] = slot[1:] > slot[:-1]
    return report


def enu_to_lla(enu: np.ndarray, cfg: GnssConfig) -> np.ndarray:
    """(F, 3) metres east/north/up from the origin -> (F, 3) lat, lon (deg), alt (m)."""
    scale = mercator_scale(cfg.lat0)
    mx0, my0 = latlon_to_mercator(np.array(cfg.lat0), np.array(cfg.lon0), scale)
    lat, lon = mercator_to_latlon(mx0 + enu[:, 0], my0 + enu[:, 1], scale)
    return np.stack([lat, lon, cfg.alt0 + enu[:, 2]], -1)


@dataclass
class GnssTrack:
    """What `simulate_gnss_track` returns; every array has one row per frame."""

    lla: np.ndarray  # (F, 3) lat lon alt, NaN where there is no fix (status != STATUS_FIX)
    status: np.ndarray  # (F,) int8 STATUS_FIX / STATUS_OUTAGE / STATUS_NO_REPORT
    sigma: np.ndarray  # (F, 2) stated 1-sigma (horizontal per axis, vertical) m, NaN without a fix
    enu_true: np.ndarray  # (F, 3) true ENU positions
    outage: np.ndarray  # (F,) bool, the receiver in an outage (whether it reports there or not)


def simulate_gnss_track(
    positions_world: np.ndarray, times: np.ndarray, cfg: GnssConfig, rng: np.random.Generator
) -> GnssTrack:
    """Fixes, status and stated accuracy for camera positions (F, 3) in the world frame."""
    n = len(times)
    enu_true = positions_world @ world_to_enu_rotation(cfg.heading_deg).T
    bias = gauss_markov(n, times, np.array([cfg.bias_std_h, cfg.bias_std_h, cfg.bias_std_v]), cfg.bias_tau, rng)
    white = rng.standard_normal((n, 3)) * np.array([cfg.sigma_h, cfg.sigma_h, cfg.sigma_v])
    lla = enu_to_lla(enu_true + bias + white, cfg)
    outage = outage_mask(times, cfg, rng)
    status = np.where(outage, STATUS_OUTAGE, STATUS_FIX).astype(np.int8)
    status[~reporting_frames(times, cfg.rate_hz)] = STATUS_NO_REPORT
    lla[status != STATUS_FIX] = np.nan
    sigma = np.full((n, 2), math.nan)
    sigma[status == STATUS_FIX] = cfg.stated_sigma
    return GnssTrack(lla, status, sigma, enu_true, outage)


def simulate_gnss(
    positions_world: np.ndarray, times: np.ndarray, cfg: GnssConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Fixes for camera positions (F, 3) in the world frame.

    Returns (lla (F, 3) with NaN rows where there is no fix, true ENU positions (F, 3)).
    """
    track = simulate_gnss_track(positions_world, times, cfg, rng)
    return track.lla, track.enu_true


def format_gnss(lla: np.ndarray, status: np.ndarray | None = None, sigma: np.ndarray | None = None) -> str:
    """gnss/XX.txt text; 10 decimals of a degree is ~1e-5 m, far below the noise.

    Without `status` / `sigma`: `lat lon alt` lines, `nan nan nan` where there is no fix
    (the format before accuracies were stated). With both: `lat lon alt status sigma_h
    sigma_v`, status STATUS_FIX / STATUS_OUTAGE / STATUS_NO_REPORT and `nan` for the five
    numbers of a frame without a fix.
    """
    if (status is None) != (sigma is None):
        raise ValueError("format_gnss needs both status and sigma, or neither")
    lines = []
    for k, (lat, lon, alt) in enumerate(lla):
        if status is None:
            lines.append("nan nan nan" if np.isnan(lat) else f"{lat:.10f} {lon:.10f} {alt:.4f}")
        elif status[k] == STATUS_FIX:
            lines.append(f"{lat:.10f} {lon:.10f} {alt:.4f} {STATUS_FIX} {sigma[k, 0]:.4f} {sigma[k, 1]:.4f}")
        else:
            lines.append(f"nan nan nan {int(status[k])} nan nan")
    return "\n".join(lines) + "\n"
