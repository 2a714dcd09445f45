"""A generic folder of scans plus a poses file, for your own robot.

Scans: every ``.bin`` (KITTI float32 x y z r), ``.npy`` ([N, 3] or [N, 4]), ``.pcd`` (ascii or
binary) and ``.ply`` (ascii or binary) file in the folder, in natural name order
(``2.pcd`` before ``10.pcd``). Poses: one per scan, KITTI rows (12 numbers of a 3x4 [R|t]) or TUM
(``t x y z qx qy qz qw``), told apart by the column count; they map the pose frame into the world
(z up); ``extrinsic`` (``T_pose_lidar``, default identity) maps the LiDAR into the pose frame.
Timestamps: ``times=`` file, else TUM's first column, else ``times.txt`` in the folder, else
``rate_hz``.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from c2f_jax.datasets.base import ScanSequence, check_count, ground_plane_xy, nominal_timestamps
from c2f_jax.datasets.errors import DatasetError, DatasetNotFoundError, DatasetWarning
from c2f_jax.datasets.io import PathLike, read_poses, read_times
from c2f_jax.datasets.pointfiles import READERS


def _natural_key(path: Path):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def scan_files(folder: Path) -> list[Path]:
    """Supported scan files in ``folder``, natural name order."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in READERS]
    return sorted(files, key=_natural_key)


class FolderSequence(ScanSequence):
    """``FolderSequence(folder, poses="poses.txt")``.

    ``sequence``: optional subfolder of ``root`` holding the scans (so ``root`` can hold several
    runs). ``poses=None`` uses ``<folder>/poses.txt`` when it exists, otherwise the sequence has
    no poses.
    """

    def __init__(
        self,
        root: PathLike,
        sequence: str | None = None,
        *,
        poses: PathLike | None = None,
        times: PathLike | None = None,
        extrinsic: np.ndarray | None = None,
        rate_hz: float = 10.0,
        name: str | None = None,
    ):
        root = Path(root).expanduser()
        if not root.is_dir():
            raise DatasetNotFoundError(f"{root}: scan folder does not exist")
        if sequence is not None:
            if not (root / sequence).is_dir():
                known = sorted(p.name for p in root.iterdir() if p.is_dir())
                raise DatasetNotFoundError(
                    f"{root}: unknown sequence {sequence!r} (no such subfolder); available: {known or 'none'}"
                )
            root = root / sequence
        files = scan_files(root)
        if not files:
            raise DatasetNotFoundError(f"{root}: no scan files ({', '.join(sorted(READERS))})")
        pose_path = Path(poses) if poses is not None else root / "poses.txt"
        if poses is not None and not pose_path.is_file():
            raise DatasetNotFoundError(f"{pose_path}: poses file not found")

        world_lidar = stamps = None
        if pose_path.is_file():
            table = read_poses(pose_path)
            check_count(len(table.poses), len(files), "poses", pose_path, str(root))
            world_lidar, stamps = table.poses, table.timestamps
            if extrinsic is not None:
                extrinsic = np.asarray(extrinsic, dtype=np.float64)
                if extrinsic.shape != (4, 4):
                    raise DatasetError(f"{root}: extrinsic must be [4, 4], got {extrinsic.shape}")
                world_lidar = world_lidar @ extrinsic
        else:
            warnings.warn(f"{root}: no poses file, poses are None", DatasetWarning, stacklevel=2)

        time_path = Path(times) if times is not None else root / "times.txt"
        if times is not None or (stamps is None and time_path.is_file()):
            stamps = read_times(time_path)
            check_count(len(stamps), len(files), "timestamps", time_path, str(root))
        elif stamps is None:
            stamps = nominal_timestamps(len(files), rate_hz, str(time_path))
        super().__init__(
            files,
            poses=world_lidar,
            timestamps=stamps,
            positions_2d=None if world_lidar is None else ground_plane_xy(world_lidar),
            name=name or root.name,
        )
