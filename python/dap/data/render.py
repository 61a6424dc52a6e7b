"""Vectorised ray-casting camera renderer for synthetic and semi-real data sets.

The world is built along a camera trajectory (procedural or a real KITTI one) and is
static, so two frames of it obey the rigid-scene motion that visual odometry and optical
flow rely on. Per pixel, rays are cast (numpy, no Python loop over pixels) against

- the ground: a height field that follows the driven road (piecewise planar: the tangent
  plane of the nearest road vertex; nearest vertex from a precomputed raster); its colour
  comes from road coordinates (lateral offset d, left positive, from the driven path and
  arc length s): asphalt, lane markings, curb, paving tiles, grass;
- oriented boxes beside the road (facades with windows, tree trunks and canopies, poles,
  signs, parked cars, walls), from a spatial index: only boxes within `view_distance` of
  the camera and in front of it are tested, each on the pixels its projection covers;
- the sky (gradient and clouds as functions of the ray direction only, i.e. at infinity).

Textures are procedural functions (hashed value noise) of world or object coordinates, so
a surface point looks the same in every frame. Each noise octave fades out where the
pixel footprint exceeds half its wavelength, edges (markings, windows) are box-filtered
over the footprint, and frames are rendered at `supersample` times the resolution and
reduced with cv2.INTER_AREA: together they keep aliasing low.

Frames: poses come in the KITTI world frame (camera 0 of frame 0: x right, y down,
z forward). The renderer works in a z-up frame G = WORLD_TO_RENDER @ world (x right,
y forward, z up of camera 0). Camera: pinhole, KITTI's intrinsics (fx = fy = 718.856,
cx = 607.1928, cy = 185.2157 at 1241x376) scaled per axis to the image size, like resizing
KITTI images (so pixels are not square unless W/H = 1241/376).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

KITTI_SIZE = (1241, 376)  # width, height
KITTI_FX, KITTI_FY, KITTI_CX, KITTI_CY = 718.856, 718.856, 607.1928, 185.2157
CAMERA_HEIGHT = 1.65  # m above the road (KITTI's camera rig)

# G = WORLD_TO_RENDER @ world: x right, y forward, z up (of camera 0).
WORLD_TO_RENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# Road layout across the driven path (metres, left of the path positive): the vehicle keeps
# to the right lane of a two-lane road.
LANE_WIDTH = 3.5
ROAD_RIGHT = -0.5 * LANE_WIDTH - 0.25  # asphalt edge on the right
ROAD_LEFT = 1.5 * LANE_WIDTH + 0.25  # asphalt edge on the left
CENTRE_LINE = 0.5 * LANE_WIDTH
CURB_WIDTH = 0.25
SIDEWALK_WIDTH = 2.5

# Object kinds.
BUILDING, TRUNK, CANOPY, POLE, SIGN, CAR, WALL = range(7)


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def kitti_scaled(cls, width: int, height: int) -> "CameraIntrinsics":
        """KITTI's camera 2 intrinsics resized to width x height (pixel centres preserved)."""
        sx, sy = width / KITTI_SIZE[0], height / KITTI_SIZE[1]
        return cls(width, height, KITTI_FX * sx, KITTI_FY * sy, (KITTI_CX + 0.5) * sx - 0.5, (KITTI_CY + 0.5) * sy - 0.5)

    def scaled(self, factor: int) -> "CameraIntrinsics":
        """The same camera sampled `factor` times denser (supersampling)."""
        return CameraIntrinsics(
            self.width * factor,
            self.height * factor,
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
        )

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- noise


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> uniform [0, 1) float32 (a 32-bit mixing hash, wraps on purpose)."""
    h = ix.astype(np.uint32) * np.uint32(0x8DA6B343)
    h ^= iy.astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32((seed * 0x9E3779B9) & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def value_noise(x: np.ndarray, y: np.ndarray, seed: int, period: int | None = None) -> np.ndarray:
    """Smooth value noise in [0, 1) with unit lattice spacing (periodic if `period`)."""
    xf = np.floor(x)
    yf = np.floor(y)
    fx = (x - xf).astype(np.float32)
    fy = (y - yf).astype(np.float32)
    ix = xf.astype(np.int64)
    iy = yf.astype(np.int64)
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)

    def lattice(i, j):
        return _hash(i, j, seed) if period is None else _hash(i % period, j % period, seed)

    n00, n10 = lattice(ix, iy), lattice(ix + 1, iy)
    n01, n11 = lattice(ix, iy + 1), lattice(ix + 1, iy + 1)
    a = n00 + (n10 - n00) * fx
    b = n01 + (n11 - n01) * fx
    return a + (b - a) * fy


def octave_weight(freq: float, footprint: np.ndarray) -> np.ndarray:
    """1 where a frequency is well resolved, fading to 0 at the footprint's Nyquist limit."""
    return np.clip(np.float32(2.0) - np.float32(4.0 * freq) * footprint, 0.0, 1.0).astype(np.float32, copy=False)


# Value noise is sampled from one precomputed periodic tile (64 x 64 lattice cells, 8
# texels per cell, smoothstep-interpolated) with cv2.remap: several times faster than
# hashing four lattice corners per sample. Each octave gets its own rotation and offset
# (from the seed), so the tile's period never shows.
_TILE_CELLS = 64
_TILE_RES = 8
_TILE: np.ndarray | None = None


def _noise_tile() -> np.ndarray:
    global _TILE
    if _TILE is None:
        c = (np.arange(_TILE_CELLS * _TILE_RES) + 0.5) / _TILE_RES
        x, y = np.meshgrid(c, c)
        _TILE = value_noise(x, y, 0x7111E, period=_TILE_CELLS).astype(np.float32)
    return _TILE


def _remap_1d(image: np.ndarray, mx: np.ndarray, my: np.ndarray, border: int) -> np.ndarray:
    """cv2.remap for flat coordinate arrays (reshaped to rows of 1024 so no map side
    exceeds OpenCV's limits)."""
    n = mx.size
    cols = 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    mx = np.concatenate([mx.ravel(), np.zeros(pad, np.float32)]).reshape(rows, cols)
    my = np.concatenate([my.ravel(), np.zeros(pad, np.float32)]).reshape(rows, cols)
    out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(-1)[:n]


@functools.lru_cache(maxsize=4096)
def _octave_transform(seed: int) -> tuple[float, float, tuple[float, float]]:
    """Rotation (cos, sin) and offset of the noise tile for one octave seed."""
    rng = np.random.default_rng(seed & 0xFFFFFFFF)
    angle = rng.uniform(0.0, 2.0 * math.pi)
    off = rng.uniform(0.0, _TILE_CELLS, 2)
    return math.cos(angle), math.sin(angle), (float(off[0]), float(off[1]))


def tiled_noise(x: np.ndarray, y: np.ndarray, seed: int, origin: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Smooth value noise in [0, 1) with unit lattice spacing (from the periodic tile), at
    the points origin + (x, y). x, y are small float32 offsets; the large origin is folded
    into the tile's period in float64, so world coordinates of thousands of metres keep
    their precision and the same world point gives the same value from any origin."""
    tile = _noise_tile()
    c, s, off = _octave_transform(seed)
    period = float(_TILE_CELLS)
    u0 = (c * origin[0] - s * origin[1] + off[0]) % period
    v0 = (s * origin[0] + c * origin[1] + off[1]) % period
    res = float(_TILE_RES)
    size = period * res
    # Texel centres sit at (i + 0.5) / res lattice units.
    mx = np.float32(c * res) * x - np.float32(s * res) * y + np.float32(u0 * res - 0.5)
    my = np.float32(s * res) * x + np.float32(c * res) * y + np.float32(v0 * res - 0.5)
    mx -= np.floor(mx * np.float32(1.0 / size)) * np.float32(size)
    my -= np.floor(my * np.float32(1.0 / size)) * np.float32(size)
    return _remap_1d(tile, mx, my, cv2.BORDER_WRAP).reshape(np.shape(x))


def fbm(
    x: np.ndarray,
    y: np.ndarray,
    seed: int,
    freqs: tuple[float, ...],
    footprint: np.ndarray,
    gain: float = 0.6,
    origin: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Band-limited fractal noise at origin + (x, y), zero mean, roughly in [-0.5, 0.5]."""
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    total = np.zeros(np.shape(x), dtype=np.float32)
    amp = 1.0
    norm = 0.0
    for k, f in enumerate(freqs):
        w = octave_weight(f, footprint)
        if np.any(w > 0):
            noise = tiled_noise(x * np.float32(f), y * np.float32(f), seed * 131 + 101 * k, (origin[0] * f, origin[1] * f))
            total += (amp * w) * (noise - 0.5)
        norm += amp
        amp *= gain
    return total / norm * 2.0


def smooth_noise_1d(t: float, seed: int) -> float:
    """Smooth 1-D noise in [-1, 1] (lighting and exposure over time)."""
    i = math.floor(t)
    f = t - i
    f = f * f * (3.0 - 2.0 * f)
    a = float(_hash(np.array([i]), np.array([7]), seed)[0])
    b = float(_hash(np.array([i + 1]), np.array([7]), seed)[0])
    return 2.0 * (a + (b - a) * f) - 1.0


def band(x: np.ndarray, lo: float, hi: float, fp: np.ndarray) -> np.ndarray:
    """Coverage of the interval [lo, hi] by a pixel of width fp centred at x (box filter)."""
    fp = np.maximum(fp, 1e-4)
    return np.clip((np.minimum(x + 0.5 * fp, hi) - np.maximum(x - 0.5 * fp, lo)) / fp, 0.0, 1.0).astype(np.float32)


def periodic_band(x: np.ndarray, period: float, lo: float, hi: float, fp: np.ndarray) -> np.ndarray:
    """Coverage of the repeated interval [lo, hi] + k * period; its mean where fp is large."""
    frac = np.mod(x, period)
    cov = band(frac, lo, hi, fp) + band(frac - period, lo, hi, fp) + band(frac + period, lo, hi, fp)
    w = np.clip(2.0 - 2.0 * fp / period, 0.0, 1.0)  # fade to the mean duty where unresolved
    return (w * np.minimum(cov, 1.0) + (1.0 - w) * ((hi - lo) / period)).astype(np.float32)


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return a + (b - a) * w[..., None]


# --------------------------------------------------------------------------- world


@dataclass
class RoadMap:
    """The driven path resampled every `ds` metres, and a raster of the nearest vertex."""

    xy: np.ndarray  # (V, 2) vertices in G
    z: np.ndarray  # (V,) road height
    tangent: np.ndarray  # (V, 2) unit
    grade: np.ndarray  # (V,) dz/ds
    s: np.ndarray  # (V,) arc length
    origin: np.ndarray  # (2,) raster corner
    cell: float
    nearest: np.ndarray  # (rows, cols) int32 vertex index; row = y, col = x

    def vertex_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        rows, cols = self.nearest.shape
        c = np.clip(((x - self.origin[0]) / self.cell).astype(np.int64), 0, cols - 1)
        r = np.clip(((y - self.origin[1]) / self.cell).astype(np.int64), 0, rows - 1)
        return self.nearest[r, c]

    def coords(self, x: np.ndarray, y: np.ndarray, vi: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road coordinates (d lateral, left positive; s along; h height) of ground points."""
        if vi is None:
            vi = self.vertex_at(x, y)
        ex = x - self.xy[vi, 0]
        ey = y - self.xy[vi, 1]
        tx, ty = self.tangent[vi, 0], self.tangent[vi, 1]
        along = ex * tx + ey * ty
        lateral = tx * ey - ty * ex
        return lateral, self.s[vi] + along, self.z[vi] + self.grade[vi] * along


def build_road_map(positions_g: np.ndarray, forward_g: np.ndarray, margin: float, ds: float = 0.5, max_cells: float = 8e6) -> RoadMap:
    """Road vertices under the camera path (extended straight at both ends) and the
    nearest-vertex raster covering them with `margin` metres around."""
    ground = positions_g - np.array([0.0, 0.0, CAMERA_HEIGHT])
    step = np.linalg.norm(np.diff(ground[:, :2], axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(step)])
    keep = np.concatenate([[True], np.diff(dist) > 1e-3])
    ground, dist = ground[keep], dist[keep]
    if dist[-1] < 1.0:
        # A (nearly) stationary sequence: a straight road along the camera's heading.
        head = forward_g[0, :2] / max(np.linalg.norm(forward_g[0, :2]), 1e-9)
        ground = np.stack([ground[0], ground[0] + np.r_[head, 0.0]])
        dist = np.array([0.0, 1.0])
    s = np.arange(0.0, dist[-1] + 1e-9, ds)
    pts = np.stack([np.interp(s, dist, ground[:, k]) for k in range(3)], -1)

    # Extend straight past both ends so the road continues as far as the camera can see.
    def extension(end: np.ndarray, before: np.ndarray, length: float) -> np.ndarray:
        direction = end[:2] - before[:2]
        direction /= max(np.linalg.norm(direction), 1e-9)
        steps = np.arange(1, int(length / ds) + 1) * ds
        return np.column_stack([end[0] + steps * direction[0], end[1] + steps * direction[1], np.full_like(steps, end[2])])

    back = min(len(pts) - 1, int(5.0 / ds))
    tail = extension(pts[-1], pts[-1 - back], margin)
    head = extension(pts[0], pts[back], margin)[::-1]
    pts = np.concatenate([head, pts, tail])
    # Smooth away pose jitter (KITTI) before taking tangents; 2 m (xy) and 5 m (z).
    xy = gaussian_filter1d(pts[:, :2], 2.0 / ds, axis=0, mode="nearest")
    z = gaussian_filter1d(pts[:, 2], 5.0 / ds, mode="nearest")
    tangent = np.gradient(xy, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)]) - len(head) * ds
    grade = np.gradient(z) / np.maximum(np.gradient(arc), 1e-6)

    lo = xy.min(0) - margin
    hi = xy.max(0) + margin
    cell = ds
    while np.prod((hi - lo) / cell) > max_cells or np.max((hi - lo) / cell) > 32000:
        cell *= 1.25
    cols, rows = (np.ceil((hi - lo) / cell)).astype(int)
    seeds = np.ones((rows, cols), np.uint8)
    vc = np.clip(((xy[:, 0] - lo[0]) / cell).astype(int), 0, cols - 1)
    vr = np.clip(((xy[:, 1] - lo[1]) / cell).astype(int), 0, rows - 1)
    seeds[vr, vc] = 0
    _, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(labels.max()) + 1, np.int32)
    lut[labels[vr, vc]] = np.arange(len(xy), dtype=np.int32)
    nearest = lut[labels]
    return RoadMap(xy, z, tangent, grade, arc, lo, cell, nearest)


@dataclass
class Boxes:
    """Oriented boxes (yaw about z) in G."""

    center: np.ndarray  # (M, 3)
    half: np.ndarray  # (M, 3) half extents along local x (road direction), y, z
    yaw: np.ndarray  # (M,)
    kind: np.ndarray  # (M,) int
    color: np.ndarray  # (M, 3) float32 base colour
    param: np.ndarray  # (M, 4) float32 texture parameters (per kind)

    def __len__(self) -> int:
        return len(self.yaw)


@dataclass(frozen=True)
class WorldConfig:
    view_distance: float = 120.0  # m; nothing farther is drawn (fog reaches full density)
    fog_start: float = 20.0  # m
    fog_scale: float = 90.0  # m
    object_density: float = 1.0  # objects per metre of road, relative to the default
    objects: bool = True  # False: road, terrain and sky only (tests)


@dataclass
class World:
    seed: int
    road: RoadMap
    boxes: Boxes
    box_index: object  # scipy cKDTree over box centres (xy)
    box_radius: np.ndarray  # (M,) horizontal half diagonal
    sun: np.ndarray  # (3,) unit vector towards the sun in G
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    config: WorldConfig = field(default_factory=WorldConfig)

    def max_box_radius(self) -> float:
        return float(self.box_radius.max()) if len(self.box_radius) else 0.0


_WALL_COLOURS = np.array(
    [[0.82, 0.78, 0.70], [0.90, 0.88, 0.84], [0.62, 0.60, 0.58], [0.66, 0.36, 0.28], [0.86, 0.76, 0.52], [0.55, 0.62, 0.66], [0.74, 0.66, 0.58]],
    np.float32,
)
_CAR_COLOURS = np.array(
    [[0.75, 0.75, 0.76], [0.12, 0.12, 0.13], [0.88, 0.88, 0.88], [0.55, 0.08, 0.08], [0.10, 0.20, 0.45], [0.35, 0.36, 0.38], [0.60, 0.55, 0.35]],
    np.float32,
)


class _ObjectPlacer:
    """Places objects beside the road, zone by zone, checking they stay off every road."""

    def __init__(self, road: RoadMap, rng: np.random.Generator, density: float):
        self.road = road
        self.rng = rng
        self.density = max(density, 1e-3)
        self.out: list[tuple] = []

    def clear_of_road(self, center: np.ndarray, half: np.ndarray, yaw: float, clearance: float) -> bool:
        """True if no sample of the footprint lies on an asphalt band (+ clearance) of any
        nearby part of the path (loops and revisits included)."""
        nx = max(2, int(2 * half[0]) + 2)
        ny = max(2, int(2 * half[1]) + 2)
        u, v = np.meshgrid(np.linspace(-half[0], half[0], nx), np.linspace(-half[1], half[1], ny))
        c, s = math.cos(yaw), math.sin(yaw)
        x = center[0] + c * u - s * v
        y = center[1] + s * u + c * v
        d, _, _ = self.road.coords(x.ravel(), y.ravel())
        return not np.any((d > ROAD_RIGHT - clearance) & (d < ROAD_LEFT + clearance))

    def add(self, vi: int, along: float, lateral: float, half, z_bottom: float, kind: int, color, param=(0, 0, 0, 0), clearance=0.3, yaw_offset=0.0) -> bool:
        road = self.road
        t = road.tangent[vi]
        n = np.array([-t[1], t[0]])
        xy = road.xy[vi] + t * along + n * lateral
        half = np.asarray(half, float)
        yaw = math.atan2(t[1], t[0]) + yaw_offset
        if not self.clear_of_road(xy, half, yaw, clearance):
            return False
        center = np.array([xy[0], xy[1], z_bottom + half[2]])
        self.out.append((center, half, yaw, kind, np.asarray(color, np.float32), np.asarray(param, np.float32)))
        return True

    def building(self, vi: int, side: int, edge: float, zone: str) -> float:
        rng = self.rng
        length = rng.uniform(8.0, 25.0) if zone == "urban" else rng.uniform(7.0, 12.0)
        depth = rng.uniform(8.0, 14.0)
        height = rng.uniform(8.0, 20.0) if zone == "urban" else rng.uniform(5.0, 8.0)
        setback = rng.uniform(0.3, 3.0) if zone == "urban" else rng.uniform(3.0, 10.0)
        lateral = side * (edge + CURB_WIDTH + SIDEWALK_WIDTH + setback + 0.5 * depth)
        z0 = self.road.z[vi] - 1.0  # sunk 1 m so the base never floats over the terrain
        color = _WALL_COLOURS[rng.integers(len(_WALL_COLOURS))] * rng.uniform(0.85, 1.1)
        # param: window spacing (m), floor height (m), window width fraction, texture seed
        param = (rng.uniform(2.2, 3.6), rng.uniform(2.9, 3.5), rng.uniform(0.35, 0.6), rng.integers(1 << 20))
        self.add(vi, 0.5 * length, lateral, (0.5 * length, 0.5 * depth, 0.5 * (height + 1.0)), z0, BUILDING, color, param, clearance=CURB_WIDTH + SIDEWALK_WIDTH)
        return length + (rng.uniform(0.0, 2.0) if zone == "urban" else rng.uniform(4.0, 15.0))

    def tree(self, vi: int, side: int, edge: float) -> float:
        rng = self.rng
        lateral = side * (edge + CURB_WIDTH + rng.uniform(0.8, 2.0) + (SIDEWALK_WIDTH if rng.random() < 0.5 else 0.0))
        z0 = self.road.z[vi] - 0.5
        trunk_h = rng.uniform(2.0, 3.5)
        width = rng.uniform(2.5, 5.0)
        if self.add(vi, 0.0, lateral, (0.18, 0.18, 0.5 * (trunk_h + 1.0)), z0, TRUNK, (0.35, 0.26, 0.18), clearance=0.2):
            crown = rng.uniform(2.5, 5.0)
            green = np.array([0.22, 0.42, 0.16]) * rng.uniform(0.7, 1.2)
            self.add(vi, 0.0, lateral, (0.5 * width, 0.5 * width * rng.uniform(0.8, 1.2), 0.5 * crown), z0 + 0.5 + trunk_h, CANOPY, green,
                     (0, 0, 0, rng.integers(1 << 20)), clearance=-0.5, yaw_offset=rng.uniform(0, math.pi / 2))
        return rng.uniform(6.0, 16.0)

    def pole(self, vi: int, side: int, edge: float) -> float:
        rng = self.rng
        lateral = side * (edge + 0.45)
        z0 = self.road.z[vi] - 0.5
        height = rng.uniform(5.0, 8.0)
        self.add(vi, 0.0, lateral, (0.12, 0.12, 0.5 * (height + 0.5)), z0, POLE, (0.55, 0.56, 0.58), clearance=0.25)
        if rng.random() < 0.4:
            # A sign panel facing the traffic: thin along the road, 0.8 m wide.
            colour = [(0.8, 0.1, 0.1), (0.1, 0.25, 0.7), (0.9, 0.9, 0.9), (0.95, 0.75, 0.1)][rng.integers(4)]
            self.add(vi, -0.15, lateral, (0.04, 0.4, 0.35), z0 + 0.5 + rng.uniform(1.8, 2.8), SIGN, colour, clearance=0.0)
        return rng.uniform(20.0, 45.0)

    def car(self, vi: int, side: int, edge: float) -> float:
        rng = self.rng
        lateral = side * (edge + 0.95)
        z0 = self.road.z[vi] - 0.3
        colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
        self.add(vi, 2.2, lateral, (2.2, 0.9, 0.5 * 1.75), z0, CAR, colour, (0, 0, 0, rng.integers(1 << 20)), clearance=-0.15)
        return rng.uniform(5.0, 9.0)

    def wall(self, vi: int, side: int, edge: float) -> float:
        rng = self.rng
        length = rng.uniform(5.0, 20.0)
        lateral = side * (edge + CURB_WIDTH + SIDEWALK_WIDTH + rng.uniform(0.3, 1.5))
        z0 = self.road.z[vi] - 0.5
        hedge = rng.random() < 0.5
        colour = (0.18, 0.35, 0.14) if hedge else _WALL_COLOURS[rng.integers(len(_WALL_COLOURS))] * 0.9
        self.add(vi, 0.5 * length, lateral, (0.5 * length, 0.25 if not hedge else 0.5, 0.5 * (rng.uniform(0.8, 1.8) + 0.5)), z0,
                 CANOPY if hedge else WALL, colour, (0, 0, 0, rng.integers(1 << 20)), clearance=0.5)
        return length + rng.uniform(1.0, 8.0)

    @staticmethod
    def empty() -> Boxes:
        return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int), np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32))

    def place_all(self) -> Boxes:
        road, rng = self.road, self.rng
        # Zones along the road, shared by both sides.
        zone_s = [road.s[0]]
        zone_kind = []
        while zone_s[-1] < road.s[-1]:
            zone_kind.append(rng.choice(["urban", "suburban", "rural"], p=[0.45, 0.35, 0.2]))
            zone_s.append(zone_s[-1] + rng.uniform(150.0, 500.0))
        zone_s = np.array(zone_s)
        for side in (-1, 1):
            edge = -ROAD_RIGHT if side < 0 else ROAD_LEFT
            # Each kind of object runs in its own lane of distance so that rows of buildings,
            # trees, poles and parked cars interleave.
            for kind in ("building", "tree", "pole", "car", "wall"):
                s = road.s[0] + rng.uniform(0.0, 10.0)
                while s < road.s[-1]:
                    vi = min(int(np.searchsorted(road.s, s)), len(road.s) - 1)
                    zone = zone_kind[min(int(np.searchsorted(zone_s, s, side="right")) - 1, len(zone_kind) - 1)]
                    step = self._place(kind, zone, vi, side, edge)
                    s += step / self.density
        if not self.out:
            return self.empty()
        center, half, yaw, kind, color, param = zip(*self.out)
        return Boxes(np.array(center), np.array(half), np.array(yaw), np.array(kind), np.array(color, np.float32), np.array(param, np.float32))

    def _place(self, kind: str, zone: str, vi: int, side: int, edge: float) -> float:
        rng = self.rng
        # Probability that an object of this kind stands at this spot, per zone.
        presence = {
            "building": {"urban": 0.9, "suburban": 0.6, "rural": 0.08},
            "tree": {"urban": 0.35, "suburban": 0.7, "rural": 0.8},
            "pole": {"urban": 0.9, "suburban": 0.8, "rural": 0.6},
            "car": {"urban": 0.35, "suburban": 0.15, "rural": 0.0},
            "wall": {"urban": 0.1, "suburban": 0.35, "rural": 0.1},
        }[kind][zone]
        if rng.random() >= presence:
            return {"building": 12.0, "tree": 10.0, "pole": 30.0, "car": 12.0, "wall": 15.0}[kind]
        if kind == "building":
            return self.building(vi, side, edge, zone)
        if kind == "tree":
            return self.tree(vi, side, edge)
        if kind == "pole":
            return self.pole(vi, side, edge)
        if kind == "car":
            return self.car(vi, side, edge) if side < 0 or rng.random() < 0.5 else 8.0
        return self.wall(vi, side, edge)


def build_world(poses_world: np.ndarray, seed: int, config: WorldConfig | None = None) -> World:
    """A static world along the camera trajectory `poses_world` (F, 4, 4), from `seed`."""
    from scipy.spatial import cKDTree

    config = config or WorldConfig()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x57A71C]))
    pos_g = poses_world[:, :3, 3] @ WORLD_TO_RENDER.T
    fwd_g = poses_world[:, :3, 2] @ WORLD_TO_RENDER.T
    road = build_road_map(pos_g, fwd_g, margin=config.view_distance + 40.0)
    placer = _ObjectPlacer(road, rng, config.object_density)
    boxes = placer.place_all() if config.objects else placer.empty()
    radius = np.hypot(boxes.half[:, 0], boxes.half[:, 1]) if len(boxes) else np.zeros(0)
    index = cKDTree(boxes.center[:, :2]) if len(boxes) else None
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    elevation = math.radians(rng.uniform(25.0, 60.0))
    sun = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    horizon = np.array([0.78, 0.82, 0.86], np.float32) * rng.uniform(0.9, 1.05)
    zenith = np.array([0.30, 0.50, 0.85], np.float32) * rng.uniform(0.85, 1.1)
    return World(int(seed), road, boxes, index, radius, sun, horizon, zenith, config)


# --------------------------------------------------------------------------- renderer


@dataclass
class RenderOutput:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    # (H, W) float32 camera-frame z (m); inf for sky. Per output pixel the harmonic mean
    # over its sub-samples (sky counting as 1/z = 0), the average that flow (~1/z) needs.
    depth: np.ndarray


# Corners in the order (sx, sy, sz) for sx, sy, sz in +-1, and the box edges between them.
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
_BOX_EDGES = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


class Renderer:
    """Renders frames of a World for a camera. Deterministic: the sensor noise of a frame
    depends on the world seed and the frame index only."""

    def __init__(self, world: World, intrinsics: CameraIntrinsics, supersample: int = 2):
        self.world = world
        self.intr = intrinsics
        self.ss = max(1, int(supersample))
        self.ray_intr = intrinsics.scaled(self.ss)
        ri = self.ray_intr
        u = np.arange(ri.width, dtype=np.float64)
        v = np.arange(ri.height, dtype=np.float64)
        self.xn = np.broadcast_to(((u - ri.cx) / ri.fx)[None, :], (ri.height, ri.width))
        self.yn = np.broadcast_to(((v - ri.cy) / ri.fy)[:, None], (ri.height, ri.width))
        # Footprint of one output pixel at unit depth (geometric mean of the two axes).
        self.pixel_angle = 1.0 / math.sqrt(intrinsics.fx * intrinsics.fy)
        r2 = ((u[None, :] - ri.cx) / ri.width) ** 2 + ((v[:, None] - ri.cy) / ri.height) ** 2
        self.vignette = (1.0 - 0.35 * r2).astype(np.float32)[..., None]

    # ----------------------------------------------------------------- lighting

    def lighting(self, time_s: float) -> tuple[float, float]:
        """(exposure gain, sun strength) at a time: slow auto-exposure drift and passing
        clouds, smooth over seconds so consecutive frames differ by a few percent."""
        seed = self.world.seed
        gain = math.exp(0.18 * smooth_noise_1d(time_s / 12.0, seed + 11))
        sun = 0.55 * (0.75 + 0.25 * smooth_noise_1d(time_s / 7.0, seed + 23))
        return gain, sun

    # ----------------------------------------------------------------- geometry

    def _rays(self, pose_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        rot = WORLD_TO_RENDER @ pose_world[:3, :3]
        origin = WORLD_TO_RENDER @ pose_world[:3, 3]
        dx = rot[0, 0] * self.xn + rot[0, 1] * self.yn + rot[0, 2]
        dy = rot[1, 0] * self.xn + rot[1, 1] * self.yn + rot[1, 2]
        dz = rot[2, 0] * self.xn + rot[2, 1] * self.yn + rot[2, 2]
        return rot, origin, dx, dy, dz

    def _ground(self, origin: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth of the terrain hit per ray (inf if none within view), and the vertex index.

        The terrain is the tangent plane of the nearest road vertex. Every ray starts on the
        plane under the camera; rays whose hit lies nearer to another vertex re-intersect
        with that vertex's plane, until the vertex no longer changes (2-3 rounds on gentle
        slopes; only the rays still moving are recomputed)."""
        road = self.world.road
        far = self.world.config.view_distance * 1.3
        shape = dx.shape
        dx, dy, dz = dx.ravel(), dy.ravel(), dz.ravel()
        v0 = int(road.vertex_at(np.array([origin[0]]), np.array([origin[1]]))[0])

        def intersect(vi, ddx, ddy, ddz):
            g = road.grade[vi]
            bx = g * road.tangent[vi, 0]
            by = g * road.tangent[vi, 1]
            # Plane z = z_i + bx (x - x_i) + by (y - y_i) against the ray origin + t d.
            num = road.z[vi] + bx * (origin[0] - road.xy[vi, 0]) + by * (origin[1] - road.xy[vi, 1]) - origin[2]
            den = ddz - bx * ddx - by * ddy
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where((den < -1e-6) & (num < 0), num / den, np.inf)
            return np.where(t <= far, t, np.inf)

        t = intersect(v0, dx, dy, dz)
        vi = np.full(t.shape, v0, np.int32)
        active = np.flatnonzero(np.isfinite(t))
        for _ in range(4):
            if active.size == 0:
                break
            ta = t[active]
            hit = np.isfinite(ta)
            active, ta = active[hit], ta[hit]
            new = road.vertex_at(origin[0] + ta * dx[active], origin[1] + ta * dy[active])
            moved = new != vi[active]
            active = active[moved]
            vi[active] = new[moved]
            t[active] = intersect(vi[active], dx[active], dy[active], dz[active])
        return t.reshape(shape), vi.reshape(shape)

    def _visible_boxes(self, rot: np.ndarray, origin: np.ndarray) -> np.ndarray:
        world = self.world
        if world.box_index is None:
            return np.zeros(0, int)
        radius = world.config.view_distance + world.max_box_radius()
        cand = np.array(world.box_index.query_ball_point(origin[:2], radius), dtype=int)
        if len(cand) == 0:
            return cand
        rel = world.boxes.center[cand] - origin
        forward = rel @ rot[:, 2]  # camera-frame depth of the centre
        reach = np.linalg.norm(world.boxes.half[cand], axis=1)
        return np.sort(cand[forward > -reach])

    def _box_rects(self, rot: np.ndarray, origin: np.ndarray, cand: np.ndarray, near: float) -> list[tuple[int, tuple[int, int, int, int], float]]:
        """(box, pixel rectangle (r0, r1, c0, c1) its projection covers, nearest camera
        depth of its corners) for the candidate boxes, nearest first. Boxes wholly in front
        of the near plane are projected together; the few that straddle it (beside the
        camera) are clipped against it edge by edge."""
        boxes = self.world.boxes
        if len(cand) == 0:
            return []
        c, s = np.cos(boxes.yaw[cand]), np.sin(boxes.yaw[cand])
        local = boxes.half[cand][:, None, :] * _CORNER_SIGNS[None]  # (K, 8, 3)
        wx = c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
        wy = s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
        world = np.stack([wx, wy, local[..., 2]], -1) + (boxes.center[cand] - origin)[:, None, :]
        cam = world @ rot  # (K, 8, 3): camera-frame corners
        z = cam[..., 2]
        ri = self.ray_intr
        out = []
        front = z.min(axis=1) >= near
        if front.any():
            u = ri.fx * cam[front, :, 0] / z[front] + ri.cx
            v = ri.fy * cam[front, :, 1] / z[front] + ri.cy
            rect = np.stack([np.floor(v.min(1)), np.ceil(v.max(1)) + 1, np.floor(u.min(1)), np.ceil(u.max(1)) + 1], -1)
            for b, r, zmin in zip(cand[front], rect, z[front].min(axis=1)):
                out.append((int(b), r, float(zmin)))
        for k in np.flatnonzero(~front & (z.max(axis=1) >= near)):
            corners, zk = cam[k], z[k]
            pts = [corners[zk >= near]]
            for i, j in _BOX_EDGES:
                if (zk[i] - near) * (zk[j] - near) < 0:
                    w = (near - zk[i]) / (zk[j] - zk[i])
                    pts.append((corners[i] + w * (corners[j] - corners[i]))[None])
            p = np.concatenate(pts)
            u = ri.fx * p[:, 0] / p[:, 2] + ri.cx
            v = ri.fy * p[:, 1] / p[:, 2] + ri.cy
            out.append((int(cand[k]), np.array([np.floor(v.min()), np.ceil(v.max()) + 1, np.floor(u.min()), np.ceil(u.max()) + 1]), near))
        rects = []
        for b, r, zmin in out:
            r0, r1 = max(int(r[0]), 0), min(int(r[1]), ri.height)
            c0, c1 = max(int(r[2]), 0), min(int(r[3]), ri.width)
            if r0 < r1 and c0 < c1:
                rects.append((b, (r0, r1, c0, c1), zmin))
        rects.sort(key=lambda item: item[2])
        return rects

    def _boxes(self, rot, origin, dx, dy, dz, t_ground) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest surface per ray after the boxes: depth (ground or box; inf if none), box
        index (-1 where the ground or nothing is nearer), entry face (0..5 = -x, +x, -y, +y,
        -z, +z in box coordinates). Boxes are tested nearest first, each only on its
        projected rectangle, and skipped when everything there is already nearer."""
        shape = dx.shape
        t_best = t_ground.copy()
        box_id = np.full(shape, -1, np.int32)
        face = np.zeros(shape, np.int8)
        near = 0.05
        boxes = self.world.boxes
        for b, (r0, r1, c0, c1), zmin in self._box_rects(rot, origin, self._visible_boxes(rot, origin), near):
            sub = t_best[r0:r1, c0:c1]
            if zmin > sub.max():
                continue
            ddx, ddy, ddz = dx[r0:r1, c0:c1], dy[r0:r1, c0:c1], dz[r0:r1, c0:c1]
            c, s = math.cos(boxes.yaw[b]), math.sin(boxes.yaw[b])
            ox, oy, oz = origin - boxes.center[b]
            lo = (c * ox + s * oy, -s * ox + c * oy, oz)
            ld = (c * ddx + s * ddy, -s * ddx + c * ddy, ddz)
            tmin = []
            tmax = []
            with np.errstate(divide="ignore", invalid="ignore"):
                for axis in range(3):
                    inv = 1.0 / ld[axis]
                    t1 = (-boxes.half[b, axis] - lo[axis]) * inv
                    t2 = (boxes.half[b, axis] - lo[axis]) * inv
                    tmin.append(np.minimum(t1, t2))
                    tmax.append(np.maximum(t1, t2))
            t_near = np.maximum(np.maximum(tmin[0], tmin[1]), tmin[2])
            t_far = np.minimum(np.minimum(tmax[0], tmax[1]), tmax[2])
            hit = (t_near <= t_far) & (t_near > near) & (t_near < sub)
            if not hit.any():
                continue
            axis = np.where(tmin[0] >= np.maximum(tmin[1], tmin[2]), 0, np.where(tmin[1] >= tmin[2], 1, 2))
            # The entry face is on the side the ray comes from: the - face if it travels +.
            positive = np.choose(axis, ld) < 0
            sub[hit] = t_near[hit]
            box_id[r0:r1, c0:c1][hit] = b
            face[r0:r1, c0:c1][hit] = (2 * axis + positive)[hit]
        return t_best, box_id, face

    # ----------------------------------------------------------------- shading

    def _shade_ground(self, xr, yr, origin, vi, fp, sun_strength) -> np.ndarray:
        """Colour of ground points origin + (xr, yr) (offsets from the camera, metres)."""
        road = self.world.road
        seed = self.world.seed
        d, s, _ = road.coords(origin[0] + xr, origin[1] + yr, vi)
        o = (float(origin[0]), float(origin[1]))
        fine = fbm(xr, yr, seed + 1, (0.7, 2.3, 7.0, 19.0), fp, origin=o)
        coarse = fbm(xr, yr, seed + 2, (0.05, 0.15, 0.4), fp, gain=0.7, origin=o)
        # Asphalt: grey with grain, darker repair patches and a worn lighter wheel track.
        asphalt = 0.33 + 0.10 * fine + 0.08 * coarse
        track = band(np.abs(d - 0.0), 0.55, 1.0, fp) * 0.04
        asphalt = (asphalt + track)[..., None] * np.array([1.0, 1.0, 1.04], np.float32)
        # Lane markings: dashed centre (3 m on, 6 m off), solid edges.
        paint = band(d, CENTRE_LINE - 0.07, CENTRE_LINE + 0.07, fp) * periodic_band(s, 9.0, 0.0, 3.0, fp)
        paint = paint + band(d, ROAD_RIGHT + 0.15, ROAD_RIGHT + 0.3, fp) + band(d, ROAD_LEFT - 0.3, ROAD_LEFT - 0.15, fp)
        paint = np.minimum(paint, 1.0) * (0.85 + 0.15 * fine)
        colour = _mix(asphalt, np.full_like(asphalt, 0.82), paint)
        # Curb and sidewalk (same on both sides; offset measured outward from the asphalt).
        out = np.where(d < 0.5 * (ROAD_RIGHT + ROAD_LEFT), ROAD_RIGHT - d, d - ROAD_LEFT)
        curb = band(out, 0.0, CURB_WIDTH, fp)
        walk = band(out, CURB_WIDTH, CURB_WIDTH + SIDEWALK_WIDTH, fp)
        tile = 0.5
        tile_id = _hash(np.floor(s / tile).astype(np.int64), np.floor(out / tile).astype(np.int64), seed + 3)
        joints = 1.0 - 0.35 * (1.0 - periodic_band(s, tile, 0.03, tile - 0.03, fp) * periodic_band(out, tile, 0.03, tile - 0.03, fp))
        tile_w = octave_weight(1.0 / tile, fp)
        paving = (0.55 + 0.12 * (tile_w * (tile_id - 0.5)) + 0.06 * fine) * joints
        paving = paving[..., None] * np.array([1.0, 0.97, 0.93], np.float32)
        curb_col = (0.68 + 0.05 * fine)[..., None] * np.ones(3, np.float32)
        grass_n = fbm(xr, yr, seed + 4, (0.08, 0.3, 1.1, 4.0, 13.0), fp, origin=o)
        grass = np.stack([0.30 + 0.18 * grass_n + 0.10 * coarse, 0.42 + 0.16 * grass_n, 0.17 + 0.08 * grass_n], -1)
        beyond = band(out, CURB_WIDTH + SIDEWALK_WIDTH, 1e9, fp)
        colour = _mix(colour, curb_col, curb)
        colour = _mix(colour, paving, walk)
        colour = _mix(colour, grass, beyond)
        light = 0.55 + sun_strength * max(self.world.sun[2], 0.0)
        return colour * np.float32(light)

    def _face_light(self, sun_strength: float) -> np.ndarray:
        """(M, 6) Lambertian sun + ambient (+ a little sky light on top faces) per box face.
        Face 2a+1 is entered travelling along -axis, i.e. through the + face, whose outward
        normal is +e_axis (-e_axis for face 2a)."""
        boxes = self.world.boxes
        c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
        sun = self.world.sun
        light = np.empty((len(boxes), 6), np.float32)
        for face in range(6):
            axis, sign = face // 2, (1.0 if face % 2 == 1 else -1.0)
            nl = np.zeros(3)
            nl[axis] = sign
            nx = c * nl[0] - s * nl[1]
            ny = s * nl[0] + c * nl[1]
            lambert = np.maximum(nx * sun[0] + ny * sun[1] + nl[2] * sun[2], 0.0)
            light[:, face] = 0.55 + 0.1 * nl[2] + sun_strength * lambert
        return light

    def _shade_boxes(self, rx, ry, rz, origin, box_id, face, fp, sun_strength) -> np.ndarray:
        """Colour of box points origin + (rx, ry, rz) on faces `face` of boxes `box_id`."""
        boxes = self.world.boxes
        b = box_id
        yaw_c, yaw_s = np.cos(boxes.yaw).astype(np.float32), np.sin(boxes.yaw).astype(np.float32)
        rel = (boxes.center - origin).astype(np.float32)
        c, s = yaw_c[b], yaw_s[b]
        ex, ey, ez = rx - rel[b, 0], ry - rel[b, 1], rz - rel[b, 2]
        lx, ly, lz = c * ex + s * ey, -s * ex + c * ey, ez
        half = boxes.half.astype(np.float32)[b]
        axis = face // 2
        # Face coordinates: u along the face, v up from the box's base.
        side_x = axis == 0
        u = np.where(side_x, ly + half[:, 1], lx + half[:, 0])
        v = np.where(axis == 2, ly + half[:, 1], lz + half[:, 2])
        kind = boxes.kind[b]
        base = boxes.color[b]
        param = boxes.param[b]
        tex_seed = param[:, 3].astype(np.int64)
        colour = base.copy()
        seed = self.world.seed

        grain = fbm(u + 17.0 * axis, v + 31.0 * (tex_seed % 97), seed + 5, (0.5, 1.7, 6.0, 18.0), fp)
        bld = kind == BUILDING
        if bld.any():
            colour[bld] = self._facade(u[bld], v[bld], axis[bld], fp[bld], base[bld], param[bld], grain[bld], tex_seed[bld])
        leaves = kind == CANOPY
        if leaves.any():
            n = fbm(u[leaves] + 3.1 * tex_seed[leaves], v[leaves] + 11.0 * axis[leaves], seed + 6, (0.6, 2.0, 5.5, 14.0), fp[leaves], gain=0.8)
            colour[leaves] = base[leaves] * (0.75 + 0.9 * n)[:, None]
        car = kind == CAR
        if car.any():
            glass = band(v[car], 1.05, 1.55, fp[car]) * (axis[car] != 2)
            body = base[car] * (0.9 + 0.1 * grain[car])[:, None]
            colour[car] = _mix(body, np.full_like(body, 0.12), glass.astype(np.float32))
        other = ~(bld | leaves | car)
        if other.any():
            colour[other] = base[other] * (0.85 + 0.3 * grain[other])[:, None]

        return colour * self._face_light(sun_strength)[b, face][:, None]

    @staticmethod
    def _facade(u, v, axis, fp, base, param, grain, tex_seed) -> np.ndarray:
        spacing, floor_h, win_frac = param[:, 0], param[:, 1], param[:, 2]
        fu = fp / spacing
        fv = fp / floor_h
        col = periodic_band(u / spacing, 1.0, 0.5 - 0.5 * win_frac, 0.5 + 0.5 * win_frac, fu)
        row = periodic_band(v / floor_h, 1.0, 0.35, 0.8, fv) * band(v, 0.8, 1e9, fp)
        window = (col * row * (axis != 2)).astype(np.float32)
        wall = base * (0.88 + 0.22 * grain)[:, None]
        # Glass: dark, a little sky reflection varying per window.
        glass_tone = 0.14 + 0.1 * _hash(np.floor(u / spacing).astype(np.int64) + 1000 * tex_seed, np.floor(v / floor_h).astype(np.int64), 9)
        glass = np.stack([glass_tone, glass_tone * 1.1, glass_tone * 1.3], -1)
        roof = np.where((axis == 2)[:, None], np.float32(0.35) * np.ones_like(base), wall)
        return _mix(roof, glass, window)

    def _shade_sky(self, dx, dy, dz) -> np.ndarray:
        world = self.world
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        elev = dz / norm
        w = np.clip(elev * 2.5, 0.0, 1.0) ** 0.7
        colour = _mix(np.broadcast_to(world.sky_horizon, elev.shape + (3,)), np.broadcast_to(world.sky_zenith, elev.shape + (3,)), w.astype(np.float32))
        # Clouds on a virtual dome: coordinates depend on the direction only.
        lift = np.maximum(elev, 0.0) + 0.12
        cu, cv = dx / norm / lift, dy / norm / lift
        ang_fp = self.pixel_angle / lift**2
        cloud = fbm(cu * 1.5, cv * 1.5, world.seed + 7, (1.0, 2.5, 6.0, 15.0), ang_fp, gain=0.55)
        cover = np.clip((cloud + 0.05) * 3.0, 0.0, 1.0) * np.clip(elev * 8.0, 0.0, 1.0)
        return _mix(colour, np.full_like(colour, 0.95), cover.astype(np.float32))

    # ----------------------------------------------------------------- frame

    def render(
        self,
        pose_world: np.ndarray,
        frame_index: int,
        time_s: float | None = None,
        noise: bool = True,
        lighting: tuple[float, float] | None = None,
    ) -> RenderOutput:
        """One frame for a camera pose (camera -> world, KITTI convention)."""
        world = self.world
        cfg = world.config
        time_s = frame_index * 0.1 if time_s is None else time_s
        gain, sun_strength = lighting if lighting is not None else self.lighting(time_s)
        rot, origin, dx, dy, dz = self._rays(pose_world)
        t_ground, vi = self._ground(origin, dx, dy, dz)
        t, box_id, face = self._boxes(rot, origin, dx, dy, dz, t_ground)
        boxm = box_id >= 0
        ground = ~boxm & np.isfinite(t_ground)
        sky = ~(ground | boxm)

        colour = np.empty(dx.shape + (3,), np.float32)
        ray_len = np.sqrt(dx * dx + dy * dy + dz * dz)
        if ground.any():
            tg = t_ground[ground]
            cos_inc = np.maximum(np.abs(dz[ground]) / ray_len[ground], 0.02)
            fp = (tg * ray_len[ground] * self.pixel_angle / np.sqrt(cos_inc)).astype(np.float32)
            colour[ground] = self._shade_ground(tg * dx[ground], tg * dy[ground], origin, vi[ground], fp, sun_strength)
        if boxm.any():
            tb = t[boxm]
            fp = (tb * ray_len[boxm] * self.pixel_angle * 1.4).astype(np.float32)
            colour[boxm] = self._shade_boxes(
                (tb * dx[boxm]).astype(np.float32), (tb * dy[boxm]).astype(np.float32), (tb * dz[boxm]).astype(np.float32),
                origin, box_id[boxm], face[boxm], fp, sun_strength,
            )
        if sky.any():
            colour[sky] = self._shade_sky(dx[sky], dy[sky], dz[sky])

        # Aerial perspective: fog towards the horizon colour; full at the view distance so
        # that objects entering the culling radius fade in instead of popping up.
        dist = np.where(sky, 0.0, t * ray_len)
        fog = 1.0 - np.exp(-np.maximum(dist - cfg.fog_start, 0.0) / cfg.fog_scale)
        fog = np.maximum(fog, np.clip((dist - (cfg.view_distance - 25.0)) / 25.0, 0.0, 1.0))
        colour = _mix(colour, np.broadcast_to(world.sky_horizon, colour.shape), fog.astype(np.float32))
        colour *= self.vignette * np.float32(gain)

        out_size = (self.intr.width, self.intr.height)
        inv_depth = np.where(np.isfinite(t) & ~sky, 1.0 / t, 0.0).astype(np.float32)
        if self.ss > 1:
            colour = cv2.resize(colour, out_size, interpolation=cv2.INTER_AREA)
            inv_depth = cv2.resize(inv_depth, out_size, interpolation=cv2.INTER_AREA)
        if noise:
            rng = np.random.default_rng(np.random.SeedSequence([world.seed, 0x0415E, frame_index]))
            colour = np.clip(colour, 0.0, 1.0)
            sigma = np.sqrt(0.006**2 + 0.0003 * colour)
            colour = colour + sigma * rng.standard_normal(colour.shape, dtype=np.float32)
        image = np.clip(np.rint(np.clip(colour, 0.0, 1.0) * 255.0), 0, 255).astype(np.uint8)
        with np.errstate(divide="ignore"):
            depth = np.where(inv_depth > 0, 1.0 / inv_depth, np.inf).astype(np.float32)
        return RenderOutput(image, depth)
