"""Structure alignment: a tie-break among coarse-to-fine's near-tied candidates (beyond the paper).

The overlap score tau is nearly flat along a road (a database scan 15 m back scores about as
high as one 5 m back), so among the candidates whose tau is within ``tie_margin`` of the best,
:func:`tie_break` prefers those whose raw structure lines up with the query's within
``tie_radius`` metres. The translation comes from a phase correlation of *structure images*
(:func:`structure_image`: the BEV columns holding a voxel above the ground, 128 x 128 cells)
of the candidate and of each of the query's turned views, the view with the sharpest peak
giving it (:func:`phase_offsets`); it is the sensor-to-sensor distance when the candidate is
the same place, whatever the heading. With ``tie_peak_weight > 0`` the aligned ties are
ordered by ``tau + tie_peak_weight * peak``: a place seen again lines up with one sharp peak,
a look-alike street elsewhere (same walls, other details) with a weaker one.

Each database scan keeps its structure image bit-packed (:func:`pack`, 2 KB); a query pays one
FFT per view and, per near-tied candidate, one FFT and one inverse FFT per view.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax.config import VoxelConfig
from c2f_jax.voxelize import cell_indices, moved_points, pad_points, sensor_moves, xyz_of

STRUCTURE_SIZE = 128
MIN_HEIGHT = -1.0  # metres above the sensor's z origin: walls, poles, cars, not the ground disk
MAX_TIES = 8  # near ties aligned per query (the highest taus): bounds the cost


def structure_image(
    bev: jax.Array, voxel: VoxelConfig, min_height: float = MIN_HEIGHT, size: int = STRUCTURE_SIZE
) -> jax.Array:
    """``[..., X, Y, Z]`` occupancy -> ``[..., S, S]`` bool: the columns holding a voxel at
    least ``min_height`` m above the sensor, max-pooled to ``S = min(size, X)`` cells a side."""
    x, y = bev.shape[-3:-1]
    size = min(size, x)
    if x % size or y % size:
        raise ValueError(f"a {x} x {y} BEV grid does not pool to {size} x {size} structure cells")
    image = jnp.any(bev[..., _first_layer(voxel, min_height) :] > 0, axis=-1)
    lead = image.shape[:-2]
    image = image.reshape(*lead, size, x // size, size, y // size)
    return jnp.any(image, axis=(-3, -1))


def _first_layer(voxel: VoxelConfig, min_height: float) -> int:
    """The lowest BEV layer :func:`structure_image` keeps."""
    return max(int(np.ceil((min_height - voxel.z_range[0]) / voxel.cell_size[2])), 0)


@functools.partial(jax.jit, static_argnames=("voxel", "min_height", "size"))
def structure_images_shifted(
    points: jax.Array,
    mask: jax.Array,
    offsets: jax.Array,
    voxel: VoxelConfig,
    min_height: float = MIN_HEIGHT,
    size: int = STRUCTURE_SIZE,
) -> jax.Array:
    """``[S, s, s]`` bool: :func:`structure_image` of
    :func:`~c2f_jax.voxelize.voxelize_shifted` ``(points [N, 3], mask [N], offsets [S, 2 or
    3], voxel)``, the same cells, scattered straight into the image without the BEVs."""
    nx, ny, nz = voxel.shape
    size = min(size, nx)
    first = _first_layer(voxel, min_height)
    points = points.astype(jnp.float32)

    def view(move):
        flat, inside = cell_indices(moved_points(points, move), voxel)
        column = flat // nz
        i, j = column // ny // (nx // size), column % ny // (ny // size)
        keep = mask & inside & (flat % nz >= first) & jnp.all(jnp.isfinite(points), axis=-1)
        target = jnp.where(keep, i * size + j, size * size)
        image = jnp.zeros((size * size,), bool).at[target].set(True, mode="drop")
        return image.reshape(size, size)

    return jax.vmap(view)(sensor_moves(offsets))


def scan_structure_images(
    points: np.ndarray,
    offsets: np.ndarray,
    voxel: VoxelConfig,
    source: str = "scan",
    min_height: float = MIN_HEIGHT,
) -> jax.Array:
    """Host convenience: :func:`structure_images_shifted` of one scan ``[N, >=3]``. Only the
    points high enough for the image are padded and moved (a fifth of a street scan's)."""
    xyz = xyz_of(points, source)
    low = voxel.z_range[0] + _first_layer(voxel, min_height) * voxel.cell_size[2]
    high = xyz[xyz[:, 2] >= low - 0.01]  # a margin: the kernel makes the exact cut
    with warnings.catch_warnings():  # the scan's own voxelization warns of what pad_points finds
        warnings.simplefilter("ignore")
        padded = pad_points(high, source=source)
    return structure_images_shifted(
        jnp.asarray(padded.points),
        jnp.asarray(padded.mask),
        jnp.asarray(offsets),
        voxel,
        min_height,
    )


def pack(image: jax.Array) -> jax.Array:
    """``[..., S, S]`` bool -> ``[..., S, S / 8]`` uint8 (the database's copy)."""
    return jnp.packbits(image, axis=-1)


def unpack(packed: jax.Array, size: int = STRUCTURE_SIZE) -> jax.Array:
    """:func:`pack`'s inverse: ``[..., S, S / 8]`` uint8 -> ``[..., S, S]`` bool."""
    return jnp.unpackbits(packed, axis=-1, count=size).astype(bool)


def query_views(images: jax.Array) -> jax.Array:
    """``[1 + V, S, S]`` -> ``[4 + V, S, S]``: every quarter turn of the query's own structure
    image ``images[0]``, then its other views ``images[1:]`` (voxelized turned)."""
    turned = jnp.stack([jnp.rot90(images[0], t) for t in range(4)])
    return jnp.concatenate([turned, images[1:]])


def _padded(image: jax.Array) -> tuple[int, int]:
    return 2 * image.shape[-2], 2 * image.shape[-1]


@jax.jit
def view_spectra(images: jax.Array) -> jax.Array:
    """``[V, S, S]`` structure images of the query's views -> ``[V, 2S, S + 1]`` complex: the
    conjugate spectra :func:`phase_offsets` correlates against (zero-padded to twice the size)."""
    return jnp.conj(jnp.fft.rfft2(images.astype(jnp.float32), s=_padded(images)))


@jax.jit
def phase_peaks(
    spectra: jax.Array, packed: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``(view [M], shift [M, 2] cells, peak [M], fraction [M, 2])``: for each candidate's packed
    structure image ``[M, S, S / 8]``, the query view (a row of ``spectra``,
    :func:`view_spectra`) whose phase correlation with it peaks highest, the translation of that
    peak (whole cells), the peak, and the sub-cell part of the translation in [-1, 1] (the
    centroid of the positive correlation in the 3 x 3 cells around the peak): ``shift +
    fraction`` is the translation to a fraction of a cell."""
    size = packed.shape[-2]
    shape = (2 * size, 2 * size)
    cand = jnp.fft.rfft2(unpack(packed, size).astype(jnp.float32), s=shape)
    cross = cand[:, None] * spectra[None]
    corr = jnp.fft.irfft2(cross / (jnp.abs(cross) + 1e-3), s=shape)  # [M, V, 2S, 2S]
    flat = corr.reshape(corr.shape[0], -1)
    best = jnp.argmax(flat, axis=1)
    view, cell = best // (shape[0] * shape[1]), best % (shape[0] * shape[1])
    peak_at = jnp.stack([cell // shape[1], cell % shape[1]], axis=-1)
    steps = jnp.arange(-1, 2)
    rows = (peak_at[:, 0, None] + steps) % shape[0]  # [M, 3]
    cols = (peak_at[:, 1, None] + steps) % shape[1]
    best_view = corr[jnp.arange(corr.shape[0]), view]  # [M, 2S, 2S]
    around = best_view[jnp.arange(corr.shape[0])[:, None, None], rows[:, :, None], cols[:, None]]
    weight = jnp.maximum(around, 0.0)  # [M, 3, 3]
    total = jnp.maximum(weight.sum(axis=(1, 2)), 1e-12)
    fraction = (
        jnp.stack(
            [(weight.sum(axis=2) * steps).sum(axis=1), (weight.sum(axis=1) * steps).sum(axis=1)], -1
        )
        / total[:, None]
    )
    shift = (peak_at + size) % (2 * size) - size
    peak = jnp.take_along_axis(flat, best[:, None], axis=1)[:, 0]
    return view, shift, peak, fraction


@jax.jit
def subset_peaks(
    spectra: jax.Array, packed: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``(view [M], shift [M, 2] cells, peak [M], fraction [M, 2])`` of :func:`phase_peaks` of
    each candidate ``packed[m]`` against its own query views ``spectra[m]`` ``[M, n, ...]``
    only (``view`` indexes those ``n``)."""
    out = jax.vmap(lambda s, p: phase_peaks(s, p[None]))(spectra, packed)
    return tuple(part[:, 0] for part in out)


@jax.jit
def paired_peaks(spectra: jax.Array, packed: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(shift [M, 2] cells, peak [M], fraction [M, 2])`` of :func:`phase_peaks` of each
    query view ``spectra[m]`` against its own candidate ``packed[m]`` only (``M`` pairs, not
    ``M x M``)."""
    return subset_peaks(spectra[:, None], packed)[1:]


@jax.jit
def phase_offsets(spectra: jax.Array, packed: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(shift [M, 2] cells, peak [M])`` of :func:`phase_peaks`: the translation of the
    sharpest phase-correlation peak over the query's views, and that peak."""
    _, shift, peak, _ = phase_peaks(spectra, packed)
    return shift, peak


def shift_metres(shift: np.ndarray, voxel: VoxelConfig, size: int) -> np.ndarray:
    """``[..., 2]`` cell shifts of :func:`phase_offsets` on ``size``-cell images -> ``[..., 2]``
    metres along the candidate's x and y: where the query's sensor lies in the candidate's frame
    (when it is the same place)."""
    cell = np.array(
        [(voxel.x_range[1] - voxel.x_range[0]) / size, (voxel.y_range[1] - voxel.y_range[0]) / size]
    )
    return np.asarray(shift) * cell


def moves_onto(headings: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """``[M]`` headings (degrees, counter-clockwise) and ``[M, 2]`` translations (metres) of a
    query's sensor in other scans' frames -> ``[M, 3]`` sensor moves
    (:func:`~c2f_jax.voxelize.voxelize_shifted` offsets) that show the query's points from each
    of those scans' sensors: ``Rz(heading) p + translation``."""
    yaw = np.radians(np.asarray(headings, np.float64))
    t = np.asarray(translations, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    back = -np.stack([c * t[:, 0] + s * t[:, 1], c * t[:, 1] - s * t[:, 0]], axis=-1)
    return np.concatenate([back, -yaw[:, None]], axis=-1).astype(np.float32)


def offset_metres(shift: np.ndarray, voxel: VoxelConfig, size: int) -> np.ndarray:
    """``[M, 2]`` cell shifts of :func:`phase_offsets` on ``size``-cell images -> ``[M]`` m."""
    return np.linalg.norm(shift_metres(shift, voxel, size), axis=-1)


def near_ties(taus: np.ndarray, margin: float, most: int = MAX_TIES) -> np.ndarray:
    """``[K]`` bool: the candidates whose tau (``nan``: not verified) is within ``margin`` of the
    highest, at most the ``most`` highest."""
    valid = ~np.isnan(taus)
    if not valid.any():
        return valid
    key = np.where(valid, taus, -np.inf)
    near = valid & (key >= key.max() - margin)
    near[np.argsort(-key, kind="stable")[most:]] = False
    return near


def tie_break(
    taus: np.ndarray,
    offsets: np.ndarray,
    margin: float,
    radius: float,
    peaks: np.ndarray | None = None,
    peak_weight: float = 0.0,
) -> np.ndarray:
    """``[K]`` order of the candidates: by tau, except that among the near ties
    (:func:`near_ties`) those whose ``offsets`` ``[K]`` (metres; ``inf``: unknown) are below
    ``radius`` come first, ordered by ``tau + peak_weight * peak`` (``peaks`` ``[K]``: their
    phase-correlation peaks; the rest by tau); ``nan`` taus last."""
    order = np.argsort(np.where(np.isnan(taus), np.inf, -taus), kind="stable")
    aligned = near_ties(taus, margin) & (offsets < radius)
    fused = taus if peaks is None else taus + peak_weight * np.nan_to_num(peaks)
    first = np.flatnonzero(aligned)
    first = first[np.argsort(-fused[first], kind="stable")]
    return np.concatenate([first, order[~aligned[order]]])
