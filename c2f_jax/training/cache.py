"""Render and voxelize training scans once, keep them bit-packed; re-voxelize for augmentation.

A cache file holds one sequence: ``bits`` ``[N, ceil(X*Y*Z/8)]`` (``np.packbits`` of the
occupancy grid), ``poses`` ``[N, 4, 4]``, ``positions`` ``[N, 2]``, ``timestamps`` ``[N]`` and
``frames`` ``[N]`` (indices into the source sequence). :class:`ScanSet` concatenates several.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from c2f_jax.config import VoxelConfig
from c2f_jax.paths import cache_dir
from c2f_jax.sim.render import RENDER_VERSION
from c2f_jax.subprocesses import run_modules, worker_count
from c2f_jax.voxelize import voxelize_numpy, voxelize_scan

CACHE_VERSION = 1


def open_source(spec: str, sensor: str = "hdl64", stride: int = 1):
    """A scan sequence from a spec string (the simulator subsamples by ``stride`` itself).

    ``synthetic:<seed>[:<num_scans>]`` (numpy test world), ``sim:<trajectory>:<seed>``
    (the simulator), or ``<dataset>:<sequence>[:<root>]`` for any registered dataset.
    """
    kind, _, rest = spec.partition(":")
    args = rest.split(":") if rest else []
    if kind == "synthetic":
        from c2f_jax.training.synthetic import SyntheticSequence

        seed = int(args[0]) if args else 0
        return SyntheticSequence(num_scans=int(args[1]) if len(args) > 1 else 40, seed=seed)
    if kind == "sim":
        if len(args) != 2:
            raise ValueError(f"source {spec!r}: expected sim:<trajectory>:<seed>")
        from c2f_jax.sim.source import SimSequence

        return SimSequence(trajectory=args[0], seed=int(args[1]), sensor=sensor, stride=stride)
    from c2f_jax import datasets

    if not args:
        raise ValueError(f"source {spec!r}: expected <dataset>:<sequence>[:<root>]")
    kwargs = {"sequence": args[0]}
    if len(args) > 1:
        kwargs["root"] = ":".join(args[1:])
    return datasets.load(kind, **kwargs)


def parse_sources(text: str) -> list[str]:
    """Comma-separated source specs -> list (blank entries dropped)."""
    return [s.strip() for s in text.split(",") if s.strip()]


def _cache_path(
    spec: str, sensor: str, stride: int, limit: int, voxel: VoxelConfig, root: Path
) -> Path:
    key = json.dumps(
        [CACHE_VERSION, RENDER_VERSION, spec, sensor, stride, limit, dataclasses.asdict(voxel)],
        sort_keys=True,
    )
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    safe = spec.replace(":", "_").replace("/", "_")
    return root / f"{safe}-{digest}.npz"


def _positions(seq, poses: np.ndarray) -> np.ndarray:
    pos = getattr(seq, "positions_2d", None)
    return np.asarray(pos if pos is not None else poses[:, :2, 3], np.float64)


def build_sequence_cache(
    spec: str,
    voxel: VoxelConfig,
    sensor: str = "hdl64",
    stride: int = 1,
    limit: int = 0,
    root: Path | None = None,
    progress: bool = True,
) -> Path:
    """Voxelize every ``stride``-th scan (at most ``limit`` if > 0) of ``spec`` once; returns the file."""
    root = Path(root) if root is not None else cache_dir() / "training"
    root.mkdir(parents=True, exist_ok=True)
    path = _cache_path(spec, sensor, stride, limit, voxel, root)
    if path.exists():
        return path
    stride = max(1, int(stride))
    seq = open_source(spec, sensor, stride)
    if getattr(seq, "poses", None) is None:
        raise ValueError(f"source {spec!r} has no poses; training needs ground-truth poses")
    own = getattr(seq, "frames", None)  # a source that subsampled itself
    rows = np.arange(len(seq)) if own is not None else np.arange(0, len(seq), stride)
    if limit > 0:
        rows = rows[:limit]
    frames = np.asarray(own)[rows] if own is not None else rows
    bits, poses = [], []
    for r, f in zip(
        tqdm(rows, desc=f"cache {spec}", unit="scan", leave=False, disable=not progress), frames
    ):
        scan = seq[int(r)]
        grid = np.asarray(voxelize_scan(scan.points, voxel, source=f"{spec}#{f}"))
        bits.append(np.packbits(grid.reshape(-1)))
        poses.append(seq.poses[int(r)] if scan.pose is None else scan.pose)
    poses = np.asarray(poses, np.float64)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(
        tmp,
        bits=np.stack(bits),
        poses=poses,
        positions=_positions(seq, np.asarray(seq.poses))[rows],
        timestamps=np.asarray(seq.timestamps, np.float64)[rows],
        frames=frames,
        name=np.array(getattr(seq, "name", spec)),
    )
    tmp.replace(path)
    return path


def _job_argument(spec, voxel, sensor, stride, limit, root) -> str:
    fields = dict(spec=spec, voxel=dataclasses.asdict(voxel), sensor=sensor, stride=stride)
    return json.dumps(dict(fields, limit=limit, root=str(root)))


def _build_from_argument(text: str) -> Path:
    job = json.loads(text)
    voxel = VoxelConfig(**{k: tuple(v) for k, v in job.pop("voxel").items()})
    return build_sequence_cache(voxel=voxel, progress=False, **job)


def build_caches(
    jobs: list[tuple[str, int, int]],
    voxel: VoxelConfig,
    sensor: str = "hdl64",
    root: Path | None = None,
    workers: int = 0,
) -> None:
    """Build the missing caches of ``jobs`` ``[(spec, stride, limit)]``, ``workers`` at a time.

    ``workers`` 0 means one process per core. Each cache is built whole by one child process
    (``python -m c2f_jax.training.cache``, :func:`c2f_jax.subprocesses.run_modules`), exactly as
    :func:`build_sequence_cache` builds it alone; a failed child raises ``RuntimeError``
    naming its source.
    """
    root = Path(root) if root is not None else cache_dir() / "training"
    wanted = dict.fromkeys((spec, max(1, int(stride)), int(limit)) for spec, stride, limit in jobs)
    todo = [
        (spec, voxel, sensor, stride, limit, root)
        for spec, stride, limit in wanted
        if not _cache_path(spec, sensor, stride, limit, voxel, root).exists()
    ]
    count = worker_count(workers, len(todo))
    if count < 2:
        for spec, *rest in todo:
            build_sequence_cache(spec, *rest)
        return
    commands = [
        (f"building the cache of {job[0]!r}", ["c2f_jax.training.cache", _job_argument(*job)])
        for job in todo
    ]
    run_modules(commands, count, f"render caches ({count} processes)")


@dataclass
class ScanSet:
    """Bit-packed occupancy grids of several sequences, with poses and positions.

    ``seq`` ``[N]`` numbers each scan's sequence; scans of different sequences never share a place.
    """

    bits: np.ndarray
    shape: tuple[int, int, int]
    poses: np.ndarray
    positions: np.ndarray
    timestamps: np.ndarray
    frames: np.ndarray
    seq: np.ndarray
    names: list[str]

    def __len__(self) -> int:
        return len(self.bits)

    def subset(self, index: np.ndarray) -> ScanSet:
        """The scans ``index`` (sequence numbers kept)."""
        index = np.asarray(index)
        return ScanSet(
            self.bits[index],
            self.shape,
            self.poses[index],
            self.positions[index],
            self.timestamps[index],
            self.frames[index],
            self.seq[index],
            self.names,
        )

    def every(self, step: int) -> ScanSet:
        """Every ``step``-th scan (all of them for ``step <= 1``)."""
        return self.subset(np.arange(0, len(self), max(1, step)))

    def bev(self, index) -> np.ndarray:
        """Occupancy ``[..., X, Y, Z]`` uint8 of scan(s) ``index``."""
        bits = self.bits[index]
        n = int(np.prod(self.shape))
        return np.unpackbits(bits, axis=-1, count=n).reshape(*bits.shape[:-1], *self.shape)


def load_scan_set(
    specs: list[str],
    voxel: VoxelConfig,
    sensor: str = "hdl64",
    stride: int = 1,
    limit: int = 0,
    root: Path | None = None,
    workers: int = 1,
) -> ScanSet:
    """Build (once; ``workers`` processes, as :func:`build_caches`) and load the caches of
    ``specs`` into one :class:`ScanSet`."""
    if not specs:
        raise ValueError("no data sources given")
    build_caches([(spec, stride, limit) for spec in specs], voxel, sensor, root, workers)
    parts = []
    for spec in tqdm(specs, desc="sources", unit="seq"):
        with np.load(build_sequence_cache(spec, voxel, sensor, stride, limit, root)) as f:
            parts.append({k: f[k] for k in f.files})
    return ScanSet(
        bits=np.concatenate([p["bits"] for p in parts]),
        shape=tuple(voxel.shape),
        poses=np.concatenate([p["poses"] for p in parts]),
        positions=np.concatenate([p["positions"] for p in parts]),
        timestamps=np.concatenate([p["timestamps"] for p in parts]),
        frames=np.concatenate([p["frames"] for p in parts]),
        seq=np.concatenate([np.full(len(p["bits"]), i) for i, p in enumerate(parts)]),
        names=[str(p["name"]) for p in parts],
    )


def _rotate_z(points: np.ndarray, theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    out = points.copy()
    out[:, 0] = c * points[:, 0] - s * points[:, 1]
    out[:, 1] = s * points[:, 0] + c * points[:, 1]
    return out


def augment_bev(
    bev: np.ndarray,
    voxel: VoxelConfig,
    rng: np.random.Generator,
    yaw: float,
    sector: tuple[float, float] | None = None,
    samples_per_voxel: int = 2,
) -> np.ndarray:
    """Re-voxelize ``bev`` ``[X, Y, Z]`` rotated by ``yaw`` about z (optionally minus a sector).

    Each occupied voxel becomes ``samples_per_voxel`` uniform points inside it; points whose
    azimuth (after rotation) falls in ``sector = (start, width)`` radians are removed.
    """
    idx = np.argwhere(bev > 0)
    if len(idx) == 0:
        return np.zeros_like(bev)
    lo = np.array([voxel.x_range[0], voxel.y_range[0], voxel.z_range[0]])
    size = np.array(voxel.cell_size)
    idx = np.repeat(idx, samples_per_voxel, axis=0)
    points = (lo + (idx + rng.random(idx.shape)) * size).astype(np.float32)
    points = _rotate_z(points, yaw)
    if sector is not None:
        start, width = sector
        az = np.mod(np.arctan2(points[:, 1], points[:, 0]) - start, 2 * np.pi)
        points = points[az >= width]
    return voxelize_numpy(points, voxel)


if __name__ == "__main__":  # a child of build_caches: one cache, from its JSON argument
    _build_from_argument(sys.argv[1])
