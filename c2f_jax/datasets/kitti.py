"""KITTI odometry (and SemanticKITTI) loader.

Layout::

    <root>/sequences/XX/velodyne/NNNNNN.bin   float32 x, y, z, reflectance per point
    <root>/sequences/XX/calib.txt             P0..P3 (3x4), Tr (3x4 velodyne -> camera 0)
    <root>/sequences/XX/times.txt             one timestamp (s) per scan
    <root>/poses/XX.txt                       camera-0 poses, 12 numbers per scan, or
    <root>/sequences/XX/poses.txt             the same (SemanticKITTI)

Camera poses ``T_world_cam`` (world = camera 0 of the first scan: x right, y down, z forward)
become LiDAR poses ``T_world_velo = T_world_cam @ Tr``. ``positions_2d`` are the camera pose
entries 3 and 11 of each row (camera x and z), the ground-plane coordinates of the KITTI place
recognition protocol.

*Poses-only* mode (``poses_only=True``) needs no velodyne folder: it loads a trajectory, e.g.
``<root>/poses/XX.txt`` and ``<root>/times/XX.txt`` of a folder holding only ground truth.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from c2f_jax.datasets.base import ScanSequence, check_count, nominal_timestamps, numbered_files
from c2f_jax.datasets.errors import DatasetNotFoundError, DatasetWarning
from c2f_jax.datasets.io import (
    NOMINAL_KITTI_TR,
    PathLike,
    kitti_velo_to_cam,
    read_kitti_calib,
    read_kitti_poses,
    read_times,
    write_kitti_calib,
    write_kitti_poses,
    write_times,
)
from c2f_jax.datasets.pointfiles import read_bin

KITTI_RATE_HZ = 10.0


def _projection(fx: float, cx: float, cy: float, tx: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx, tx], [0.0, fx, cy, 0.0], [0.0, 0.0, 1.0, 0.0]])


# Grey (P0, P1) and colour (P2, P3) projections of a rectified KITTI-like stereo rig (0.54 m base).
NOMINAL_KITTI_P = {
    f"P{k}": _projection(718.856, 607.1928, 185.2157, -718.856 * 0.54 * (k % 2)) for k in range(4)
}


def sequence_name(sequence: int | str) -> str:
    """``0``, ``"0"`` or ``"00"`` -> ``"00"``; other strings are kept."""
    text = str(sequence)
    return f"{int(text):02d}" if text.isdigit() and len(text) < 2 else text


def _first_file(*candidates: Path) -> Path | None:
    return next((p for p in candidates if p.is_file()), None)


def _available(root: Path) -> list[str]:
    found = set()
    if (root / "sequences").is_dir():
        found |= {p.name for p in (root / "sequences").iterdir() if p.is_dir()}
    if (root / "poses").is_dir():
        found |= {p.stem for p in (root / "poses").glob("*.txt")}
    return sorted(found)


class KittiLayout(NamedTuple):
    """Paths of one sequence in the KITTI odometry layout."""

    sequence_dir: Path
    velodyne: Path
    calib: Path
    times: Path
    poses: Path

    def scan(self, index: int) -> Path:
        return self.velodyne / f"{index:06d}.bin"


def kitti_layout(root: PathLike, sequence: int | str) -> KittiLayout:
    """Where :class:`KittiOdometry` looks for the files of ``sequence`` under ``root``."""
    root, seq = Path(root), sequence_name(sequence)
    seq_dir = root / "sequences" / seq
    return KittiLayout(
        seq_dir, seq_dir / "velodyne", seq_dir / "calib.txt", seq_dir / "times.txt",
        root / "poses" / f"{seq}.txt",
    )  # fmt: skip


def write_kitti_metadata(
    root: PathLike,
    sequence: int | str,
    camera_poses: np.ndarray,
    times: np.ndarray,
    velo_to_cam: np.ndarray = NOMINAL_KITTI_TR,
) -> KittiLayout:
    """Write ``poses/XX.txt`` (``[N, 4, 4]`` camera-0 poses), ``times.txt`` and ``calib.txt``
    (nominal P0..P3 and ``Tr``) atomically; scans go to ``layout.scan(i)`` via
    :func:`~c2f_jax.datasets.io.write_kitti_bin`. From LiDAR poses, pass
    ``lidar_poses @ inv(velo_to_cam)``."""
    layout = kitti_layout(root, sequence)
    write_kitti_poses(layout.poses, camera_poses)
    write_times(layout.times, times)
    write_kitti_calib(layout.calib, {**NOMINAL_KITTI_P, "Tr": velo_to_cam})
    return layout


def _velodyne_files(velodyne: Path) -> list[Path]:
    if not velodyne.is_dir():
        raise DatasetNotFoundError(
            f"{velodyne}: no velodyne folder (pass poses_only=True to load the trajectory alone)"
        )
    return numbered_files(velodyne, ".bin")[0]


class KittiOdometry(ScanSequence):
    """A KITTI odometry sequence: ``KittiOdometry(root, "00")``.

    Args:
      root: dataset root (holding ``sequences/`` and optionally ``poses/``).
      sequence: sequence id, e.g. ``"00"`` or ``0``.
      poses, calib, times: explicit file paths overriding the default locations.
      poses_only: load only the trajectory; no velodyne folder needed, scans cannot be read.
      nominal_calib: when no calib.txt exists, use the nominal ``Tr`` (``NOMINAL_KITTI_TR``)
        with a warning instead of raising.

    Attributes besides the sequence interface: ``camera_poses`` ``[N, 4, 4]`` (or None),
    ``velo_to_cam`` ``[4, 4]`` (or None), ``root``, ``sequence``.
    """

    def __init__(
        self,
        root: PathLike,
        sequence: int | str = "00",
        *,
        poses: PathLike | None = None,
        calib: PathLike | None = None,
        times: PathLike | None = None,
        poses_only: bool = False,
        nominal_calib: bool = False,
    ):
        root = Path(root).expanduser()
        if not root.is_dir():
            raise DatasetNotFoundError(f"{root}: KITTI root does not exist")
        seq = sequence_name(sequence)
        seq_dir = root / "sequences" / seq
        self.root, self.sequence = root, seq
        if poses is not None:
            pose_path = Path(poses)
            if not pose_path.is_file():
                raise DatasetNotFoundError(f"{pose_path}: poses file not found")
        else:
            pose_path = _first_file(root / "poses" / f"{seq}.txt", seq_dir / "poses.txt")
        if not seq_dir.is_dir() and not (poses_only and pose_path):
            raise DatasetNotFoundError(
                f"{root}: unknown KITTI sequence {seq!r} (no {seq_dir}); "
                f"available: {_available(root) or 'none'}"
            )
        if poses_only and pose_path is None:
            raise DatasetNotFoundError(
                f"{root}: no poses for sequence {seq!r} (looked for poses/{seq}.txt and "
                f"sequences/{seq}/poses.txt); available: {_available(root) or 'none'}"
            )

        files = None if poses_only else _velodyne_files(seq_dir / "velodyne")
        cam = None if pose_path is None else read_kitti_poses(pose_path)
        counted = str(seq_dir / "velodyne") if files is not None else str(pose_path)
        n = len(files) if files is not None else len(cam)
        if cam is None:
            warnings.warn(f"{seq_dir}: no ground-truth poses, poses are None", DatasetWarning, 2)
        elif files is not None:
            check_count(len(cam), n, "poses", pose_path, counted)
        tr = None
        if cam is not None:
            tr = self._velo_to_cam(Path(calib) if calib else seq_dir / "calib.txt", nominal_calib)

        time_path = Path(times) if times is not None else None
        time_path = time_path or _first_file(seq_dir / "times.txt", root / "times" / f"{seq}.txt")
        if time_path is None:
            stamps = nominal_timestamps(n, KITTI_RATE_HZ, str(seq_dir / "times.txt"))
        else:
            stamps = read_times(time_path)
            check_count(len(stamps), n, "timestamps", time_path, counted)

        self.camera_poses, self.velo_to_cam = cam, tr
        super().__init__(
            files,
            poses=None if cam is None else cam @ tr,
            timestamps=stamps,
            positions_2d=None if cam is None else cam[:, [0, 2], 3],
            name=f"kitti-{seq}",
            reader=read_bin,
        )

    @staticmethod
    def _velo_to_cam(path: Path, nominal: bool) -> np.ndarray:
        if path.is_file():
            return kitti_velo_to_cam(read_kitti_calib(path), path)
        if not nominal:
            raise DatasetNotFoundError(
                f"{path}: calib file missing; it holds Tr (velodyne -> camera) needed to turn "
                "camera poses into LiDAR poses (pass nominal_calib=True to use the nominal Tr)"
            )
        warnings.warn(
            f"{path}: calib file missing, using the nominal KITTI Tr (velodyne 0.27 m behind, "
            "0.08 m above camera 0)",
            DatasetWarning,
            stacklevel=3,
        )
        return NOMINAL_KITTI_TR.copy()
