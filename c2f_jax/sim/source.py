"""In-memory streaming source: a simulated sequence with the loaders' sequence interface.

``SimSequence("00", seed=0)[i]`` renders scan ``i`` on the fly (or reads it from a disk cache
in the KITTI layout). Poses follow the KITTI loader: ``poses`` are LiDAR -> world with world =
camera-0 frame (y down), ``poses = camera_poses @ Tr``; ``positions_2d`` are camera x, z.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from c2f_jax.datasets.base import Scan
from c2f_jax.datasets.io import NOMINAL_KITTI_TR, read_kitti_bin, write_kitti_bin
from c2f_jax.paths import cache_dir
from c2f_jax.sim.lidar import LidarConfig, get_lidar
from c2f_jax.sim.render import (
    RENDER_VERSION,
    RenderedScan,
    render_scan,
    scan_geometry,
    sensor_poses,
)
from c2f_jax.sim.trajectories import Trajectory, get_trajectory
from c2f_jax.sim.world import World, WorldConfig, build_world

_WORLDS: dict[tuple, World] = {}
DEFAULT_WORLD = WorldConfig()


def world_for(trajectory: Trajectory, seed: int, config: WorldConfig = DEFAULT_WORLD) -> World:
    """The world of ``trajectory`` and ``seed``, built once per process (it is deterministic)."""
    key = (trajectory.name, len(trajectory), float(trajectory.xy[-1].sum()), seed, config)
    if key not in _WORLDS:
        if len(_WORLDS) > 8:
            _WORLDS.clear()
        _WORLDS[key] = build_world(trajectory, seed, config)
    return _WORLDS[key]


class SimSequence:
    """Scans rendered along a trajectory (KITTI name ``"00"``, ``"proc<seed>"`` or a Trajectory).

    The world is built from the whole trajectory, and scan ``k`` of the full trajectory is the
    same bytes whatever ``stride`` / ``limit`` select. ``cache``: a folder (or True for
    ``cache_dir()/sim/<trajectory>-seed<S>-<sensor>``) holding renders in the KITTI layout,
    named by full-trajectory frame; scans found there are read back, new ones are written
    there. The default cache is keyed by the trajectory name, seed, renderer version, world and sensor config.

    Attributes: ``poses`` ``[N, 4, 4]`` LiDAR -> world (KITTI convention), ``camera_poses``,
    ``original_poses`` (the trajectory's), ``calib_tr`` (velodyne -> camera), ``timestamps``,
    ``positions_2d`` (camera x, z), ``frames`` (indices into the full trajectory), ``world``,
    ``lidar``, ``name``.
    """

    def __init__(
        self,
        trajectory: str | Trajectory = "00",
        seed: int = 0,
        sensor: str | LidarConfig = "hdl64",
        stride: int = 1,
        limit: int | None = None,
        world_config: WorldConfig = DEFAULT_WORLD,
        cache: bool | str | Path | None = None,
    ):
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        full = get_trajectory(trajectory)
        self.full_trajectory = full
        self.seed = int(seed)
        self.lidar = get_lidar(sensor)
        self.world = world_for(full, self.seed, world_config)
        self.frames = np.arange(len(full))[::stride][:limit]
        self.trajectory = Trajectory(full.name, full.poses[self.frames], full.times[self.frames])
        rendered = sensor_poses(self.world, self.trajectory, self.lidar)
        self._sim_poses = rendered.sim
        self.poses: np.ndarray = rendered.velo
        self.camera_poses: np.ndarray = rendered.cam
        self.original_poses: np.ndarray = self.trajectory.poses
        self.calib_tr: np.ndarray = NOMINAL_KITTI_TR.copy()
        self.timestamps: np.ndarray = self.trajectory.times.astype(np.float64)
        self.positions_2d: np.ndarray = self.camera_poses[:, [0, 2], 3].copy()
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(full.xy, axis=0), axis=1))])
        self._arc = arc[self.frames]
        self.name = f"sim-{full.name}-seed{self.seed}-{self.lidar.name}"
        self._geom = None
        self.cache_root = _cache_root(
            cache, f"{full.name}-seed{self.seed}-{self.lidar.name}", world_config, self.lidar
        )

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def sequence_id(self) -> str:
        """Folder name under ``sequences/`` when written in the KITTI layout."""
        return self.full_trajectory.name

    def render(self, i: int) -> RenderedScan:
        """Render scan ``i`` with per-point labels (no cache)."""
        i = self._check(i)
        if self._geom is None:
            self._geom = scan_geometry(self.lidar)
        frame = int(self.frames[i])
        return render_scan(
            self.world,
            self._geom,
            self._sim_poses[i],
            float(self.timestamps[i]),
            float(self._arc[i]),
            (self.seed, frame, 2024),
        )

    def __getitem__(self, i: int) -> Scan:
        i = self._check(i)
        frame = int(self.frames[i])
        points = intensity = None
        if self.cache_root is not None:
            path = scan_path(self.cache_root, self.sequence_id, frame)
            if path.is_file():
                data = read_kitti_bin(path)
                points, intensity = data[:, :3].copy(), data[:, 3].copy()
        if points is None:
            out = self.render(i)
            points, intensity = out.points, out.intensity
            if self.cache_root is not None:
                write_kitti_bin(
                    scan_path(self.cache_root, self.sequence_id, frame), points, intensity
                )
        return Scan(
            points=points,
            intensity=intensity,
            timestamp=float(self.timestamps[i]),
            pose=self.poses[i].copy(),
            index=i,
            source=f"{self.name}#{frame:06d}",
        )

    def render_many(self, indices: Iterable[int]) -> list[Scan]:
        """Scans for a list of indices (from the cache where present)."""
        return [self[int(i)] for i in indices]

    def iter_batches(
        self, indices: Iterable[int] | None = None, batch_size: int = 16
    ) -> Iterator[list[Scan]]:
        """Yield lists of up to ``batch_size`` scans over ``indices`` (default: all, in order)."""
        order = list(range(len(self)) if indices is None else indices)
        for start in range(0, len(order), batch_size):
            yield self.render_many(order[start : start + batch_size])

    def _check(self, i: int) -> int:
        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"{self.name}: index {i} out of range for {len(self)} scans")
        return i


def scan_path(root: Path, sequence: str, frame: int) -> Path:
    """``root/sequences/<sequence>/velodyne/<frame:06d>.bin``."""
    return Path(root) / "sequences" / sequence / "velodyne" / f"{frame:06d}.bin"


def _cache_root(cache, stem: str, world: WorldConfig, lidar: LidarConfig) -> Path | None:
    """The render cache folder; the default one is keyed by the renderer version and configs."""
    if cache is None or cache is False:
        return None
    if cache is True:
        digest = zlib.crc32(repr((RENDER_VERSION, world, lidar)).encode())
        return cache_dir() / "sim" / f"{stem}-v{RENDER_VERSION}-{digest:08x}"
    return Path(cache)
