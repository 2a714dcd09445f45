"""Write a simulated sequence in the KITTI odometry layout, atomically and resumably.

Layout under ``root`` (what :class:`c2f_jax.datasets.kitti.KittiOdometry` reads)::

    sequences/XX/velodyne/NNNNNN.bin   rendered scans (float32 x, y, z, reflectance)
    sequences/XX/calib.txt             nominal P0..P3 and the Tr used for rendering
    sequences/XX/times.txt             scan timestamps (s)
    sequences/XX/frames.txt            index of each scan in the full trajectory
    poses/XX.txt                       rendered camera-0 poses (KITTI convention)
    poses_original/XX.txt              the trajectory's original poses, for reference

Each scan goes through a temp file and ``os.replace``: a scan file that exists is complete, so
a rerun skips it and renders only the missing ones.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from c2f_jax.datasets.io import atomic_write_text, write_kitti_bin, write_kitti_poses
from c2f_jax.datasets.kitti import kitti_layout, write_kitti_metadata
from c2f_jax.sim.source import SimSequence


def write_sequence(seq: SimSequence, root: str | Path, progress: bool = True) -> tuple[int, int]:
    """Render ``seq`` into ``root``; returns ``(rendered, skipped)`` scan counts."""
    root = Path(root)
    layout = write_kitti_metadata(
        root, seq.sequence_id, seq.camera_poses, seq.timestamps, seq.calib_tr
    )
    write_kitti_poses(root / "poses_original" / f"{seq.sequence_id}.txt", seq.original_poses)
    atomic_write_text(layout.sequence_dir / "frames.txt", "".join(f"{f}\n" for f in seq.frames))
    layout.velodyne.mkdir(parents=True, exist_ok=True)
    for stale in layout.velodyne.glob(".*.tmp"):
        stale.unlink(missing_ok=True)
    todo = [i for i in range(len(seq)) if not layout.scan(i).is_file()]
    for i in tqdm(todo, desc=f"render {seq.name}", unit="scan", disable=not progress):
        scan = seq.render(i)
        write_kitti_bin(layout.scan(i), scan.points, scan.intensity)
    return len(todo), len(seq) - len(todo)


def sequence_dir(root: str | Path, sequence: str) -> Path:
    """``root/sequences/<sequence>``."""
    return kitti_layout(root, sequence).sequence_dir


def frames_of(root: str | Path, sequence: str) -> np.ndarray:
    """The full-trajectory frame index of each written scan."""
    return np.loadtxt(sequence_dir(root, sequence) / "frames.txt", dtype=np.int64, ndmin=1)
