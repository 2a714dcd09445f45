"""Trajectories the simulator drives along: shipped KITTI ground truth and procedural routes.

Every trajectory is expressed like KITTI ground truth: camera-0 poses ``[N, 4, 4]`` in the
frame of the first camera (camera axes x right, y down, z forward), so the ground plane is the
camera's x-z plane. The simulator only uses the 2-D part (``xy`` = camera x, z) and the heading;
heights come from the simulated ground.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from c2f_jax.datasets.io import read_kitti_poses, read_times

KITTI_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
TRAIN_TRAJECTORIES = ("01", "03", "04", "09", "10")
EVAL_TRAJECTORIES = ("00", "02", "05", "06", "07")
PROCEDURAL_PREFIX = "proc"
REVISIT_SUFFIX = "+revisit"


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A driven path: ``poses`` ``[N, 4, 4]`` camera-0 -> world (KITTI convention), ``times`` ``[N]``."""

    name: str
    poses: np.ndarray
    times: np.ndarray

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def xy(self) -> np.ndarray:
        """``[N, 2]`` ground-plane positions (camera x, z)."""
        return self.poses[:, [0, 2], 3]

    @property
    def heading(self) -> np.ndarray:
        """``[N]`` heading angle in the ground plane (radians, from +x towards +z)."""
        forward = self.poses[:, :3, 2]
        return np.arctan2(forward[:, 2], forward[:, 0])

    def subsample(self, stride: int = 1, limit: int | None = None) -> Trajectory:
        """Every ``stride``-th pose, at most ``limit`` of them."""
        sel = slice(0, None if limit is None else limit * stride, stride)
        return dataclasses.replace(self, poses=self.poses[sel], times=self.times[sel])


def _data_dir() -> Path:
    return Path(str(resources.files("c2f_jax") / "data" / "kitti"))


def available_trajectories() -> tuple[str, ...]:
    """Names accepted by :func:`get_trajectory` (procedural ones: ``"proc<seed>"``; any of them
    followed by ``"+revisit"``: see :func:`with_revisits`)."""
    return KITTI_SEQUENCES + (f"{PROCEDURAL_PREFIX}<seed>", f"<name>{REVISIT_SUFFIX}")


def load_kitti_trajectory(name: str) -> Trajectory:
    """The shipped KITTI ground truth of sequence ``name`` (``"00"`` .. ``"10"``, no ``"08"``)."""
    name = f"{int(name):02d}" if str(name).isdigit() else str(name)
    poses_path = _data_dir() / "poses" / f"{name}.txt"
    if name not in KITTI_SEQUENCES or not poses_path.is_file():
        raise FileNotFoundError(
            f"{poses_path}: no shipped KITTI trajectory {name!r}; available: {KITTI_SEQUENCES}"
        )
    poses = read_kitti_poses(poses_path)
    times = read_times(_data_dir() / "times" / f"{name}.txt")
    if len(times) != len(poses):
        raise ValueError(f"{poses_path}: {len(poses)} poses but {len(times)} timestamps")
    return Trajectory(name, poses, times)


def get_trajectory(name: str | Trajectory) -> Trajectory:
    """A KITTI sequence name, ``"proc<seed>"`` for a procedural route, or a Trajectory as is."""
    if isinstance(name, Trajectory):
        return name
    if str(name).endswith(REVISIT_SUFFIX):
        return with_revisits(get_trajectory(str(name)[: -len(REVISIT_SUFFIX)]))
    if str(name).startswith(PROCEDURAL_PREFIX):
        seed = str(name)[len(PROCEDURAL_PREFIX) :]
        if not seed.isdigit():
            raise ValueError(f"procedural trajectory {name!r}: expected 'proc<integer seed>'")
        return procedural_route(int(seed))
    return load_kitti_trajectory(name)


def poses_from_path(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Level camera poses ``[N, 4, 4]`` at ground positions ``xy`` ``[N, 2]`` facing ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    poses = np.zeros((len(xy), 4, 4))
    poses[:, 0, 0], poses[:, 2, 0] = s, -c  # camera x (right)
    poses[:, 1, 1] = 1.0  # camera y (down)
    poses[:, 0, 2], poses[:, 2, 2] = c, s  # camera z (forward)
    poses[:, 0, 3], poses[:, 2, 3] = xy[:, 0], xy[:, 1]
    poses[:, 3, 3] = 1.0
    return poses


def with_revisits(
    trajectory: Trajectory,
    back_offset: tuple[float, float] = (2.5, 3.5),
    again_offset: float = 1.5,
    gap_s: float = 120.0,
) -> Trajectory:
    """``trajectory`` driven three times: as recorded, back in reverse, and forward again.

    The way back keeps ``back_offset`` metres (varying slowly within the range) to the left of
    the recorded path, as on the opposite lane of a two-way street; the third pass wanders
    within ``again_offset`` metres of it. Each pass starts ``gap_s`` seconds after the previous
    one ends, so parked cars and pedestrians differ between visits. Turns a drive without loops
    (KITTI 01, 03, 04, 10) into one with same-direction and reverse revisits everywhere; the name
    gets ``"+revisit"``.
    """
    xy, heading = trajectory.xy, trajectory.heading
    left = np.stack([-np.sin(heading), np.cos(heading)], 1)
    n = len(trajectory)
    u = np.arange(n) / 10.0  # a slow wave in frames (about a lane change a minute at 10 Hz)
    lo, hi = back_offset
    back = lo + (hi - lo) * 0.5 * (1.0 + np.sin(u / 7.0))
    again = again_offset * np.sin(u / 11.0 + 1.0)
    passes = [
        trajectory.poses,
        poses_from_path((xy + left * back[:, None])[::-1], heading[::-1] + np.pi),
        poses_from_path(xy + left * again[:, None], heading),
    ]
    duration = float(trajectory.times[-1] - trajectory.times[0]) + gap_s
    times = [trajectory.times + k * duration for k in range(3)]
    return Trajectory(
        f"{trajectory.name}{REVISIT_SUFFIX}", np.concatenate(passes), np.concatenate(times)
    )


# --- procedural routes -------------------------------------------------------------------------


def _road_network(rng: np.random.Generator, nx: int, ny: int, spacing: float):
    """Jittered grid of intersections and the surviving street edges (kept connected)."""
    gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], 1) * spacing
    nodes = nodes + rng.uniform(-0.2, 0.2, nodes.shape) * spacing
    edges = []
    for i in range(nx):
        for j in range(ny):
            a = i * ny + j
            if i + 1 < nx:
                edges.append((a, (i + 1) * ny + j))
            if j + 1 < ny:
                edges.append((a, a + 1))
    keep = rng.random(len(edges)) > 0.2
    adj: dict[int, set[int]] = {k: set() for k in range(len(nodes))}
    for (a, b), k in zip(edges, keep):
        if k:
            adj[a].add(b)
            adj[b].add(a)
    for a, b in edges:  # reconnect dead ends so every intersection has two streets
        if len(adj[a]) < 2 or len(adj[b]) < 2:
            adj[a].add(b)
            adj[b].add(a)
    return nodes, adj


def _walk(rng: np.random.Generator, adj, start: int, hops: int) -> list[int]:
    """Random walk preferring streets driven least, never U-turning (so revisits happen both ways)."""
    route, prev = [start], -1
    used: dict[tuple[int, int], int] = {}
    for _ in range(hops):
        here = route[-1]
        options = [n for n in sorted(adj[here]) if n != prev] or sorted(adj[here])
        counts = np.array([used.get((min(here, n), max(here, n)), 0) for n in options], float)
        weights = np.exp(-1.5 * counts)
        nxt = options[rng.choice(len(options), p=weights / weights.sum())]
        used[(min(here, nxt), max(here, nxt))] = used.get((min(here, nxt), max(here, nxt)), 0) + 1
        prev = here
        route.append(nxt)
    return route


def _smooth_corners(points: np.ndarray, radius: float) -> np.ndarray:
    """Replace each interior corner of a polyline by a quadratic arc of about ``radius``."""
    out = [points[0]]
    for a, b, c in zip(points[:-2], points[1:-1], points[2:]):
        la, lc = np.linalg.norm(b - a), np.linalg.norm(c - b)
        r = min(radius, 0.45 * la, 0.45 * lc)
        p0 = b + (a - b) / max(la, 1e-9) * r
        p1 = b + (c - b) / max(lc, 1e-9) * r
        u = np.linspace(0, 1, 12)[:, None]
        out.extend((1 - u) ** 2 * p0 + 2 * u * (1 - u) * b + u**2 * p1)
    out.append(points[-1])
    return np.asarray(out)


def resample_polyline(
    points: np.ndarray, step: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` metres along a polyline ``[M, 2]`` -> (``[N, 2]``, arc length ``[N]``)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, points = s[keep], points[keep]
    query = np.arange(0.0, s[-1], float(step)) if np.isscalar(step) else np.asarray(step)
    return np.stack([np.interp(query, s, points[:, k]) for k in (0, 1)], 1), query


def procedural_route(
    seed: int,
    duration_s: float = 300.0,
    blocks: tuple[int, int] = (5, 5),
    spacing: float = 160.0,
    speed: float = 9.0,
    rate_hz: float = 10.0,
) -> Trajectory:
    """A drive of ``duration_s`` seconds over a random street grid, in the KITTI pose convention.

    The route is a random walk over the network, so it revisits intersections and streets, some
    in the opposite direction. The car keeps to the right lane (1.75 m right of the centreline,
    sometimes the outer lane at 5.25 m) and its speed varies slowly, stopping now and then.
    """
    rng = np.random.default_rng([seed, 7331])
    nodes, adj = _road_network(rng, *blocks, spacing)
    hops = int(duration_s * speed / spacing * 1.5) + 4
    route = _walk(rng, adj, int(rng.integers(len(nodes))), hops)
    center = _smooth_corners(nodes[route], radius=14.0)
    dense, s = resample_polyline(center, 0.25)
    tangent = np.gradient(dense, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal_right = np.stack([tangent[:, 1], -tangent[:, 0]], 1)
    lane = np.where(np.sin(s / 410.0 + rng.uniform(0, 6.3)) > 0.7, 5.25, 1.75)
    lane = np.convolve(lane, np.ones(81) / 81, mode="same")  # lane changes over 20 m
    lane[:40], lane[-40:] = lane[40], lane[-41]
    driven = dense + normal_right * lane[:, None]

    times = np.arange(int(duration_s * rate_hz)) / rate_hz
    phase = rng.uniform(0, 2 * np.pi, 3)
    v = speed * (
        1.0 + 0.35 * np.sin(times / 23.0 + phase[0]) + 0.15 * np.sin(times / 7.0 + phase[1])
    )
    v = np.where(np.sin(times / 41.0 + phase[2]) > 0.93, 0.0, v)  # occasional stops
    travelled = np.concatenate([[0.0], np.cumsum(v[:-1] / rate_hz)])
    path, path_s = resample_polyline(driven, 0.25)
    travelled = np.minimum(travelled, path_s[-1] - 1.0)
    xy = np.stack([np.interp(travelled, path_s, path[:, k]) for k in (0, 1)], 1)
    ahead = np.stack([np.interp(travelled + 1.0, path_s, path[:, k]) for k in (0, 1)], 1)
    heading = np.arctan2(ahead[:, 1] - xy[:, 1], ahead[:, 0] - xy[:, 0])
    origin = poses_from_path(xy[:1], heading[:1])[0]
    poses = np.linalg.inv(origin)[None] @ poses_from_path(xy, heading)
    return Trajectory(f"{PROCEDURAL_PREFIX}{seed}", poses, times)
