"""KITTI-360 loader (Velodyne scans with their IMU/GPS poses).

Files, as the KITTI-360 documentation and development kit define them::

    <root>/data_3d_raw/<drive>/velodyne_points/data/NNNNNNNNNN.bin
        one sweep per frame (10-digit frame id): float32 x, y, z, reflectance per point.
    <root>/data_3d_raw/<drive>/velodyne_points/timestamps.txt
        one line ``YYYY-MM-DD HH:MM:SS.fffffffff`` per frame id (line k = frame k), optional.
    <root>/data_poses/<drive>/poses.txt
        ``frame r11 r12 r13 tx r21 ... tz``: frame id + a 3x4 ``T_world_pose`` mapping the
        IMU/GPS ("pose", the vehicle system) frame into the world frame. Sparse: frames where
        the vehicle stands still or the pose is unreliable are left out.
    <root>/calibration/calib_cam_to_pose.txt
        lines ``image_00: 12 numbers`` .. ``image_03``: ``T_pose_camK`` (camera K -> pose frame).
    <root>/calibration/calib_cam_to_velo.txt
        12 numbers: ``T_velo_cam0``, the (unrectified) camera 0 -> Velodyne transform.

LiDAR -> world: ``T_world_velo = T_world_pose @ T_pose_cam0 @ inv(T_velo_cam0)`` (the devkit's
``TrVeloToPose = TrCamToPose['image_00'] @ inv(TrCam0ToVelo)``). Scans without a pose are
skipped with a warning that counts them. The world frame is z-up, so ``positions_2d`` are the
LiDAR poses' world x, y. ``frames`` holds the original frame id of each kept scan; ``Scan.index``
is the position in this sequence.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from c2f_jax.datasets.base import ScanSequence, ground_plane_xy, nominal_timestamps, numbered_files
from c2f_jax.datasets.errors import DatasetError, DatasetNotFoundError, DatasetWarning
from c2f_jax.datasets.io import (
    PathLike,
    read_kitti360_cam_to_pose,
    read_kitti360_poses,
    read_kitti360_timestamps,
    read_rigid,
)
from c2f_jax.datasets.pointfiles import read_bin

KITTI360_RATE_HZ = 10.0


def drive_name(drive: int | str) -> str:
    """``0`` / ``"0000"`` -> ``"2013_05_28_drive_0000_sync"``; other strings are kept."""
    text = str(drive)
    return f"2013_05_28_drive_{int(text):04d}_sync" if text.isdigit() else text


def velo_to_pose(cam_to_pose_file: PathLike, cam_to_velo_file: PathLike) -> np.ndarray:
    """``T_pose_velo`` ``[4, 4]`` from the two KITTI-360 calibration files."""
    cam_to_pose = read_kitti360_cam_to_pose(cam_to_pose_file)
    if "image_00" not in cam_to_pose:
        raise DatasetError(f"{cam_to_pose_file}: no 'image_00' entry; keys: {sorted(cam_to_pose)}")
    return cam_to_pose["image_00"] @ np.linalg.inv(read_rigid(cam_to_velo_file))


class Kitti360(ScanSequence):
    """One KITTI-360 drive: ``Kitti360(root, 0)`` or ``Kitti360(root, "2013_05_28_drive_0000_sync")``
    (``sequence``: the drive number or full drive folder name).

    Extra attributes: ``frames`` ``[N]`` int64 frame ids, ``velo_to_pose`` ``[4, 4]``, ``drive``.
    """

    def __init__(self, root: PathLike, sequence: int | str = 0):
        root = Path(root).expanduser()
        if not root.is_dir():
            raise DatasetNotFoundError(f"{root}: KITTI-360 root does not exist")
        drive = drive_name(sequence)
        raw = root / "data_3d_raw"
        if not (raw / drive).is_dir():
            known = sorted(p.name for p in raw.iterdir() if p.is_dir()) if raw.is_dir() else []
            raise DatasetNotFoundError(
                f"{root}: unknown KITTI-360 drive {drive!r} (no {raw / drive}); available: {known or 'none'}"
            )
        scan_dir = raw / drive / "velodyne_points" / "data"
        if not scan_dir.is_dir():
            raise DatasetNotFoundError(f"{scan_dir}: no velodyne scan folder")
        files, frames = numbered_files(scan_dir, ".bin")

        calib = root / "calibration"
        self.velo_to_pose = velo_to_pose(
            calib / "calib_cam_to_pose.txt", calib / "calib_cam_to_velo.txt"
        )
        pose_file = root / "data_poses" / drive / "poses.txt"
        pose_frames, world_pose = read_kitti360_poses(pose_file)
        lookup = dict(zip(pose_frames.tolist(), range(len(pose_frames))))
        keep = np.array([f in lookup for f in frames.tolist()], dtype=bool)
        if not keep.all():
            warnings.warn(
                f"{pose_file}: {int((~keep).sum())} of {len(frames)} scans have no pose and are skipped",
                DatasetWarning,
                stacklevel=2,
            )
        files = [f for f, k in zip(files, keep) if k]
        frames = frames[keep]
        poses = world_pose[[lookup[f] for f in frames.tolist()]] @ self.velo_to_pose
        self.frames, self.drive, self.root = frames, drive, root
        super().__init__(
            files,
            poses=poses,
            timestamps=self._timestamps(raw / drive / "velodyne_points" / "timestamps.txt", frames),
            positions_2d=ground_plane_xy(poses),
            name=f"kitti360-{drive}",
            reader=read_bin,
        )

    @staticmethod
    def _timestamps(path: Path, frames: np.ndarray) -> np.ndarray:
        if not path.is_file():
            return nominal_timestamps(int(frames.max(initial=-1)) + 1, KITTI360_RATE_HZ, str(path))[
                frames
            ]
        stamps = read_kitti360_timestamps(path)
        if len(frames) and frames.max() >= len(stamps):
            raise DatasetError(
                f"{path}: {len(stamps)} timestamps, but scan frame {frames.max()} exists"
            )
        return stamps[frames]
