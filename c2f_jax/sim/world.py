"""A procedural street world built around a trajectory, deterministic in a seed.

Sim frame: ``X`` = camera x, ``Y`` = camera z (the ground plane of the trajectory), ``Z`` up.
Everything is one table of primitives ``[P, F]`` (columns ``COLS``): oriented boxes (yaw only),
vertical cylinders and vertical-axis ellipsoids, standing on a gently sloped ground. Nothing is
placed within ``clearance`` of the driven path. Primitives with ``slot >= 0`` are there only on
some visits (parked cars, pedestrians): see :func:`present`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from c2f_jax.sim.trajectories import Trajectory, resample_polyline

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
# kind of a hit: 0 nothing, 1 ground, then these
STATIC, PARKED, PEDESTRIAN, MOVING = 2, 3, 4, 5
COLS = ("type", "cx", "cy", "cz", "ax", "ay", "az", "cos", "sin", "refl", "kind", "slot")
F = len(COLS)
URBAN, SUBURBAN, OPEN = 0, 1, 2
DISTRICTS = ("urban", "suburban", "open")


@dataclass(frozen=True)
class WorldConfig:
    """Knobs of the generator (metres, probabilities)."""

    clearance: float = 4.5  # half width kept free around the driven path
    sidewalk: float = 3.0
    district_cell: float = 230.0
    district_probs: tuple[float, float, float] = (0.35, 0.5, 0.15)
    slope_amplitude: float = 0.8
    raster: float = 0.5
    margin: float = 90.0
    parked_presence: tuple[float, float] = (0.3, 0.85)
    pedestrian_presence: tuple[float, float] = (0.1, 0.5)
    change_period_s: tuple[float, float] = (60.0, 300.0)


@dataclass(frozen=True, eq=False)
class World:
    """Primitive table ``prims`` ``[P, F]`` float64, visit-change slots ``slots`` ``[S, 3]``
    (presence probability, period s, phase s), ground ``waves`` ``[K, 4]`` (kx, ky, phase,
    amplitude) + ``ground_offset``, the driven path ``path`` ``[M, 2]`` with arc length ``path_s``."""

    prims: np.ndarray
    slots: np.ndarray
    waves: np.ndarray
    ground_offset: float
    path: np.ndarray
    path_s: np.ndarray
    seed: int
    config: WorldConfig

    def ground(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground height ``[...]`` and gradient ``[..., 2]`` at points ``xy`` ``[..., 2]``."""
        return ground_height(self.waves, self.ground_offset, xy)

    def district(self, xy: np.ndarray) -> np.ndarray:
        return district_of(xy, self.seed, self.config)


def ground_height(waves: np.ndarray, offset: float, xy: np.ndarray):
    xy = np.asarray(xy, dtype=np.float64)
    arg = xy[..., :1] * waves[:, 0] + xy[..., 1:2] * waves[:, 1] + waves[:, 2]
    height = (waves[:, 3] * np.sin(arg)).sum(-1) + offset
    grad = np.stack([(waves[:, 3] * waves[:, k] * np.cos(arg)).sum(-1) for k in (0, 1)], axis=-1)
    return height, grad


def hash_uniform(*keys) -> np.ndarray:
    """Deterministic uniform [0, 1) from integer arrays (splitmix64 mixing)."""
    h = np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        for key in keys:
            h = h ^ (
                np.asarray(key).astype(np.int64).astype(np.uint64) + np.uint64(0x632BE59BD9B4E019)
            )
            h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            h = h ^ (h >> np.uint64(31))
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def district_of(xy: np.ndarray, seed: int, config: WorldConfig) -> np.ndarray:
    """District (URBAN / SUBURBAN / OPEN) of ground points ``xy`` ``[..., 2]``: random per cell."""
    xy = np.asarray(xy, dtype=np.float64)
    warp = 40.0 * np.sin(xy[..., ::-1] / 97.0)
    cell = np.floor((xy + warp) / config.district_cell).astype(np.int64)
    u = hash_uniform(seed, cell[..., 0], cell[..., 1], 17)
    edges = np.cumsum(config.district_probs)[:-1]
    return np.searchsorted(edges, u, side="right")


def present(slots: np.ndarray, slot: np.ndarray, time: float, seed: int) -> np.ndarray:
    """Whether each change slot ``slot`` ``[P]`` (-1: always) is occupied at visit ``time`` (s)."""
    slot = np.asarray(slot).astype(np.int64)
    safe = np.maximum(slot, 0)
    prob, period, phase = (slots[safe, k] if len(slots) else np.ones(len(slot)) for k in range(3))
    epoch = np.floor((time + phase) / period).astype(np.int64)
    return (slot < 0) | (hash_uniform(seed, safe, epoch, 5) < prob)


# --- building the world ----------------------------------------------------------------------


class _Placer:
    """Collision bookkeeping on a raster: distance to the path and occupied cells."""

    def __init__(self, path: np.ndarray, config: WorldConfig):
        self.res = config.raster
        self.lo = path.min(0) - config.margin
        shape = np.ceil((path.max(0) + config.margin - self.lo) / self.res).astype(int) + 1
        on_path = np.zeros(shape, bool)
        dense, _ = resample_polyline(path, self.res / 2)
        ij = np.floor((dense - self.lo) / self.res).astype(int)
        on_path[ij[:, 0], ij[:, 1]] = True
        self.dist = ndimage.distance_transform_edt(~on_path).astype(np.float32) * self.res
        self.taken = np.zeros(shape, bool)
        self.shape = shape

    def _cells(self, pts: np.ndarray):
        ij = np.floor((pts - self.lo) / self.res).astype(int)
        inside = np.all((ij >= 0) & (ij < self.shape), axis=1)
        return ij[inside], inside.all()

    def distance(self, x: float, y: float) -> float:
        """Distance (m, raster accuracy) from ``(x, y)`` to the driven path."""
        ij, inside = self._cells(np.array([[x, y]]))
        return float(self.dist[ij[0, 0], ij[0, 1]]) if inside else 0.0

    def try_take(self, pts: np.ndarray, clearance: float) -> bool:
        """Claim the footprint sample points ``pts`` ``[K, 2]`` if free and off the road."""
        ij, inside = self._cells(pts)
        if not inside or len(ij) == 0:
            return False
        i, j = ij[:, 0], ij[:, 1]
        if self.dist[i, j].min() < clearance or self.taken[i, j].any():
            return False
        self.taken[i, j] = True
        return True


def box_footprint(cx, cy, hx, hy, c, s, pad=0.3, step=0.5) -> np.ndarray:
    """Sample points ``[K, 2]`` covering a yawed rectangle (plus ``pad``)."""
    u = np.arange(-hx - pad, hx + pad + 1e-9, step)
    v = np.arange(-hy - pad, hy + pad + 1e-9, step)
    u = np.append(u, hx + pad)
    v = np.append(v, hy + pad)
    uu, vv = (a.ravel() for a in np.meshgrid(u, v))
    return np.stack([cx + c * uu - s * vv, cy + s * uu + c * vv], 1)


class _Builder:
    def __init__(self, world_seed: int, path: np.ndarray, config: WorldConfig, waves, offset):
        self.rng = np.random.default_rng([world_seed, 4242])
        self.seed, self.config = world_seed, config
        self.placer = _Placer(path, config)
        self.waves, self.offset = waves, offset
        self.rows: list[list[float]] = []
        self.slots: list[tuple[float, float, float]] = []

    def ground_at(self, x, y) -> float:
        return float(ground_height(self.waves, self.offset, np.array([x, y]))[0])

    def new_slot(self, presence: tuple[float, float]) -> int:
        lo, hi = self.config.change_period_s
        period = self.rng.uniform(lo, hi)
        self.slots.append((self.rng.uniform(*presence), period, self.rng.uniform(0, period)))
        return len(self.slots) - 1

    def add(self, kind_type, cx, cy, cz, ax, ay, az, yaw, refl, kind=STATIC, slot=-1):
        self.rows.append(
            [kind_type, cx, cy, cz, ax, ay, az, np.cos(yaw), np.sin(yaw), refl, kind, slot]
        )

    def box(self, cx, cy, w, d, h, yaw, refl, clearance, kind=STATIC, slot=-1, z0=0.0) -> bool:
        """A ``w`` x ``d`` x ``h`` box standing on the ground (buried 1 m) if its footprint is free."""
        c, s = np.cos(yaw), np.sin(yaw)
        if not self.placer.try_take(box_footprint(cx, cy, w / 2, d / 2, c, s), clearance):
            return False
        g = self.ground_at(cx, cy)
        bottom = g - 1.0 if z0 == 0.0 else g + z0
        self.add(
            BOX,
            cx,
            cy,
            (bottom + g + h) / 2,
            w / 2,
            d / 2,
            (g + h - bottom) / 2,
            yaw,
            refl,
            kind,
            slot,
        )
        return True

    def tree(self, cx, cy, scale, clearance) -> bool:
        crown = 1.4 * scale + self.rng.uniform(0, 1.6)
        if not self.placer.try_take(box_footprint(cx, cy, 0.25, 0.25, 1.0, 0.0), clearance):
            return False
        crown = min(crown, self.placer.distance(cx, cy) - 3.5)  # branches stay off the road
        g = self.ground_at(cx, cy)
        trunk = 1.8 * scale + self.rng.uniform(0, 1.5)
        r = 0.12 + 0.06 * scale
        self.add(CYLINDER, cx, cy, g + (trunk - 1.0) / 2, r, r, (trunk + 1.0) / 2, 0.0, 0.35)
        height = crown * self.rng.uniform(0.9, 1.6)
        self.add(ELLIPSOID, cx, cy, g + trunk + 0.7 * height, crown, crown, height, 0.0, 0.2)
        return True

    def bush(self, cx, cy, size, clearance) -> bool:
        if not self.placer.try_take(box_footprint(cx, cy, size, size, 1.0, 0.0), clearance):
            return False
        g = self.ground_at(cx, cy)
        h = size * self.rng.uniform(0.5, 0.9)
        self.add(ELLIPSOID, cx, cy, g + 0.3 * h, size, size, h, 0.0, 0.2)
        return True

    def pole(self, cx, cy, clearance, sign: bool) -> bool:
        if not self.placer.try_take(box_footprint(cx, cy, 0.2, 0.2, 1.0, 0.0), clearance):
            return False
        g = self.ground_at(cx, cy)
        h = self.rng.uniform(4.0, 9.0)
        self.add(CYLINDER, cx, cy, g + (h - 1.0) / 2, 0.1, 0.1, (h + 1.0) / 2, 0.0, 0.6)
        if sign:
            self.add(BOX, cx, cy, g + h - 0.5, 0.4, 0.04, 0.35, self.rng.uniform(0, np.pi), 0.9)
        return True

    def car(self, cx, cy, yaw, clearance, kind, slot) -> bool:
        w, d = self.rng.uniform(3.8, 4.8), self.rng.uniform(1.7, 1.9)
        if not self.box(cx, cy, w, d, 0.9 + 0.3, yaw, 0.5, clearance, kind, slot, z0=0.3):
            return False
        g = self.ground_at(cx, cy)
        self.add(BOX, cx, cy, g + 1.45, w * 0.28, d / 2 * 0.9, 0.25, yaw, 0.3, kind, slot)
        return True

    def pedestrian(self, cx, cy, clearance, slot) -> bool:
        if not self.placer.try_take(box_footprint(cx, cy, 0.3, 0.3, 1.0, 0.0), clearance):
            return False
        g = self.ground_at(cx, cy)
        h = self.rng.uniform(1.5, 1.9)
        self.add(CYLINDER, cx, cy, g + h * 0.42, 0.22, 0.22, h * 0.42, 0.0, 0.4, PEDESTRIAN, slot)
        self.add(ELLIPSOID, cx, cy, g + h - 0.12, 0.12, 0.12, 0.13, 0.0, 0.4, PEDESTRIAN, slot)
        return True


def _frames(path: np.ndarray):
    """Points every metre along the path with unit tangent and left normal."""
    pts, s = resample_polyline(path, 1.0)
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    return pts, tangent, left, s


def _facades(b: _Builder, pts, tangent, left, districts, side: float):
    """Rows of buildings / houses / fences along one side of the path."""
    cfg, rng = b.config, b.rng
    k, n = 0, len(pts)
    house_types = [(10.0, 9.0, 6.5), (12.0, 10.0, 7.5), (9.0, 9.0, 9.0), (14.0, 11.0, 6.0)]
    while k < n:
        dist = districts[k]
        yaw = np.arctan2(tangent[k, 1], tangent[k, 0])
        if dist == URBAN:
            w, d, h = rng.uniform(8, 32), rng.uniform(10, 22), rng.uniform(8, 24)
            setback = rng.uniform(0.0, 2.5)
            gap = rng.uniform(0, 2) if rng.random() < 0.75 else rng.uniform(4, 14)
        elif dist == SUBURBAN:
            w, d, h = house_types[rng.integers(len(house_types))]
            setback = rng.uniform(4, 10)
            gap = rng.uniform(5, 12)
        else:
            w, d, h = rng.uniform(10, 25), rng.uniform(8, 14), rng.uniform(4, 8)
            setback = rng.uniform(8, 35)
            gap = rng.uniform(60, 220)
        centre = k + int(w / 2)
        if centre >= n:
            break
        offset = cfg.clearance + cfg.sidewalk + setback + d / 2
        c = pts[centre] + side * left[centre] * offset
        refl = rng.uniform(0.2, 0.8)
        if dist != OPEN or rng.random() < 0.5:
            b.box(c[0], c[1], w, d, h, yaw, refl, cfg.clearance + cfg.sidewalk)
        if dist != OPEN and rng.random() < 0.6:  # second row behind
            w2, d2 = w * rng.uniform(0.7, 1.3), d * rng.uniform(0.8, 1.5)
            c2 = c + side * left[centre] * (d / 2 + rng.uniform(4, 15) + d2 / 2)
            b.box(
                c2[0],
                c2[1],
                w2,
                d2,
                h * rng.uniform(0.7, 1.5),
                yaw,
                refl,
                cfg.clearance + cfg.sidewalk,
            )
        if dist == SUBURBAN and rng.random() < 0.85:  # front fence or hedge, with a driveway gap
            f = pts[centre] + side * left[centre] * (cfg.clearance + cfg.sidewalk - 0.1)
            hedge = rng.random() < 0.4
            b.box(
                f[0],
                f[1],
                w + gap - 3.5,
                0.8 if hedge else 0.1,
                1.6 if hedge else 1.1,
                yaw,
                0.25 if hedge else 0.6,
                cfg.clearance + 0.5,
            )
        for _ in range(2 if dist == SUBURBAN else 1):
            if dist != URBAN and rng.random() < 0.7:  # tree in the yard
                y = pts[min(centre + int(rng.uniform(-0.5, 0.5) * (w + gap)), n - 1)]
                y = y + side * left[centre] * (offset + rng.uniform(-d / 2 - 3, d / 2 + 6))
                b.tree(y[0], y[1], rng.uniform(1.0, 2.2), cfg.clearance + cfg.sidewalk)
        k += int(w + gap)


def _street_furniture(b: _Builder, pts, tangent, left, districts, side: float):
    """Parked cars, pedestrians, trees, poles and walls near the road edge."""
    cfg, rng = b.config, b.rng
    n = len(pts)
    k = int(rng.integers(0, 6))
    while k < n:
        dist = districts[k]
        yaw = np.arctan2(tangent[k, 1], tangent[k, 0])
        edge = pts[k] + side * left[k] * cfg.clearance
        out = side * left[k]
        tree_p = {URBAN: 0.15, SUBURBAN: 0.3, OPEN: 0.12}[dist]
        if rng.random() < tree_p:
            c = edge + out * (rng.uniform(1.8, 2.3) if dist != OPEN else rng.uniform(3, 25))
            b.tree(c[0], c[1], rng.uniform(0.8, 2.0), cfg.clearance)
        if dist != OPEN and rng.random() < (0.65 if dist == URBAN else 0.35):
            c = edge + out * 1.05
            slot = b.new_slot(cfg.parked_presence)
            b.car(
                c[0],
                c[1],
                yaw + (np.pi if rng.random() < 0.1 else 0),
                cfg.clearance - 0.6,
                PARKED,
                slot,
            )
        if dist != OPEN and rng.random() < (0.25 if dist == URBAN else 0.08):
            c = edge + out * rng.uniform(2.8, 4.5) + tangent[k] * rng.uniform(-2, 2)
            b.pedestrian(c[0], c[1], cfg.clearance, b.new_slot(cfg.pedestrian_presence))
        if rng.random() < {URBAN: 0.1, SUBURBAN: 0.09, OPEN: 0.035}[dist]:
            c = edge + out * 2.45
            b.pole(c[0], c[1], cfg.clearance, sign=rng.random() < 0.3)
        if dist != URBAN and rng.random() < (0.3 if dist == OPEN else 0.1):  # bushes
            c = edge + out * rng.uniform(1.5, 8.0) + tangent[k] * rng.uniform(-3, 3)
            b.bush(c[0], c[1], rng.uniform(0.8, 2.5), cfg.clearance)
        if dist == OPEN and rng.random() < 0.02:  # guard rail or wall segment
            length = rng.uniform(20, 80)
            c = pts[min(k + int(length / 2), n - 1)] + side * left[k] * (cfg.clearance + 0.7)
            wall = rng.random() < 0.3
            b.box(
                c[0],
                c[1],
                length,
                0.3 if wall else 0.1,
                2.5 if wall else 0.8,
                yaw,
                0.7,
                cfg.clearance,
            )
        k += 6


def build_world(
    trajectory: Trajectory, seed: int = 0, config: WorldConfig = WorldConfig()
) -> World:
    """The world around ``trajectory`` for world ``seed`` (same inputs -> same world)."""
    path = trajectory.xy.astype(np.float64)
    rng = np.random.default_rng([seed, 99])
    wavelength = rng.uniform(250, 700, 3)
    angle = rng.uniform(0, np.pi, 3)
    kvec = 2 * np.pi / wavelength
    waves = np.stack(
        [
            kvec * np.cos(angle),
            kvec * np.sin(angle),
            rng.uniform(0, 2 * np.pi, 3),
            config.slope_amplitude * np.array([1.0, 0.5, 0.3]),
        ],
        1,
    )
    base, _ = ground_height(waves, 0.0, path[0])
    b = _Builder(seed, path, config, waves, -float(base) - 1.65)
    pts, tangent, left, s = _frames(path)
    districts = district_of(pts, seed, config)
    for side in (1.0, -1.0):
        _facades(b, pts, tangent, left, districts, side)
    for side in (1.0, -1.0):
        _street_furniture(b, pts, tangent, left, districts, side)
    prims = np.asarray(b.rows, dtype=np.float64).reshape(-1, F)
    slots = np.asarray(b.slots, dtype=np.float64).reshape(-1, 3)
    return World(prims, slots, waves, -float(base) - 1.65, pts, s, seed, config)


def footprint_radius(prims: np.ndarray) -> np.ndarray:
    """Radius ``[P]`` of a vertical cylinder around each primitive's footprint."""
    return np.hypot(prims[:, 4], prims[:, 5])
