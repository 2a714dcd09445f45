"""One scan: sensor pose on the simulated ground, visit-dependent objects, culling, casting, noise.

Sensor poses: the camera keeps the trajectory's ground position (camera x, z) and heading, the
LiDAR sits 0.27 m behind it and 1.73 m over the simulated ground, tilted with the local slope.
Poses are returned in the KITTI convention (world = camera-0 frame, y down).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax.datasets.io import NOMINAL_KITTI_TR
from c2f_jax.sim.lidar import (
    BeamGroup,
    LidarConfig,
    beam_groups,
    cast_block,
    ray_directions,
    sector_azimuths,
)
from c2f_jax.sim.trajectories import Trajectory
from c2f_jax.sim.world import (
    BOX,
    CYLINDER,
    ELLIPSOID,
    MOVING,
    F,
    World,
    footprint_radius,
    hash_uniform,
    present,
)

# Bump when the world or sensor model changes what a render contains: cached renders of an
# older version are then never reused (their cache folders carry the version in their name).
RENDER_VERSION = 2

# sim (X = cam x, Y = cam z, Z up) -> KITTI camera-0 world (x right, y down, z forward)
SIM_TO_KITTI = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])
MIN_BUCKET = 4


@dataclass(frozen=True)
class SensorPoses:
    """Per-scan sensor poses in the sim frame ``[N, 4, 4]`` and in KITTI convention
    (``velo``: LiDAR -> world, ``cam``: camera-0 -> world, with ``cam = velo @ inv(Tr)``)."""

    sim: np.ndarray
    velo: np.ndarray
    cam: np.ndarray


def sensor_poses(world: World, trajectory: Trajectory, lidar: LidarConfig) -> SensorPoses:
    """Where each scan of ``trajectory`` is rendered from."""
    cam_xy = trajectory.xy
    head = trajectory.heading
    _, grad = world.ground(cam_xy)
    normal = np.concatenate([-grad, np.ones((len(grad), 1))], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    fwd = np.stack([np.cos(head), np.sin(head), np.zeros_like(head)], 1)
    fwd -= (fwd * normal).sum(1, keepdims=True) * normal
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    left = np.cross(normal, fwd)
    rot = np.stack([fwd, left, normal], 2)  # columns: sensor x, y, z in sim axes
    cam_in_velo = -NOMINAL_KITTI_TR[:3, :3].T @ NOMINAL_KITTI_TR[:3, 3]
    shift = rot @ cam_in_velo  # camera position minus velodyne position, sim axes
    velo_xy = cam_xy - shift[:, :2]
    ground_z, _ = world.ground(velo_xy)
    sim = np.tile(np.eye(4), (len(cam_xy), 1, 1))
    sim[:, :3, :3] = rot
    sim[:, :2, 3] = velo_xy
    sim[:, 2, 3] = ground_z + lidar.height
    velo = SIM_TO_KITTI[None] @ sim
    cam = velo @ np.linalg.inv(NOMINAL_KITTI_TR)[None]
    return SensorPoses(sim, velo, cam)


def moving_vehicles(world: World, ego_s: float, time: float, seed: int) -> np.ndarray:
    """Boxes ``[V, F]`` of traffic around the ego car at arc length ``ego_s`` and ``time``:
    a lead and a following car in the ego lane and oncoming cars in the left lane."""
    rng_keys = np.arange(5)
    u = hash_uniform(seed, rng_keys, 31)
    epoch = np.floor(time / (40.0 + 30.0 * u)).astype(np.int64)
    on = hash_uniform(seed, rng_keys, epoch, 33) < np.array([0.5, 0.3, 0.45, 0.45, 0.45])
    gap_lead = 14.0 + 9.0 * np.sin(time / (9.0 + 5.0 * u[0]) + 6.0 * u[1])
    gap_back = -(12.0 + 6.0 * np.sin(time / (11.0 + 4.0 * u[1]) + 6.0 * u[2]))
    oncoming = 90.0 - np.mod(time * 18.0 + 180.0 * u[2:], 180.0)
    along = np.array([gap_lead, gap_back, *oncoming])
    lateral = np.array([0.0, 0.0, 3.5, 3.5, 3.5])
    s = ego_s + along
    keep = on & (s > world.path_s[0] + 3) & (s < world.path_s[-1] - 3)
    if not keep.any():
        return np.zeros((0, F))
    s, lateral = s[keep], lateral[keep]
    x = np.interp(s, world.path_s, world.path[:, 0])
    y = np.interp(s, world.path_s, world.path[:, 1])
    x2 = np.interp(s + 1.0, world.path_s, world.path[:, 0])
    y2 = np.interp(s + 1.0, world.path_s, world.path[:, 1])
    yaw = np.arctan2(y2 - y, x2 - x)
    x, y = x - np.sin(yaw) * lateral, y + np.cos(yaw) * lateral
    g, _ = world.ground(np.stack([x, y], 1))
    n = len(s)
    body = np.zeros((n, F))
    body[:, 0] = BOX
    body[:, 1], body[:, 2], body[:, 3] = x, y, g + 0.9
    body[:, 4], body[:, 5], body[:, 6] = 2.3, 0.9, 0.6
    body[:, 7], body[:, 8] = np.cos(yaw), np.sin(yaw)
    body[:, 9], body[:, 10], body[:, 11] = 0.5, MOVING, -1
    cabin = body.copy()
    cabin[:, 3], cabin[:, 4], cabin[:, 6] = g + 1.75, 1.2, 0.25
    return np.concatenate([body, cabin])


def _bucket(n: int) -> int:
    return max(MIN_BUCKET, 1 << max(0, int(n) - 1).bit_length())


@dataclass(frozen=True, eq=False)
class ScanGeometry:
    """Per-sensor constants: directions regrouped into (beam group, sector) blocks."""

    lidar: LidarConfig
    dirs: np.ndarray  # [B, C, 3]
    groups: tuple[BeamGroup, ...]
    blocks: tuple[jax.Array, ...]  # per group [S, R_g, 3] (on device)
    ray_ids: tuple[np.ndarray, ...]  # per group [S, R_g] flat index into [B * C]
    sector_az: np.ndarray
    sector_half: float
    high_water: dict = dataclasses.field(default_factory=dict)  # table sizes used so far


def scan_geometry(lidar: LidarConfig) -> ScanGeometry:
    dirs = ray_directions(lidar)
    per = lidar.columns // lidar.sectors
    ids = np.arange(lidar.beams * lidar.columns).reshape(lidar.beams, lidar.sectors, per)
    blocks, ray_ids = [], []
    groups = tuple(beam_groups(lidar))
    for group in groups:
        sub = ids[group.beams].transpose(1, 0, 2).reshape(lidar.sectors, -1)
        ray_ids.append(sub)
        blocks.append(jnp.asarray(dirs.reshape(-1, 3)[sub], jnp.float32))
    az, half = sector_azimuths(lidar)
    return ScanGeometry(lidar, dirs, groups, tuple(blocks), tuple(ray_ids), az, half)


def _cull(rel: np.ndarray, yaw: float, tilt: float, geom: ScanGeometry, group: int):
    """Primitives ``rel`` ``[P, F]`` (sensor-relative) that beam group ``group`` can hit, per
    sector -> one ``[S, K_type, F]`` table per primitive type (``K`` bucketed, padded far away).

    Kept: within the group's reach, overlapping the sector in azimuth, and overlapping the
    group's elevation band (widened by the sensor ``tilt``, rad) in elevation."""
    beams = geom.groups[group]
    d = np.hypot(rel[:, 1], rel[:, 2])
    r = footprint_radius(rel) + 0.3
    near_d, far_d = np.maximum(d - r, 0.1), d + r
    top, bottom = rel[:, 3] + rel[:, 6], rel[:, 3] - rel[:, 6]
    el_max = np.arctan2(top, np.where(top > 0, near_d, far_d))
    el_min = np.arctan2(bottom, np.where(bottom < 0, near_d, far_d))
    margin = tilt + np.deg2rad(0.3)
    keep = (d - r <= beams.reach) & (el_max >= np.deg2rad(beams.low_deg) - margin)
    keep &= el_min <= np.deg2rad(beams.high_deg) + margin
    rel, d, r = rel[keep], d[keep], r[keep]
    phi = np.arctan2(rel[:, 2], rel[:, 1]) - yaw
    half = np.arcsin(np.clip(r / np.maximum(d, 1e-6), 0.0, 1.0)) + np.deg2rad(1.5)
    half = np.where(d <= r + 0.5, np.pi, half)
    diff = np.abs(np.angle(np.exp(1j * (geom.sector_az[None, :] - phi[:, None]))))
    member = diff <= half[:, None] + geom.sector_half  # [P, S]
    tables = []
    for typ in (BOX, CYLINDER, ELLIPSOID):
        sel = rel[:, 0] == typ
        rows, m = rel[sel], member[sel]
        key = (group, typ)
        floor = 4 if beams.reach < 20 else 16  # typical sizes: fewer compiles
        k = max(_bucket(m.sum(0).max(initial=0)), geom.high_water.get(key, floor))
        geom.high_water[key] = k  # never shrink: each table size compiles once
        out = np.zeros((geom.lidar.sectors, k, F), np.float32)
        out[..., 0], out[..., 1:3], out[..., 4:7] = typ, 1e6, 1e-3  # padding: tiny, far away
        if len(rows):
            order = np.argsort(~m, axis=0, kind="stable")[:k]  # [K', S]
            valid = np.take_along_axis(m, order, 0).T[..., None]
            out[:, : len(order)] = np.where(valid, rows[order.T], out[:, : len(order)])
        tables.append(out)
    return tuple(tables)


@dataclass(frozen=True)
class RenderedScan:
    """points ``[N, 3]`` float32 (sensor frame), intensity ``[N]``, kind ``[N]`` (1 ground,
    2 static, 3 parked, 4 pedestrian, 5 moving), ray ``[N]`` flat index into ``[beams * columns]``."""

    points: np.ndarray
    intensity: np.ndarray
    kind: np.ndarray
    ray: np.ndarray


def render_scan(
    world: World,
    geom: ScanGeometry,
    pose_sim: np.ndarray,
    time: float,
    ego_s: float,
    noise_key: tuple[int, ...],
) -> RenderedScan:
    """Render one scan from sensor pose ``pose_sim`` ``[4, 4]`` at visit ``time`` (s)."""
    lidar = geom.lidar
    origin = pose_sim[:3, 3]
    prims = world.prims
    keep = (
        np.hypot(prims[:, 1] - origin[0], prims[:, 2] - origin[1]) - footprint_radius(prims)
        < lidar.max_range
    )
    prims = prims[keep]
    prims = prims[present(world.slots, prims[:, 11], time, world.seed)]
    prims = np.concatenate([prims, moving_vehicles(world, ego_s, time, world.seed)])
    rel = prims.copy()
    rel[:, 1:4] -= origin
    rot = pose_sim[:3, :3]
    yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
    g0, grad = world.ground(origin[:2])
    ground = np.array([float(g0) - origin[2], grad[0], grad[1]], np.float32)
    n_rays = lidar.beams * lidar.columns
    rng_all = np.full(n_rays, np.inf, np.float32)
    refl_all = np.zeros(n_rays, np.float32)
    kind_all = np.zeros(n_rays, np.int32)
    rot32 = jnp.asarray(rot, jnp.float32)
    tilt = float(np.arccos(np.clip(rot[2, 2], -1.0, 1.0)))
    for group, (dirs, ids) in enumerate(zip(geom.blocks, geom.ray_ids)):
        tables = _cull(rel, yaw, tilt, geom, group)
        t, refl, kind = cast_block(dirs, rot32, *tables, ground, float(lidar.max_range))
        rng_all[ids.ravel()] = np.asarray(t).ravel()
        refl_all[ids.ravel()] = np.asarray(refl).ravel()
        kind_all[ids.ravel()] = np.asarray(kind).ravel()
    rng = np.random.default_rng(noise_key)
    noisy = rng_all + rng.normal(0.0, lidar.range_noise, n_rays).astype(np.float32)
    keep = (
        np.isfinite(rng_all) & (rng_all >= lidar.min_range) & (rng.random(n_rays) >= lidar.dropout)
    )
    ray = np.nonzero(keep)[0]
    dirs = geom.dirs.reshape(-1, 3)[ray]
    points = (dirs * noisy[ray, None]).astype(np.float32)
    falloff = 1.0 - 0.4 * np.minimum(rng_all[ray] / lidar.max_range, 1.0)
    intensity = np.clip(refl_all[ray] * falloff + rng.normal(0, 0.03, len(ray)), 0.0, 1.0)
    return RenderedScan(points, intensity.astype(np.float32), kind_all[ray].astype(np.int8), ray)
