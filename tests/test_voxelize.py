"""The voxelizer: exact agreement with numpy, rotation law, vmap, padding and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from c2f_jax.config import VoxelConfig
from c2f_jax.voxelize import (
    bucket_size,
    pad_points,
    shift_grid,
    voxelize,
    voxelize_numpy,
    voxelize_scan,
    voxelize_scan_shifted,
)

SMALL = VoxelConfig(shape=(32, 32, 8))


def random_cloud(rng, n, spread=60.0):
    pts = rng.uniform(-spread, spread, (n, 3)).astype(np.float32)
    pts[:, 2] = rng.uniform(-5.0, 4.0, n)
    return pts


@pytest.mark.parametrize("n", [1, 100, 5000])
def test_matches_numpy_reference(n):
    pts = random_cloud(np.random.default_rng(n), n)
    padded = pad_points(pts)
    grid = voxelize(jnp.asarray(padded.points), jnp.asarray(padded.mask), SMALL)
    np.testing.assert_array_equal(np.asarray(grid), voxelize_numpy(pts, SMALL))


def test_paper_grid_shape_and_cell_size():
    config = VoxelConfig()
    assert config.shape == (256, 256, 32)
    np.testing.assert_allclose(config.cell_size, (100 / 256, 100 / 256, 7 / 32))
    grid = voxelize_scan(np.array([[0.1, 0.1, 0.1]]), config)
    assert grid.shape == (256, 256, 32) and grid.dtype == jnp.uint8
    assert int(grid.sum()) == 1 and int(grid[128, 128, 18]) == 1


def test_crop_edges_are_half_open():
    lo_corner = np.array([[-50.0, -50.0, -4.0]])
    hi_corner = np.array([[50.0, 0.0, 0.0]])
    assert int(voxelize_scan(lo_corner, SMALL)[0, 0, 0]) == 1
    assert int(voxelize_scan(hi_corner, SMALL).sum()) == 0


def test_masked_rows_and_padding_are_ignored():
    pts = random_cloud(np.random.default_rng(1), 200, spread=40)
    padded = pad_points(pts)
    garbage = padded.points.copy()
    garbage[~padded.mask] = 1.0  # inside the crop, must not appear
    grid = voxelize(jnp.asarray(garbage), jnp.asarray(padded.mask), SMALL)
    np.testing.assert_array_equal(np.asarray(grid), voxelize_numpy(pts, SMALL))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), quarter_turns=st.integers(1, 3))
def test_rotating_the_cloud_rotates_the_grid(seed, quarter_turns):
    rng = np.random.default_rng(seed)
    nx, ny, nz = SMALL.shape
    cells = rng.integers(0, (nx, ny, nz), size=(300, 3))
    size = np.asarray(SMALL.cell_size)
    lo = np.array([SMALL.x_range[0], SMALL.y_range[0], SMALL.z_range[0]])
    pts = (lo + (cells + 0.5) * size).astype(np.float32)  # cell centres: no boundary ambiguity
    angle = quarter_turns * np.pi / 2
    rot = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    rotated = (pts @ rot.T).astype(np.float32)
    expected = np.rot90(np.asarray(voxelize_scan(pts, SMALL)), k=quarter_turns, axes=(0, 1))
    np.testing.assert_array_equal(np.asarray(voxelize_scan(rotated, SMALL)), expected)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), di=st.integers(-5, 5), dj=st.integers(-5, 5))
def test_moving_the_sensor_by_whole_cells_shifts_the_grid(seed, di, dj):
    """The sensor moved by ``(di, dj)`` cells sees cell ``(i, j)`` of the original grid at
    ``(i - di, j - dj)``; what moves out of the crop is gone, nothing moves in."""
    rng = np.random.default_rng(seed)
    nx, ny, nz = SMALL.shape
    cells = rng.integers(0, (nx, ny, nz), size=(300, 3))
    size = np.asarray(SMALL.cell_size)
    lo = np.array([SMALL.x_range[0], SMALL.y_range[0], SMALL.z_range[0]])
    pts = (lo + (cells + 0.5) * size).astype(np.float32)
    offsets = [(0.0, 0.0), (di * size[0], dj * size[1])]
    plain, moved = np.asarray(voxelize_scan_shifted(pts, offsets, SMALL))
    np.testing.assert_array_equal(plain, np.asarray(voxelize_scan(pts, SMALL)))
    np.testing.assert_array_equal(moved, shift_grid(plain, di, dj))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), turns=st.integers(-3, 3), di=st.integers(-4, 4))
def test_a_turned_sensor_sees_the_turned_grid(seed, turns, di):
    """A yaw of ``turns`` quarter turns in the offsets turns the moved sensor's grid by as many
    (``rot90(-turns)``); a yaw of 0 in a third column changes nothing."""
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, SMALL.shape, size=(300, 3))
    size = np.asarray(SMALL.cell_size)
    lo = np.array([SMALL.x_range[0], SMALL.y_range[0], SMALL.z_range[0]])
    pts = (lo + (cells + 0.5) * size).astype(np.float32)
    offsets = [(di * size[0], 0.0), (di * size[0], 0.0)]
    moved, _ = np.asarray(voxelize_scan_shifted(pts, offsets, SMALL))
    yawed = [(di * size[0], 0.0, 0.0), (di * size[0], 0.0, turns * np.pi / 2)]
    same, turned = np.asarray(voxelize_scan_shifted(pts, yawed, SMALL))
    np.testing.assert_array_equal(same, moved)
    np.testing.assert_array_equal(turned, np.rot90(moved, -turns, (0, 1)))


def test_offsets_of_a_bad_shape_name_the_scan():
    with pytest.raises(ValueError, match="scan-7.*offsets"):
        voxelize_scan_shifted(np.zeros((5, 3), np.float32), [1.0, 2.0], SMALL, source="scan-7")


def test_shift_grid_moves_cells_against_the_sensor():
    grid = np.zeros((2, 6, 5, 2), np.uint8)
    grid[:, 4, 1, 1] = 1
    grid[:, 0, 3, 0] = 1  # leaves the crop when the sensor moves ahead
    moved = shift_grid(grid, 3, -1)
    assert moved.sum() == 2 and np.all(moved[:, 1, 2, 1] == 1)
    assert not shift_grid(grid, 6).any()


def test_vmap_equals_loop():
    rng = np.random.default_rng(2)
    clouds = [pad_points(random_cloud(rng, n), bucket=2048) for n in (10, 700, 2000)]
    points = jnp.stack([jnp.asarray(c.points) for c in clouds])
    masks = jnp.stack([jnp.asarray(c.mask) for c in clouds])
    batched = jax.vmap(lambda p, m: voxelize(p, m, SMALL))(points, masks)
    for b, c in enumerate(clouds):
        np.testing.assert_array_equal(
            np.asarray(batched[b]), np.asarray(voxelize(c.points, c.mask, SMALL))
        )


def test_compiles_once_per_bucket():
    rng = np.random.default_rng(3)
    config = VoxelConfig(shape=(16, 16, 4))
    before = voxelize._cache_size()
    for n in (1100, 1500, 2000):  # all in the 2048 bucket
        voxelize_scan(random_cloud(rng, n), config)
    assert voxelize._cache_size() == before + 1


def test_bucket_sizes():
    assert bucket_size(0) == 1024 and bucket_size(1024) == 1024
    assert bucket_size(1025) == 2048 and bucket_size(120_000) == 131_072


def test_non_finite_points_are_dropped_and_counted():
    pts = random_cloud(np.random.default_rng(4), 50, spread=40)
    dirty = pts.copy()
    dirty[[3, 7], 0] = np.nan
    dirty[11, 2] = np.inf
    with pytest.warns(UserWarning, match=r"velodyne/000007\.bin: dropped 3 points with NaN/inf"):
        padded = pad_points(dirty, source="velodyne/000007.bin")
    assert padded.num_dropped == 3 and padded.num_valid == 47
    keep = np.ones(50, bool)
    keep[[3, 7, 11]] = False
    grid = voxelize(jnp.asarray(padded.points), jnp.asarray(padded.mask), SMALL)
    np.testing.assert_array_equal(np.asarray(grid), voxelize_numpy(pts[keep], SMALL))


def test_empty_scan_gives_valid_empty_grid_with_warning():
    with pytest.warns(UserWarning, match="empty scan"):
        grid = voxelize_scan(np.zeros((0, 4), np.float32), SMALL, source="scan 12")
    assert grid.shape == SMALL.shape and int(grid.sum()) == 0


@pytest.mark.parametrize("shape", [(10,), (10, 2), (2, 3, 3)])
def test_bad_point_shape_is_a_clear_error(shape):
    with pytest.raises(ValueError, match=r"cloud\.npy: expected points of shape \[N, 3\+\]"):
        pad_points(np.zeros(shape), source="cloud.npy")


def test_overfull_bucket_is_a_clear_error():
    with pytest.raises(ValueError, match="do not fit a buffer of 1024"):
        pad_points(np.zeros((2000, 3)), bucket=1024)
