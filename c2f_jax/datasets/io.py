"""Readers and writers of the KITTI / KITTI-360 / TUM text and binary formats.

Poses are 4x4 float64 rigid transforms ``T_a_b`` that map points of frame ``b`` into frame ``a``.
Every reader raises :class:`DatasetNotFoundError` for a missing file and :class:`DatasetError`
naming the file, and the line where there is one, for bad content. Every writer writes a temp
file next to the target and renames it (``os.replace``), so readers never see half a file.

Formats:

- KITTI ``.bin`` scan: float32 ``x y z r`` records, 16 bytes per point, no header.
- KITTI poses (``poses/XX.txt``): one line per scan, 12 numbers, the row-major top 3x4 of a pose.
- KITTI ``calib.txt``: lines ``KEY: numbers``; ``P0``..``P3`` are 3x4 projections, ``Tr`` the
  3x4 velodyne -> camera-0 transform.
- KITTI ``times.txt``: one timestamp in seconds per line.
- TUM poses: ``t x y z qx qy qz qw`` per line (unit quaternion, scalar last), ``#`` comments.
- KITTI-360 files: see :mod:`c2f_jax.datasets.kitti360`.
"""

from __future__ import annotations

import calendar
import os
import tempfile
from collections.abc import Mapping
from datetime import datetime
from pathlib import Path
from typing import NamedTuple

import numpy as np

from c2f_jax.datasets.errors import DatasetError, DatasetNotFoundError

PathLike = str | os.PathLike

KITTI_COLUMNS = 12
TUM_COLUMNS = 8

# Velodyne -> camera-0 for KITTI when no calib.txt is at hand (see the shared KITTI README):
# velodyne axes x forward, y left, z up; camera x right, y down, z forward; the velodyne sits
# 0.27 m behind and 0.08 m above the left camera.
NOMINAL_KITTI_TR = np.array(
    [
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, -0.08],
        [1.0, 0.0, 0.0, -0.27],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _existing(path: PathLike, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise DatasetNotFoundError(f"{path}: {what} not found")
    return path


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temp file in the same folder and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Text form of :func:`atomic_write_bytes` (UTF-8)."""
    return atomic_write_bytes(path, text.encode())


def _format_row(values) -> str:
    return " ".join(repr(float(v)) for v in values)


# --- scans -------------------------------------------------------------------------------------


def read_kitti_bin(path: PathLike) -> np.ndarray:
    """A KITTI velodyne scan -> ``[N, 4]`` float32 (x, y, z, reflectance)."""
    path = _existing(path, "scan file")
    size = path.stat().st_size
    if size % 16:
        raise DatasetError(
            f"{path}: size {size} bytes is not a multiple of 16 (float32 x, y, z, r per point); "
            "the file is truncated or not a KITTI .bin scan"
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def write_kitti_bin(
    path: PathLike, points: np.ndarray, intensity: np.ndarray | None = None
) -> Path:
    """Write ``points`` ``[N, 3]`` (+ ``intensity`` ``[N]``, default 0) or ``[N, 4]`` atomically."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"{path}: points must be [N, 3] or [N, 4], got {points.shape}")
    out = np.zeros((len(points), 4), "<f4")
    out[:, : points.shape[1]] = points
    if intensity is not None:
        intensity = np.asarray(intensity).reshape(-1)
        if len(intensity) != len(points):
            raise ValueError(f"{path}: {len(intensity)} intensities for {len(points)} points")
        out[:, 3] = intensity
    return atomic_write_bytes(path, out.tobytes())


# --- number tables -----------------------------------------------------------------------------


def read_table(
    path: PathLike, columns: tuple[int, ...] | None = None, what: str = "table"
) -> tuple[np.ndarray, list[int]]:
    """Whitespace-separated numbers -> ``[N, C]`` float64; blank and ``#`` lines are skipped.

    Returns the table and the 1-based file line of each row. All rows must have the same
    count, one of ``columns`` when given; otherwise the error names the file, the first
    offending line and its count.
    """
    path = _existing(path, what.split(":")[0] + " file")
    rows, lines = [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split()
        if fields and not fields[0].startswith("#"):
            rows.append(fields)
            lines.append(number)
    if not rows:
        return np.zeros((0, columns[0] if columns else 0)), lines
    width = len(rows[0])
    for fields, number in zip(rows, lines):
        if columns and len(fields) not in columns:
            want = " or ".join(map(str, columns))
            raise DatasetError(
                f"{path}: line {number} has {len(fields)} columns, expected {want} ({what})"
            )
        if len(fields) != width:
            raise DatasetError(
                f"{path}: line {number} has {len(fields)} columns, but line {lines[0]} has "
                f"{width} ({what})"
            )
    try:
        table = np.asarray(rows, dtype=np.float64)
    except ValueError as err:
        bad = next(n for f, n in zip(rows, lines) if not _all_numbers(f))
        raise DatasetError(f"{path}: line {bad} is not all numbers ({what})") from err
    finite = np.isfinite(table).all(axis=1)
    if not finite.all():
        bad = lines[int(np.argmin(finite))]
        raise DatasetError(f"{path}: line {bad} has NaN/inf values ({what})")
    return table, lines


def _all_numbers(fields) -> bool:
    try:
        [float(f) for f in fields]
    except ValueError:
        return False
    return True


def rows_to_matrices(rows: np.ndarray) -> np.ndarray:
    """``[N, 12]`` row-major 3x4 blocks -> ``[N, 4, 4]`` with the last row ``0 0 0 1``."""
    rows = np.asarray(rows, dtype=np.float64)
    out = np.zeros((len(rows), 4, 4))
    out[:, :3, :] = rows.reshape(-1, 3, 4)
    out[:, 3, 3] = 1.0
    return out


def _check_poses(poses: np.ndarray, path: PathLike) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"{path}: poses must be [N, 4, 4] or [N, 3, 4], got {poses.shape}")
    return poses


# --- KITTI poses, calib, times -----------------------------------------------------------------


def read_kitti_poses(path: PathLike) -> np.ndarray:
    """KITTI poses file (12 numbers per line) -> ``[N, 4, 4]`` float64."""
    rows, _ = read_table(path, (KITTI_COLUMNS,), "KITTI poses: 12 numbers of a 3x4 [R|t] per line")
    return rows_to_matrices(rows)


def write_kitti_poses(path: PathLike, poses: np.ndarray) -> Path:
    """Write ``[N, 4, 4]`` (or ``[N, 3, 4]``) poses as KITTI rows, exact float64 round trip."""
    poses = _check_poses(poses, path)
    return atomic_write_text(path, "".join(_format_row(p[:3].ravel()) + "\n" for p in poses))


def read_kitti_calib(path: PathLike) -> dict[str, np.ndarray]:
    """KITTI ``calib.txt`` -> ``{key: float64 numbers}`` (flat, as in the file)."""
    path = _existing(path, "calib file (calib.txt)")
    calib = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, values = line.partition(":")
        try:
            if not sep or not key.strip():
                raise ValueError
            calib[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError as err:
            raise DatasetError(f"{path}: line {number} is not 'KEY: numbers': {line!r}") from err
    return calib


def write_kitti_calib(path: PathLike, calib: Mapping[str, np.ndarray]) -> Path:
    """Write ``{key: numbers}`` as ``KEY: numbers`` lines; 3x4/4x4 matrices are written row-major,
    a 4x4 loses its last row (KITTI stores ``Tr`` as 12 numbers)."""
    lines = []
    for key, value in calib.items():
        value = np.asarray(value, dtype=np.float64)
        if value.shape == (4, 4):
            value = value[:3]
        lines.append(f"{key}: {_format_row(value.ravel())}\n")
    return atomic_write_text(path, "".join(lines))


def kitti_velo_to_cam(calib: Mapping[str, np.ndarray], path: PathLike = "calib") -> np.ndarray:
    """The 4x4 velodyne -> camera-0 transform ``Tr`` (or ``Tr_velo_to_cam``) of a KITTI calib."""
    for key in ("Tr", "Tr_velo_to_cam"):
        if key in calib:
            values = np.asarray(calib[key], dtype=np.float64).ravel()
            if values.size != KITTI_COLUMNS:
                raise DatasetError(f"{path}: '{key}' has {values.size} numbers, expected 12")
            return rows_to_matrices(values[None])[0]
    raise DatasetError(f"{path}: no 'Tr' (velodyne -> camera) entry; keys: {sorted(calib)}")


def read_times(path: PathLike) -> np.ndarray:
    """One timestamp (seconds) per line -> ``[N]`` float64."""
    rows, _ = read_table(path, (1,), "timestamps: one number per line")
    return rows.reshape(-1)


def write_times(path: PathLike, times: np.ndarray) -> Path:
    """Write ``[N]`` timestamps one per line (exact float64 round trip)."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    return atomic_write_text(path, "".join(f"{float(t)!r}\n" for t in times))


# --- TUM and rotations -------------------------------------------------------------------------


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Quaternions ``[..., 4]`` as ``(qx, qy, qz, qw)`` -> rotation matrices ``[..., 3, 3]``.

    The quaternion is normalized first; a zero quaternion raises ``ValueError``.
    """
    quat = np.asarray(quat, dtype=np.float64)
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(norm)):
        raise ValueError("quaternion of zero or non-finite norm")
    x, y, z, w = np.moveaxis(quat / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` ``(qx, qy, qz, qw)``, qw >= 0."""
    rot = np.asarray(rot, dtype=np.float64)
    m = rot.reshape(-1, 3, 3)
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.moveaxis(m, (1, 2), (0, 1))
    # Four scaled copies of q, one per pivot component; the largest pivot is the stable one.
    candidates = np.stack(
        [
            np.stack([m21 - m12, m02 - m20, m10 - m01, 1 + m00 + m11 + m22], -1),
            np.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], -1),
            np.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], -1),
            np.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], -1),
        ],
        1,
    )
    pivot = np.argmax(np.stack([m00 + m11 + m22, m00, m11, m22], -1), axis=-1)
    quat = candidates[np.arange(len(m)), pivot]
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    quat *= np.where(quat[:, 3:] < 0, -1.0, 1.0)
    return quat.reshape(rot.shape[:-2] + (4,))


def read_tum_poses(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory -> (timestamps ``[N]`` float64, poses ``[N, 4, 4]`` float64)."""
    rows, _ = read_table(path, (TUM_COLUMNS,), "TUM poses: t x y z qx qy qz qw per line")
    return _tum_rows_to_poses(rows, path)


def _tum_rows_to_poses(rows: np.ndarray, path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    try:
        poses[:, :3, :3] = quat_to_matrix(rows[:, 4:8])
    except ValueError as err:
        raise DatasetError(f"{path}: {err} (TUM columns qx qy qz qw)") from err
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0].copy(), poses


def write_tum_poses(path: PathLike, times: np.ndarray, poses: np.ndarray) -> Path:
    """Write ``[N]`` timestamps and ``[N, 4, 4]`` poses as a TUM trajectory."""
    poses = _check_poses(poses, path)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(times) != len(poses):
        raise ValueError(f"{path}: {len(times)} timestamps for {len(poses)} poses")
    quat = matrix_to_quat(poses[:, :3, :3])
    rows = np.concatenate([times[:, None], poses[:, :3, 3], quat], axis=1)
    return atomic_write_text(path, "".join(_format_row(r) + "\n" for r in rows))


class PoseFile(NamedTuple):
    poses: np.ndarray  # [N, 4, 4] float64
    timestamps: np.ndarray | None  # [N] float64 (TUM only)
    format: str  # "kitti" | "tum"


def read_poses(path: PathLike) -> PoseFile:
    """A KITTI (12 columns) or TUM (8 columns) pose file, told apart by its column count."""
    rows, _ = read_table(
        path,
        (KITTI_COLUMNS, TUM_COLUMNS),
        "poses: 12 numbers (KITTI 3x4 rows) or 8 (TUM t x y z qx qy qz qw) per line",
    )
    if rows.shape[1] == TUM_COLUMNS:
        times, poses = _tum_rows_to_poses(rows, path)
        return PoseFile(poses, times, "tum")
    return PoseFile(rows_to_matrices(rows), None, "kitti")


# --- KITTI-360 ---------------------------------------------------------------------------------


def read_kitti360_poses(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``data_poses/<drive>/poses.txt`` -> (frame ids ``[M]`` int64, ``T_world_pose`` ``[M, 4, 4]``)."""
    rows, lines = read_table(path, (13,), "KITTI-360 poses: frame index + 12 numbers per line")
    frames = rows[:, 0]
    if np.any(frames != np.round(frames)) or np.any(frames < 0):
        bad = lines[int(np.argmax((frames != np.round(frames)) | (frames < 0)))]
        raise DatasetError(f"{path}: line {bad} has a frame index that is not a whole number >= 0")
    return frames.astype(np.int64), rows_to_matrices(rows[:, 1:])


def read_kitti360_cam_to_pose(path: PathLike) -> dict[str, np.ndarray]:
    """``calibration/calib_cam_to_pose.txt`` -> ``{"image_00": T_pose_cam0 [4, 4], ...}``."""
    calib = read_kitti_calib(path)
    out = {}
    for key, values in calib.items():
        if values.size != KITTI_COLUMNS:
            raise DatasetError(f"{path}: '{key}' has {values.size} numbers, expected 12 (3x4)")
        out[key] = rows_to_matrices(values[None])[0]
    return out


def read_rigid(path: PathLike) -> np.ndarray:
    """A file of exactly 12 numbers (a 3x4 ``[R|t]``, any line layout) -> ``[4, 4]`` float64."""
    path = _existing(path, "rigid transform file")
    try:
        values = np.array([float(v) for v in path.read_text().split()], dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f"{path}: not all numbers (expected 12 of a 3x4 [R|t])") from err
    if values.size != KITTI_COLUMNS:
        raise DatasetError(f"{path}: {values.size} numbers, expected 12 (a 3x4 [R|t])")
    return rows_to_matrices(values[None])[0]


def read_kitti360_timestamps(path: PathLike) -> np.ndarray:
    """``YYYY-MM-DD HH:MM:SS.fffffffff`` lines (UTC) -> ``[N]`` float64 seconds since the epoch."""
    path = _existing(path, "timestamps file")
    out = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        stamp, _, frac = line.strip().partition(".")
        try:
            whole = datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S")
            fraction = float("0." + frac) if frac else 0.0
        except ValueError as err:
            raise DatasetError(
                f"{path}: line {number} is not 'YYYY-MM-DD HH:MM:SS.fff': {line!r}"
            ) from err
        out.append(calendar.timegm(whole.timetuple()) + fraction)
    return np.asarray(out, dtype=np.float64)
