"""The scan record and the sequence interface shared by all loaders.

A *sequence* is anything with ``__len__``, ``__getitem__(i) -> Scan`` and the attributes
``poses`` (``[N, 4, 4]`` float64 LiDAR -> world, or None), ``timestamps`` (``[N]`` float64),
``positions_2d`` (``[N, 2]`` ground-plane coordinates for the evaluation protocol, or None) and
``name``. :class:`SequenceLike` spells that out; :class:`ScanSequence` implements it over files.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from c2f_jax.datasets.errors import DatasetError, DatasetWarning
from c2f_jax.datasets.pointfiles import Points, read_scan


@dataclass
class Scan:
    """One LiDAR sweep.

    points: ``[N, 3]`` float32 in the sensor frame (finite values only when from a loader).
    intensity: ``[N]`` float32 or None. timestamp: seconds. pose: ``[4, 4]`` float64 LiDAR ->
    world or None. index: position in its sequence. source: file path or a description.
    """

    points: np.ndarray
    intensity: np.ndarray | None
    timestamp: float
    pose: np.ndarray | None
    index: int
    source: str

    @property
    def num_points(self) -> int:
        return len(self.points)


@runtime_checkable
class SequenceLike(Protocol):
    poses: np.ndarray | None
    timestamps: np.ndarray
    positions_2d: np.ndarray | None
    name: str

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Scan: ...


def clean_points(points: np.ndarray, intensity: np.ndarray | None, source: str) -> Points:
    """Drop rows with NaN/inf coordinates (warning with the count); warn when nothing is left."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    finite = np.isfinite(points).all(axis=1)
    dropped = len(points) - int(finite.sum())
    if dropped:
        warnings.warn(
            f"{source}: dropped {dropped} of {len(points)} points with NaN/inf coordinates",
            DatasetWarning,
            stacklevel=3,
        )
        points = points[finite]
        intensity = None if intensity is None else intensity[finite]
    if len(points) == 0:
        warnings.warn(f"{source}: empty scan (0 valid points)", DatasetWarning, stacklevel=3)
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float32).reshape(-1)
    return points, intensity


def ground_plane_xy(poses: np.ndarray) -> np.ndarray:
    """World ``x, y`` of each pose ``[N, 4, 4]`` -> ``[N, 2]`` (z-up world frames)."""
    return np.ascontiguousarray(poses[:, :2, 3])


class ScanSequence:
    """Scans stored one per file, with per-scan poses and timestamps.

    ``files``: N scan paths, or None for a poses-only sequence (``__getitem__`` then raises).
    ``poses``: ``[N, 4, 4]`` LiDAR -> world or None; ``timestamps``: ``[N]``;
    ``positions_2d``: ``[N, 2]`` or None.
    """

    def __init__(
        self,
        files: Sequence[Path] | None,
        *,
        poses: np.ndarray | None,
        timestamps: np.ndarray,
        positions_2d: np.ndarray | None,
        name: str,
        reader: Callable[[Path], Points] = read_scan,
    ):
        self.files = None if files is None else [Path(f) for f in files]
        self.poses = None if poses is None else np.asarray(poses, dtype=np.float64)
        self.timestamps = np.asarray(timestamps, dtype=np.float64)
        self.positions_2d = None if positions_2d is None else np.asarray(positions_2d, np.float64)
        self.name = name
        self._reader = reader
        n = len(self.files) if self.files is not None else len(self.poses)
        for label, value in (("poses", self.poses), ("timestamps", self.timestamps)):
            if value is not None and len(value) != n:
                raise DatasetError(f"{name}: {len(value)} {label} for {n} scans")

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, index: int) -> Scan:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"{self.name}: scan index {index} out of range for {n} scans")
        index = int(index) % n
        if self.files is None:
            raise DatasetError(
                f"{self.name}: poses-only sequence (no scan files); poses, timestamps and "
                "positions_2d are available, scans are not"
            )
        path = self.files[index]
        points, intensity = self._reader(path)
        points, intensity = clean_points(points, intensity, str(path))
        return Scan(
            points=points,
            intensity=intensity,
            timestamp=float(self.timestamps[index]),
            pose=None if self.poses is None else self.poses[index].copy(),
            index=index,
            source=str(path),
        )

    def __iter__(self) -> Iterator[Scan]:
        return (self[i] for i in range(len(self)))

    def __repr__(self) -> str:
        kind = "poses-only" if self.files is None else f"{len(self)} scans"
        return f"{type(self).__name__}({self.name!r}, {kind}, poses={self.poses is not None})"


def nominal_timestamps(n: int, rate_hz: float, source: str) -> np.ndarray:
    """``[n]`` timestamps at ``rate_hz``, with a warning that they are assumed, not read."""
    warnings.warn(
        f"{source}: no timestamps file, assuming {rate_hz:g} Hz", DatasetWarning, stacklevel=3
    )
    return np.arange(n, dtype=np.float64) / rate_hz


def check_count(count: int, expected: int, what: str, path: Path, against: str) -> None:
    """Raise :class:`DatasetError` naming ``path`` when ``count != expected``."""
    if count != expected:
        raise DatasetError(f"{path}: {count} {what} for {expected} scans in {against}")


def numbered_files(folder: Path, suffix: str) -> tuple[list[Path], np.ndarray]:
    """Files ``<digits><suffix>`` in ``folder`` sorted by number -> (paths, numbers ``[N]``)."""
    files = [p for p in folder.iterdir() if p.suffix == suffix and p.is_file()]
    bad = [p.name for p in files if not p.stem.isdigit()]
    if bad:
        raise DatasetError(f"{folder}: scan file names must be digits{suffix}, found {bad[:3]}")
    files.sort(key=lambda p: int(p.stem))
    return files, np.array([int(p.stem) for p in files], dtype=np.int64)
