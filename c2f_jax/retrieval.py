"""Affinity-based candidate selection: the ``k`` database descriptors nearest to a query (Euclidean)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.partial(jax.jit, static_argnames=("k",))
def _select(query_desc: jax.Array, db_desc: jax.Array, valid: jax.Array, k: int):
    q = query_desc.astype(jnp.float32)
    db = db_desc.astype(jnp.float32)
    sq = jnp.sum(q * q) + jnp.sum(db * db, axis=-1) - 2.0 * (db @ q)
    dist = jnp.where(valid, jnp.sqrt(jnp.maximum(sq, 0.0)), jnp.inf)
    neg, idx = jax.lax.top_k(-dist, k)
    dist = -neg
    return jnp.where(jnp.isfinite(dist), idx, -1), dist


def select_candidates(
    query_desc: jax.Array, db_desc: jax.Array, k: int, valid: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Top-``k`` nearest rows of ``db_desc`` ``[M, D]`` to ``query_desc`` ``[D]``.

    ``valid`` ``[M]`` bool marks selectable rows (e.g. False for unfilled slots and the scans
    too recent to count as a revisit). Returns ``(idx [k] int32, dist [k] float32)`` sorted by
    distance; invalid rows are never returned: when fewer than ``k`` rows are valid (or
    ``k > M``) the tail is ``idx = -1``, ``dist = inf``. Jitted once per ``(M, D, k)``.
    """
    if query_desc.ndim != 1 or db_desc.ndim != 2 or db_desc.shape[1] != query_desc.shape[0]:
        raise ValueError(
            f"select_candidates: need query [D] and database [M, D], got {query_desc.shape} and {db_desc.shape}"
        )
    if k < 1:
        raise ValueError(f"select_candidates: k must be >= 1, got {k}")
    m = db_desc.shape[0]
    valid = jnp.ones((m,), bool) if valid is None else jnp.asarray(valid, bool)
    if valid.shape != (m,):
        raise ValueError(f"select_candidates: valid must be [{m}], got {valid.shape}")
    if k > m:
        db_desc = jnp.concatenate(
            [jnp.asarray(db_desc), jnp.zeros((k - m, db_desc.shape[1]), db_desc.dtype)]
        )
        valid = jnp.concatenate([valid, jnp.zeros((k - m,), bool)])
    return _select(jnp.asarray(query_desc), jnp.asarray(db_desc), valid, k)


def before(query_index: int, size: int, exclude_recent: int = 50) -> np.ndarray:
    """``[size]`` bool: rows ``0 .. query_index - exclude_recent - 1`` (older scans only)."""
    valid = np.zeros(size, bool)
    valid[: max(query_index - exclude_recent, 0)] = True
    return valid
