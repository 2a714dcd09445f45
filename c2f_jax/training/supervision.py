"""Ground-truth overlap maps from poses, at the resolution of the BEV features.

An occupied feature cell of scan P is *positive* when its centre, moved into Q's sensor frame
by the planar (x, y, yaw) relative pose, lands within ``radius`` cells (Chebyshev) of an
occupied cell of Q; and vice versa for Q. Everything here is host-side numpy on small arrays.
"""

from __future__ import annotations

import numpy as np

from c2f_jax.config import VoxelConfig


def yaw_matrix(theta: float) -> np.ndarray:
    """Planar rotation about the sensor z axis as a homogeneous ``[3, 3]`` SE(2) matrix."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def planar_relative_pose(pose_p: np.ndarray, pose_q: np.ndarray) -> np.ndarray:
    """SE(2) ``[3, 3]`` taking P's sensor-frame (x, y) into Q's, from LiDAR->world ``[4, 4]`` poses."""
    rel = np.linalg.solve(np.asarray(pose_q, np.float64), np.asarray(pose_p, np.float64))
    yaw = np.arctan2(rel[1, 0], rel[0, 0])
    out = yaw_matrix(yaw)
    out[:2, 2] = rel[:2, 3]
    return out


def _pool_any(occ: np.ndarray) -> np.ndarray:
    """3x3 / stride-2 / pad-1 max-pooling of boolean ``[..., H, W]`` (as the encoder pools)."""
    *lead, h, w = occ.shape
    padded = np.zeros((*lead, h + 2, w + 2), bool)
    padded[..., 1:-1, 1:-1] = occ
    ho, wo = (h + 1) // 2, (w + 1) // 2
    out = np.zeros((*lead, ho, wo), bool)
    for di in range(3):
        for dj in range(3):
            out |= padded[..., di : di + 2 * ho : 2, dj : dj + 2 * wo : 2]
    return out


def feature_occupancy(bev: np.ndarray, num_pools: int) -> np.ndarray:
    """Active feature cells of ``bev`` ``[..., X, Y, Z]`` -> ``[..., h, w]`` bool.

    A BEV cell is active when any of its voxels is set; the mask is then max-pooled
    ``num_pools`` times with the encoder's 3x3 / stride-2 window.
    """
    occ = np.asarray(bev).any(axis=-1)
    for _ in range(num_pools):
        occ = _pool_any(occ)
    return occ


def cell_centres(voxel: VoxelConfig, hw: tuple[int, int]) -> np.ndarray:
    """Metric (x, y) of every feature cell ``[h, w, 2]``.

    Stride-2 pooling centres feature cell ``k`` on BEV cell ``k * stride``, so that is its centre.
    """
    h, w = hw
    nx, ny, _ = voxel.shape
    (x0, x1), (y0, y1) = voxel.x_range, voxel.y_range
    xs = x0 + (np.arange(h) * (nx // h) + 0.5) * (x1 - x0) / nx
    ys = y0 + (np.arange(w) * (ny // w) + 0.5) * (y1 - y0) / ny
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)


def _dilate(occ: np.ndarray, radius: int) -> np.ndarray:
    """Binary max filter of ``occ`` ``[h, w]`` over a (2r+1)^2 window."""
    if radius <= 0:
        return occ.copy()
    h, w = occ.shape
    padded = np.pad(occ, radius)
    out = np.zeros_like(occ)
    for di in range(2 * radius + 1):
        for dj in range(2 * radius + 1):
            out |= padded[di : di + h, dj : dj + w]
    return out


def _project(
    occ_src: np.ndarray,
    occ_dst: np.ndarray,
    src_to_dst: np.ndarray,
    voxel: VoxelConfig,
    radius: int,
) -> np.ndarray:
    """Cells of ``occ_src`` that land near an occupied cell of ``occ_dst`` under ``src_to_dst``."""
    h, w = occ_src.shape
    centres = cell_centres(voxel, (h, w)).reshape(-1, 2)
    moved = centres @ src_to_dst[:2, :2].T + src_to_dst[:2, 2]
    (x0, x1), (y0, y1) = voxel.x_range, voxel.y_range
    size_x, size_y = (x1 - x0) / h, (y1 - y0) / w
    origin = cell_centres(voxel, (1, 1))[0, 0]
    i = np.rint((moved[:, 0] - origin[0]) / size_x).astype(np.int64)
    j = np.rint((moved[:, 1] - origin[1]) / size_y).astype(np.int64)
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    near = _dilate(occ_dst, radius)
    hit = np.zeros(h * w, bool)
    hit[inside] = near[i[inside], j[inside]]
    return hit.reshape(h, w) & occ_src


def overlap_ground_truth(
    occ_p: np.ndarray,
    occ_q: np.ndarray,
    p_to_q: np.ndarray,
    voxel: VoxelConfig,
    radius: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell overlap maps of a pair.

    ``occ_p``, ``occ_q``: ``[h, w]`` bool occupied feature cells; ``p_to_q``: ``[3, 3]`` SE(2)
    from :func:`planar_relative_pose`. Returns ``(gt_p, gt_q)``, ``[h, w]`` bool, each a
    subset of its occupancy.
    """
    occ_p = np.asarray(occ_p, bool)
    occ_q = np.asarray(occ_q, bool)
    if occ_p.shape != occ_q.shape or occ_p.ndim != 2:
        raise ValueError(f"occupancy maps must both be [h, w], got {occ_p.shape} and {occ_q.shape}")
    gt_p = _project(occ_p, occ_q, p_to_q, voxel, radius)
    gt_q = _project(occ_q, occ_p, np.linalg.inv(p_to_q), voxel, radius)
    return gt_p, gt_q


def map_iou(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """Intersection over union of two boolean maps restricted to ``mask`` (1.0 when both empty)."""
    pred, truth, mask = (np.asarray(a, bool) for a in (pred, truth, mask))
    inter = np.sum(pred & truth & mask)
    union = np.sum((pred | truth) & mask)
    return 1.0 if union == 0 else float(inter / union)
