"""Candidate retrieval for large databases: one interface, an exact and a FAISS backend.

Both follow the semantics of :func:`c2f_jax.retrieval.select_candidates`: Euclidean distance,
ascending, rows with ``valid[i] == False`` (e.g. too-recent scans) are never returned, and
missing results are padded with index ``-1`` and distance ``inf``. Results are host numpy
arrays: ``idx`` int64 ``[Q, k]`` and ``dist`` float32 ``[Q, k]`` (``[k]`` for a single query).

* :func:`exact_search` / :class:`ExactBackend`: a chunked scan that keeps a running top-k, so
  a million-row database never needs a ``[Q, M]`` distance matrix (BLAS on host arrays, one
  jitted loop on a ``jax.Array`` such as a GPU-resident database); the default.
* :class:`FaissBackend`: FAISS (the optional ``fleet`` extra, ``faiss-cpu``), IVF-PQ with exact
  re-ranking, HNSW or flat; exclusion through FAISS's own ID selectors.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal, Protocol

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_CHUNK = 65536


class Backend(Protocol):
    """A growing descriptor database answering top-k queries under an exclusion mask."""

    dim: int

    def __len__(self) -> int: ...

    def add(self, desc: np.ndarray) -> None:
        """Append descriptors ``[N, D]``; they get ids ``len(self) .. len(self) + N - 1``."""

    def search(
        self, queries: np.ndarray, k: int, valid: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Top-k of ``queries [Q, D]`` (or ``[D]``) among rows with ``valid [len(self)]``."""


def _bucket(n: int, cap: int, floor: int = 8) -> int:
    """Smallest power of two >= ``n`` (at least ``floor``), capped at ``cap``."""
    return min(cap, max(floor, 1 << (max(n, 1) - 1).bit_length()))


@functools.partial(jax.jit, static_argnames=("k", "size"))
def _scan(queries, db, valid, m, *, k: int, size: int):
    """Top-k squared L2 of ``queries [Q, D]`` over rows ``[0, m)`` of ``db [cap, D]``.

    Walks windows of ``size <= m`` rows; the last window ends at ``m`` and overlaps the one
    before it (rows already seen are masked), so no padding or copy of ``db`` is needed.
    """
    q_sq = jnp.sum(queries * queries, axis=-1, keepdims=True)
    arange = jnp.arange(size, dtype=jnp.int32)

    def window(w, carry):
        best_d2, best_i = carry
        start = w * size
        lo = jnp.minimum(start, m - size)
        rows = jax.lax.dynamic_slice_in_dim(db, lo, size).astype(jnp.float32)
        keep = jax.lax.dynamic_slice_in_dim(valid, lo, size) & (lo + arange >= start)
        dots = jnp.matmul(queries, rows.T, precision=jax.lax.Precision.HIGHEST)
        d2 = jnp.maximum(q_sq - 2.0 * dots + jnp.sum(rows * rows, axis=-1)[None, :], 0.0)
        d2 = jnp.where(keep[None, :], d2, jnp.inf)
        all_d2 = jnp.concatenate([best_d2, d2], axis=1)
        all_i = jnp.concatenate([best_i, jnp.broadcast_to(lo + arange, d2.shape)], axis=1)
        neg, pos = jax.lax.top_k(-all_d2, k)
        return -neg, jnp.take_along_axis(all_i, pos, axis=1)

    init = (
        jnp.full((queries.shape[0], k), jnp.inf, jnp.float32),
        jnp.full((queries.shape[0], k), -1, jnp.int32),
    )
    return jax.lax.fori_loop(0, (m + size - 1) // size, window, init)


def _check_inputs(
    queries, db_len: int, dim: int, k: int, valid
) -> tuple[np.ndarray, np.ndarray, bool]:
    queries = np.asarray(queries, dtype=np.float32)
    single = queries.ndim == 1
    queries = queries[None] if single else queries
    if queries.ndim != 2 or queries.shape[1] != dim:
        raise ValueError(f"queries must be [Q, {dim}] or [{dim}], got shape {queries.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    valid = np.ones(db_len, bool) if valid is None else np.asarray(valid, dtype=bool)
    if valid.shape != (db_len,):
        raise ValueError(f"valid must have shape ({db_len},) like the database, got {valid.shape}")
    return queries, valid, single


def _finish(d2: np.ndarray, idx: np.ndarray, single: bool) -> tuple[np.ndarray, np.ndarray]:
    d2 = np.asarray(d2, dtype=np.float32)
    missing = ~np.isfinite(d2) | (idx < 0)
    idx = np.where(missing, -1, idx).astype(np.int64)
    dist = np.where(missing, np.inf, np.sqrt(np.maximum(d2, 0.0))).astype(np.float32)
    return (idx[0], dist[0]) if single else (idx, dist)


def _scan_device(queries: np.ndarray, db: jax.Array, valid: np.ndarray, k: int, chunk: int):
    """Run :func:`_scan` on a device array ``db [M >= 1, D]``."""
    n_q, m = queries.shape[0], db.shape[0]
    qs = np.pad(queries, ((0, _bucket(n_q, 1 << 30, floor=1) - n_q), (0, 0)))
    size = min(chunk, 1 << (m.bit_length() - 1))
    d2, idx = _scan(jax.device_put(qs), db, jax.device_put(valid), m, k=k, size=size)
    return np.asarray(d2)[:n_q], np.asarray(idx)[:n_q]


def _scan_host(
    queries: np.ndarray, db: np.ndarray, valid: np.ndarray, k: int, chunk: int, sq_norms=None
):
    """BLAS scan of a host array ``db [M, D]`` in row chunks with a running top-k (squared L2)."""
    n_q = queries.shape[0]
    q_sq = np.einsum("qd,qd->q", queries, queries)[:, None]
    best_d2 = np.full((n_q, k), np.inf, np.float32)
    best_i = np.full((n_q, k), -1, np.int64)
    for start in range(0, db.shape[0], chunk):
        rows = db[start : start + chunk].astype(np.float32, copy=False)
        r_sq = (
            np.einsum("md,md->m", rows, rows)
            if sq_norms is None
            else sq_norms[start : start + chunk]
        )
        d2 = np.maximum(q_sq - 2.0 * (queries @ rows.T) + r_sq[None, :], 0.0)
        d2[:, ~valid[start : start + chunk]] = np.inf
        all_d2 = np.concatenate([best_d2, d2], axis=1)
        all_i = np.concatenate(
            [best_i, np.broadcast_to(np.arange(start, start + rows.shape[0]), d2.shape)], axis=1
        )
        if all_d2.shape[1] > k:
            part = np.argpartition(all_d2, k - 1, axis=1)[:, :k]
            all_d2, all_i = np.take_along_axis(all_d2, part, 1), np.take_along_axis(all_i, part, 1)
        best_d2, best_i = all_d2, all_i
    order = np.lexsort((best_i, best_d2), axis=1)
    return np.take_along_axis(best_d2, order, 1), np.take_along_axis(best_i, order, 1)


def exact_search(
    queries: np.ndarray,
    db: np.ndarray | jax.Array,
    k: int,
    valid: np.ndarray | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-k of ``queries [Q, D]`` (or ``[D]``) in ``db [M, D]`` among ``valid [M]`` rows.

    Scans ``db`` in chunks of at most ``chunk`` rows keeping a running top-k, so peak extra
    memory is ``[Q, chunk]``, never ``[Q, M]``. A numpy ``db`` is scanned in place with BLAS
    (on this CPU about 8x faster than XLA's matrix-vector product); a ``jax.Array`` ``db``
    (e.g. on a GPU) with one jitted loop on its device.
    """
    if db.ndim != 2:
        raise ValueError(f"db must be [M, D], got shape {db.shape}")
    queries, valid, single = _check_inputs(queries, db.shape[0], db.shape[1], k, valid)
    if db.shape[0] == 0:
        d2, idx = np.full((queries.shape[0], k), np.inf), np.full((queries.shape[0], k), -1)
    elif isinstance(db, jax.Array):
        d2, idx = _scan_device(queries, db, valid, k, chunk)
    else:
        d2, idx = _scan_host(queries, db, valid, k, chunk)
    return _finish(d2, idx, single)


class _GrowingArray:
    """Host ``[N, D]`` float32 storage with amortised doubling on append."""

    def __init__(self, dim: int):
        self._data = np.empty((0, dim), np.float32)
        self._n = 0

    def append(self, rows: np.ndarray) -> None:
        need = self._n + rows.shape[0]
        if need > self._data.shape[0]:
            grown = np.empty(
                (max(need, 2 * self._data.shape[0], 1024), self._data.shape[1]), np.float32
            )
            grown[: self._n] = self._data[: self._n]
            self._data = grown
        self._data[self._n : need] = rows
        self._n = need

    @property
    def view(self) -> np.ndarray:
        return self._data[: self._n]


def _as_rows(desc: np.ndarray, dim: int) -> np.ndarray:
    desc = np.asarray(desc, dtype=np.float32)
    desc = desc[None] if desc.ndim == 1 else desc
    if desc.ndim != 2 or desc.shape[1] != dim:
        raise ValueError(f"descriptors must be [N, {dim}], got shape {desc.shape}")
    if not np.isfinite(desc).all():
        raise ValueError("descriptors contain NaN or inf")
    return desc


class ExactBackend:
    """Exact BLAS scan over a host float32 database (``4 * (D + 1)`` bytes per row)."""

    def __init__(self, dim: int, chunk: int = DEFAULT_CHUNK):
        self.dim = dim
        self.chunk = chunk
        self._rows = _GrowingArray(dim)
        self._sq_norms = _GrowingArray(1)

    def __len__(self) -> int:
        return self._rows.view.shape[0]

    @property
    def nbytes(self) -> int:
        return self._rows.view.nbytes + self._sq_norms.view.nbytes

    def add(self, desc: np.ndarray) -> None:
        rows = _as_rows(desc, self.dim)
        self._rows.append(rows)
        self._sq_norms.append(np.einsum("md,md->m", rows, rows)[:, None])

    def search(self, queries, k, valid=None):
        queries, valid, single = _check_inputs(queries, len(self), self.dim, k, valid)
        d2, idx = _scan_host(
            queries, self._rows.view, valid, k, self.chunk, self._sq_norms.view[:, 0]
        )
        return _finish(d2, idx, single)


@dataclass(frozen=True)
class FaissConfig:
    """FAISS index choice. ``ivfpq``: IVF with product-quantised codes whose ``k_factor * k``
    best are re-ranked by ``refine`` (``flat``: exact distances, keeps the float rows, 4 D
    bytes per row; ``sq8``: 8-bit scalar-quantised rows, D bytes per row); ``hnsw``: graph over
    float rows; ``flat``: exact brute force (reference)."""

    kind: Literal["ivfpq", "hnsw", "flat"] = "ivfpq"
    nlist: int = 1024
    nprobe: int = 32
    pq_m: int = 32
    pq_bits: int = 8
    k_factor: int = 4
    refine: Literal["flat", "sq8"] = "flat"
    train_size: int | None = None
    hnsw_m: int = 32
    ef_construction: int = 80
    ef_search: int = 128

    @property
    def min_train(self) -> int:
        """Rows buffered before an IVF index is trained (FAISS wants >= 39 per centroid)."""
        return self.train_size or 40 * max(self.nlist, 2**self.pq_bits)


def _faiss():
    try:
        import faiss
    except ImportError as err:
        raise ImportError(
            "the FAISS backend needs the optional extra: pip install 'c2f-jax[fleet]'"
        ) from err
    return faiss


class FaissBackend:
    """A FAISS index behind the :class:`Backend` interface.

    An IVF index needs training: rows are buffered (and searched exactly) until
    ``config.min_train`` have arrived, then the index is trained on them and filled.
    """

    def __init__(self, dim: int, config: FaissConfig = FaissConfig()):
        self.dim = dim
        self.config = config
        self._faiss = _faiss()
        self._pending = _GrowingArray(dim)
        self.index = self._make_index()

    def _make_index(self):
        faiss, c = self._faiss, self.config
        if c.kind == "flat":
            return faiss.IndexFlatL2(self.dim)
        if c.kind == "hnsw":
            index = faiss.IndexHNSWFlat(self.dim, c.hnsw_m)
            index.hnsw.efConstruction = c.ef_construction
            return index
        if c.kind == "ivfpq":
            if self.dim % c.pq_m:
                raise ValueError(f"pq_m={c.pq_m} must divide the descriptor dim {self.dim}")
            self._quantizer = faiss.IndexFlatL2(self.dim)
            ivf = faiss.IndexIVFPQ(self._quantizer, self.dim, c.nlist, c.pq_m, c.pq_bits)
            if c.refine == "flat":
                return faiss.IndexRefineFlat(ivf)
            if c.refine == "sq8":
                self._refine = faiss.IndexScalarQuantizer(self.dim, faiss.ScalarQuantizer.QT_8bit)
                return faiss.IndexRefine(ivf, self._refine)
            raise ValueError(f"unknown refine {c.refine!r}; choose flat or sq8")
        raise ValueError(f"unknown FAISS index kind {c.kind!r}; choose ivfpq, hnsw or flat")

    def __len__(self) -> int:
        return self.index.ntotal + self._pending.view.shape[0]

    @property
    def trained(self) -> bool:
        return self.index.is_trained

    def add(self, desc: np.ndarray) -> None:
        rows = _as_rows(desc, self.dim)
        if self.index.is_trained:
            self.index.add(rows)
            return
        self._pending.append(rows)
        buffered = self._pending.view
        if buffered.shape[0] >= self.config.min_train:
            self.index.train(buffered)
            self.index.add(buffered)
            self._pending = _GrowingArray(self.dim)

    def _params(self, valid: np.ndarray, keep: list):
        faiss, c = self._faiss, self.config
        n_valid = int(np.count_nonzero(valid))
        if n_valid == valid.shape[0]:
            sel = None
        elif valid[:n_valid].all():
            sel = faiss.IDSelectorRange(0, n_valid)
        else:
            bits = np.packbits(valid, bitorder="little")
            keep.append(bits)
            sel = faiss.IDSelectorBitmap(valid.shape[0], faiss.swig_ptr(bits))
        keep.append(sel)
        if c.kind == "flat":
            return faiss.SearchParameters(sel=sel)
        if c.kind == "hnsw":
            return faiss.SearchParametersHNSW(sel=sel, efSearch=c.ef_search)
        base = faiss.SearchParametersIVF(sel=sel, nprobe=c.nprobe)
        keep.append(base)
        return faiss.IndexRefineSearchParameters(k_factor=c.k_factor, base_index_params=base)

    def search(self, queries, k, valid=None):
        queries, valid, single = _check_inputs(queries, len(self), self.dim, k, valid)
        if not self.index.is_trained:
            idx, dist = exact_search(queries, self._pending.view, k, valid)
            return (idx[0], dist[0]) if single else (idx, dist)
        if not valid.any():
            return _finish(
                np.full((queries.shape[0], k), np.inf), np.full((queries.shape[0], k), -1), single
            )
        keep: list = []
        d2, idx = self.index.search(queries, k, params=self._params(valid, keep))
        return _finish(d2, idx, single)


def make_backend(name: str, dim: int, **config) -> Backend:
    """``"exact"`` (``chunk=`` optional) or ``"faiss-ivfpq" | "faiss-hnsw" | "faiss-flat"``
    (keyword overrides of :class:`FaissConfig`)."""
    if name == "exact":
        return ExactBackend(dim, **config)
    if name.startswith("faiss-"):
        return FaissBackend(dim, FaissConfig(kind=name.removeprefix("faiss-"), **config))
    raise ValueError(
        f"unknown retrieval backend {name!r}; choose exact, faiss-ivfpq, faiss-hnsw or faiss-flat"
    )


def ivf_lists_for(n: int) -> int:
    """A usual IVF list count for ``n`` rows: about ``4 sqrt(n)``, a power of two, >= 16."""
    return max(16, 1 << round(np.log2(4 * np.sqrt(max(n, 1)))))
