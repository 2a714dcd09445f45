"""Rotating multi-beam LiDAR: sensor presets and the jitted ray caster.

The caster works on blocks: rays ``[S, R, 3]`` (one azimuth sector per row) against the
primitives culled for that sector ``[S, P, F]`` (table layout of :mod:`c2f_jax.sim.world`) and a
ground plane. Shapes are bucketed by the caller, so it compiles once per bucket.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

_BIG = 1e9


@dataclass(frozen=True)
class LidarConfig:
    """A rotating LiDAR. ``elevations_deg``: one per beam; ``columns`` firings per turn.

    ``group_edges_deg`` split the beams by elevation: beams below an edge see the ground within
    a short range, so they are cast only against nearby primitives; beams above an edge miss
    low objects, so those are left out too.
    """

    name: str
    elevations_deg: tuple[float, ...]
    columns: int
    max_range: float = 120.0
    min_range: float = 2.5
    height: float = 1.73
    range_noise: float = 0.02
    dropout: float = 0.03
    sectors: int = 64
    group_edges_deg: tuple[float, ...] = (-11.0, -6.0, -2.5, -1.0, 0.3)

    def __post_init__(self):
        if self.columns % self.sectors:
            raise ValueError(
                f"lidar {self.name}: columns {self.columns} not divisible by sectors {self.sectors}"
            )

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)


def _hdl64_elevations() -> tuple[float, ...]:
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.8, 32)
    return tuple(float(e) for e in np.concatenate([upper, lower]))


PRESETS: dict[str, LidarConfig] = {
    "hdl64": LidarConfig("hdl64", _hdl64_elevations(), 2048),
    "vlp32": LidarConfig(
        "vlp32", tuple(float(e) for e in np.linspace(15.0, -25.0, 32)), 1800, 200.0, sectors=60
    ),
    "vlp16": LidarConfig(
        "vlp16", tuple(float(e) for e in np.linspace(15.0, -15.0, 16)), 1800, 100.0, sectors=60
    ),
    "tiny": LidarConfig(
        "tiny", tuple(float(e) for e in np.linspace(2.0, -24.0, 8)), 128, 80.0, sectors=16
    ),
}


def get_lidar(sensor: str | LidarConfig) -> LidarConfig:
    """A preset name (``hdl64``, ``vlp32``, ``vlp16``, ``tiny``) or a LidarConfig as is."""
    if isinstance(sensor, LidarConfig):
        return sensor
    if sensor not in PRESETS:
        raise ValueError(f"unknown sensor {sensor!r}; presets: {sorted(PRESETS)}")
    return PRESETS[sensor]


def ray_directions(lidar: LidarConfig) -> np.ndarray:
    """Unit directions ``[beams, columns, 3]`` in the sensor frame (x forward, y left, z up);
    column 0 looks backwards and the azimuth decreases (clockwise turn, as the HDL-64E)."""
    el = np.deg2rad(np.asarray(lidar.elevations_deg))[:, None]
    az = np.pi - 2 * np.pi * (np.arange(lidar.columns) + 0.5) / lidar.columns
    az = az[None, :]
    return np.stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], -1
    )


def sector_azimuths(lidar: LidarConfig) -> tuple[np.ndarray, float]:
    """Centre azimuth ``[S]`` of each sector (sensor frame) and the sector half width (rad)."""
    per = lidar.columns // lidar.sectors
    az = np.pi - 2 * np.pi * (np.arange(lidar.columns) + 0.5) / lidar.columns
    return az.reshape(lidar.sectors, per).mean(1), np.pi / lidar.sectors


class BeamGroup(NamedTuple):
    """Beams ``beams`` with elevations in ``[low_deg, high_deg]`` and their horizontal ``reach``."""

    beams: np.ndarray
    reach: float
    low_deg: float
    high_deg: float


def beam_groups(lidar: LidarConfig) -> list[BeamGroup]:
    """Beam index sets by elevation and the horizontal reach of each (ground occludes beyond)."""
    el = np.asarray(lidar.elevations_deg)
    edges = [-np.inf, *lidar.group_edges_deg, np.inf]
    groups = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        idx = np.nonzero((el >= lo) & (el < hi))[0]
        if len(idx) == 0:
            continue
        top = el[idx].max() + 0.2  # the sensor is level with the ground plane it is cast against
        reach = lidar.max_range
        if top < 0:
            reach = min(reach, lidar.height / np.tan(np.deg2rad(-top)) * 1.05 + 1.0)
        groups.append(BeamGroup(idx, float(reach), float(el[idx].min()), float(el[idx].max())))
    return groups


def _unpack(d, p):
    dx, dy, dz = (d[:, k : k + 1] for k in range(3))
    cx, cy, cz, ax, ay, az, c, s = (p[None, :, k] for k in range(1, 9))
    return dx, dy, dz, -cx, -cy, -cz, ax, ay, az, c, s


def hit_boxes(d, p):
    """Entry distance ``[R, P]`` of rays ``d`` ``[R, 3]`` (from the origin) into yawed boxes
    ``p`` ``[P, F]`` (inf where missed): slab test in the box frame."""
    dx, dy, dz, ox, oy, oz, ax, ay, az, c, s = _unpack(d, p)
    lx, ly = c * ox + s * oy, -s * ox + c * oy
    ddx, ddy = c * dx + s * dy, -s * dx + c * dy
    near, far = None, None
    for o, dd, h in ((lx, ddx, ax), (ly, ddy, ay), (oz, dz, az)):
        inv = 1.0 / jnp.where(jnp.abs(dd) < 1e-9, 1e-9, dd)
        t1, t2 = (-h - o) * inv, (h - o) * inv
        lo, hi = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
        near = lo if near is None else jnp.maximum(near, lo)
        far = hi if far is None else jnp.minimum(far, hi)
    return jnp.where((near <= far) & (near > 0), near, jnp.inf)


def hit_cylinders(d, p):
    """Like :func:`hit_boxes` for vertical cylinders (radius ``ax``, half height ``az``)."""
    dx, dy, dz, ox, oy, oz, r, _, az, _, _ = _unpack(d, p)
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    disc = b * b - a * (ox * ox + oy * oy - r * r)
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, 1e-12)
    ok = (disc >= 0) & (t_side > 0) & (jnp.abs(oz + t_side * dz) <= az)
    t_side = jnp.where(ok, t_side, jnp.inf)
    t_cap = (az - oz) / jnp.where(dz < -1e-9, dz, -1e-9)
    ex, ey = ox + t_cap * dx, oy + t_cap * dy
    t_cap = jnp.where((oz > az) & (t_cap > 0) & (ex * ex + ey * ey <= r * r), t_cap, jnp.inf)
    return jnp.minimum(t_side, t_cap)


def hit_ellipsoids(d, p):
    """Like :func:`hit_boxes` for vertical-axis ellipsoids (semi-axes ``ax, ax, az``)."""
    dx, dy, dz, ox, oy, oz, a, _, az, _, _ = _unpack(d, p)
    k = a / az
    ozk, dzk = oz * k, dz * k
    aa = dx * dx + dy * dy + dzk * dzk
    bb = ox * dx + oy * dy + ozk * dzk
    disc = bb * bb - aa * (ox * ox + oy * oy + ozk * ozk - a * a)
    t = (-bb - jnp.sqrt(jnp.maximum(disc, 0.0))) / aa
    return jnp.where((disc >= 0) & (t > 0), t, jnp.inf)


HIT = (hit_boxes, hit_cylinders, hit_ellipsoids)


def _nearest(d, tables):
    """Nearest hit over the per-type tables: range, reflectivity, kind (each ``[R]``)."""
    best_t, best_refl, best_kind = None, None, None
    for hit, p in zip(HIT, tables):
        t = hit(d, p)
        j = jnp.argmin(t, axis=1)
        t = jnp.take_along_axis(t, j[:, None], 1)[:, 0]
        refl, kind = p[j, 9], p[j, 10]
        if best_t is None:
            best_t, best_refl, best_kind = t, refl, kind
        else:
            closer = t < best_t
            best_t = jnp.where(closer, t, best_t)
            best_refl = jnp.where(closer, refl, best_refl)
            best_kind = jnp.where(closer, kind, best_kind)
    return best_t, best_refl, best_kind


@functools.partial(jax.jit, static_argnames=("max_range",))
def cast_block(dirs, rotation, boxes, cylinders, ellipsoids, ground, max_range: float):
    """Cast rays from the sensor origin.

    dirs: ``[S, R, 3]`` sensor-frame directions; rotation: ``[3, 3]`` sensor -> world axes;
    boxes / cylinders / ellipsoids: ``[S, P_type, F]`` primitives of each type culled per
    sector, relative to the sensor (world axes); ground: ``[3]`` ``(z0, gx, gy)`` of the plane
    ``z = z0 + gx x + gy y``. Returns range ``[S, R]`` (inf: no return within ``max_range``),
    reflectivity ``[S, R]`` and hit kind ``[S, R]`` int32 (0 none, 1 ground, else the table's).
    """
    world = dirs @ rotation.T

    def one(d, b, c, e):
        t_obj, refl, kind = _nearest(d, (b, c, e))
        denom = d[:, 2] - ground[1] * d[:, 0] - ground[2] * d[:, 1]
        down = denom < -1e-6
        t_gnd = jnp.where(down, ground[0] / jnp.where(down, denom, -1.0), jnp.inf)
        obj = t_obj < t_gnd
        rng = jnp.minimum(t_obj, t_gnd)
        hit = rng <= max_range
        kind = jnp.where(obj, kind.astype(jnp.int32), 1)
        return jnp.where(hit, rng, jnp.inf), jnp.where(obj, refl, 0.25), jnp.where(hit, kind, 0)

    return jax.vmap(one)(world, boxes, cylinders, ellipsoids)
