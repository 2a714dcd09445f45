"""Point cloud -> multi-layer occupancy BEV, by one jitted scatter.

The pure core is :func:`voxelize` (padded buffer + validity mask -> grid). Host helpers pad a
scan to a bucketed size, so the jitted function compiles once per bucket, and drop non-finite
points with a warning instead of letting them land anywhere.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax.config import VoxelConfig

MIN_BUCKET = 1024
PAPER_GRID = VoxelConfig()


def cell_indices(points, config: VoxelConfig, xp=jnp):
    """Flat cell index of each point and whether it lies inside the crop. ``points``: [N, 3]."""
    nx, ny, nz = config.shape
    lo = xp.asarray([config.x_range[0], config.y_range[0], config.z_range[0]], dtype=points.dtype)
    hi = xp.asarray([config.x_range[1], config.y_range[1], config.z_range[1]], dtype=points.dtype)
    size = xp.asarray([nx, ny, nz], dtype=points.dtype)
    scaled = (points - lo) * (size / (hi - lo))
    ijk = xp.floor(scaled).astype(xp.int32)
    inside = xp.all(
        (points >= lo) & (points < hi) & (ijk >= 0) & (ijk < size.astype(xp.int32)), axis=-1
    )
    flat = (ijk[..., 0] * ny + ijk[..., 1]) * nz + ijk[..., 2]
    return flat, inside


@functools.partial(jax.jit, static_argnames=("config", "dtype"))
def voxelize(
    points: jax.Array, mask: jax.Array, config: VoxelConfig = PAPER_GRID, dtype=jnp.uint8
) -> jax.Array:
    """Binary occupancy of ``points`` ``[N, 3]`` (rows where ``mask`` ``[N]`` is True).

    Returns ``[X, Y, Z]`` (``config.shape``) with 1 where at least one valid point falls.
    Points outside the crop or non-finite are ignored. ``vmap`` over a leading batch axis works.
    """
    points = points.astype(jnp.float32)
    flat, inside = cell_indices(points, config, jnp)
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    total = int(np.prod(config.shape))
    target = jnp.where(mask & inside & finite, flat, total)  # out of bounds: dropped
    grid = jnp.zeros((total,), dtype).at[target].set(1, mode="drop")
    return grid.reshape(config.shape)


@functools.partial(jax.jit, static_argnames=("config", "dtype"))
def voxelize_shifted(
    points: jax.Array,
    mask: jax.Array,
    offsets: jax.Array,
    config: VoxelConfig = PAPER_GRID,
    dtype=jnp.uint8,
) -> jax.Array:
    """BEVs ``[S, X, Y, Z]`` of ``points`` ``[N, 3]`` seen from the sensor moved by each of
    ``offsets`` ``[S, 2]`` (metres along its own x and y, heading unchanged): the grid of
    ``points - (dx, dy, 0)``. Moving by a whole number of cells shifts the grid by as many.
    ``offsets`` ``[S, 3]``: the third column turns the moved sensor by that yaw (radians,
    counter-clockwise), the grid of ``Rz(-yaw) (points - (dx, dy, 0))``; a quarter turn turns
    the grid as ``np.rot90(grid, -1, (0, 1))`` does."""
    points = points.astype(jnp.float32)
    return jax.vmap(lambda move: voxelize(moved_points(points, move), mask, config, dtype))(
        sensor_moves(offsets)
    )


def sensor_moves(offsets: jax.Array) -> jax.Array:
    """``[S, 2]`` or ``[S, 3]`` sensor moves -> ``[S, 3]`` ``(dx, dy, yaw)`` float32."""
    offsets = jnp.asarray(offsets, jnp.float32)
    if offsets.shape[-1] == 2:
        offsets = jnp.pad(offsets, ((0, 0), (0, 1)))
    return offsets


def moved_points(points: jax.Array, move: jax.Array) -> jax.Array:
    """``points`` ``[N, 3]`` in the frame of the sensor moved by ``move`` = ``(dx, dy, yaw)``
    (metres along its x and y, then turned counter-clockwise): ``Rz(-yaw) (p - (dx, dy, 0))``."""
    c, s = jnp.cos(move[2]), jnp.sin(move[2])
    x, y = points[:, 0] - move[0], points[:, 1] - move[1]
    return jnp.stack([c * x + s * y, c * y - s * x, points[:, 2]], axis=-1)


def shift_grid(bev: np.ndarray, di: int, dj: int = 0) -> np.ndarray:
    """Occupancy ``[..., X, Y, Z]`` as the sensor moved by ``(di, dj)`` whole cells sees it: cell
    ``(i, j)`` goes to ``(i - di, j - dj)``, what leaves the crop is gone, nothing comes in (the
    law :func:`voxelize_shifted` obeys for whole-cell moves; for grids whose points are gone)."""
    bev = np.asarray(bev)
    nx, ny = bev.shape[-3:-1]
    out = np.zeros_like(bev)
    if abs(di) >= nx or abs(dj) >= ny:
        return out
    src = bev[..., max(di, 0) : nx + min(di, 0), max(dj, 0) : ny + min(dj, 0), :]
    out[..., max(-di, 0) : nx + min(-di, 0), max(-dj, 0) : ny + min(-dj, 0), :] = src
    return out


def voxelize_numpy(points: np.ndarray, config: VoxelConfig = PAPER_GRID) -> np.ndarray:
    """Straightforward numpy reference of :func:`voxelize` for ``points`` ``[N, 3]``."""
    points = np.asarray(points, dtype=np.float32)
    points = points[np.all(np.isfinite(points), axis=1)]
    flat, inside = cell_indices(points, config, np)
    grid = np.zeros(int(np.prod(config.shape)), np.uint8)
    grid[flat[inside]] = 1
    return grid.reshape(config.shape)


def bucket_size(n: int, min_bucket: int = MIN_BUCKET) -> int:
    """Smallest power of two >= max(n, min_bucket): the padded length for ``n`` points."""
    return max(min_bucket, 1 << max(0, int(n) - 1).bit_length())


class PaddedPoints(NamedTuple):
    points: np.ndarray  # [bucket, 3] float32
    mask: np.ndarray  # [bucket] bool
    num_valid: int
    num_dropped: int  # non-finite rows removed


def xyz_of(points: np.ndarray, source: str = "scan") -> np.ndarray:
    """``[N, 3]`` float32 coordinates of ``points`` ``[N, >=3]`` (an error naming ``source``
    for any other shape)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"{source}: expected points of shape [N, 3+], got {points.shape}")
    return points[:, :3].astype(np.float32, copy=False)


def pad_points(points: np.ndarray, bucket: int | None = None, source: str = "scan") -> PaddedPoints:
    """Drop non-finite rows of ``points`` ``[N, >=3]`` and pad to a bucketed length.

    Warns (naming ``source``) when rows are dropped or the scan is empty.
    """
    xyz = xyz_of(points, source)
    finite = np.all(np.isfinite(xyz), axis=1)
    dropped = int(len(xyz) - finite.sum())
    if dropped:
        warnings.warn(f"{source}: dropped {dropped} points with NaN/inf coordinates", stacklevel=2)
        xyz = xyz[finite]
    if len(xyz) == 0:
        warnings.warn(f"{source}: empty scan, its BEV is all zeros", stacklevel=2)
    size = bucket_size(len(xyz)) if bucket is None else bucket
    if len(xyz) > size:
        raise ValueError(f"{source}: {len(xyz)} points do not fit a buffer of {size}")
    buf = np.zeros((size, 3), np.float32)
    buf[: len(xyz)] = xyz
    mask = np.zeros(size, bool)
    mask[: len(xyz)] = True
    return PaddedPoints(buf, mask, len(xyz), dropped)


def voxelize_scan(
    points: np.ndarray, config: VoxelConfig = PAPER_GRID, source: str = "scan"
) -> jax.Array:
    """Host convenience: clean, pad and voxelize one scan ``[N, >=3]`` -> ``[X, Y, Z]`` uint8."""
    padded = pad_points(points, source=source)
    return voxelize(jnp.asarray(padded.points), jnp.asarray(padded.mask), config)


def voxelize_scan_shifted(
    points: np.ndarray, offsets, config: VoxelConfig = PAPER_GRID, source: str = "scan"
) -> jax.Array:
    """Host convenience: :func:`voxelize_shifted` of one scan ``[N, >=3]`` -> ``[S, X, Y, Z]``
    (``offsets`` ``[S, 2]`` or, with yaws, ``[S, 3]``)."""
    offsets = np.asarray(offsets, np.float32)
    if offsets.ndim != 2 or offsets.shape[1] not in (2, 3):
        raise ValueError(f"{source}: offsets must be [S, 2] or [S, 3], got shape {offsets.shape}")
    padded = pad_points(points, source=source)
    return voxelize_shifted(
        jnp.asarray(padded.points), jnp.asarray(padded.mask), jnp.asarray(offsets), config
    )
