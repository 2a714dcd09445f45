"""Affinity-based candidate selection: the ``k`` database descriptors nearest to a query (Euclidean)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


def turned_distance(query_views: jax.Array, db_desc: jax.Array, turn_penalty) -> jax.Array:
    """``[M]`` distance of each row of ``db_desc`` ``[M, D]`` to the nearest of the query's views
    ``[T, D]`` (view 0: the scan as it is) plus that view's penalty: ``turn_penalty`` for views
    ``1 .. T-1`` (a scalar), or ``turn_penalty[t]`` for view ``t`` (a ``[T]`` array)."""
    q = query_views.astype(jnp.float32)
    db = db_desc.astype(jnp.float32)
    sq = jnp.sum(q * q, axis=-1)[:, None] + jnp.sum(db * db, axis=-1)[None] - 2.0 * (q @ db.T)
    dist = jnp.sqrt(jnp.maximum(sq, 0.0))
    penalty = jnp.asarray(turn_penalty, jnp.float32)
    if penalty.ndim == 0:
        penalty = jnp.where(jnp.arange(q.shape[0]) > 0, penalty, 0.0)
    return jnp.min(dist + penalty[:, None], axis=0)


@functools.partial(jax.jit, static_argnames=("k",))
def _select(query_views: jax.Array, db_desc: jax.Array, valid: jax.Array, k: int, turn_penalty):
    dist = jnp.where(valid, turned_distance(query_views, db_desc, turn_penalty), jnp.inf)
    neg, idx = jax.lax.top_k(-dist, k)
    dist = -neg
    return jnp.where(jnp.isfinite(dist), idx, -1), dist


def select_candidates(
    query_desc: jax.Array,
    db_desc: jax.Array,
    k: int,
    valid: jax.Array | None = None,
    turn_penalty=0.0,
) -> tuple[jax.Array, jax.Array]:
    """Top-``k`` nearest rows of ``db_desc`` ``[M, D]`` to ``query_desc`` ``[D]``, or to the
    nearest of a query's views ``[T, D]`` (:func:`turned_distance`; ``turn_penalty`` a scalar
    for views ``1 .. T-1`` or one per view ``[T]``).

    ``valid`` ``[M]`` bool marks selectable rows (e.g. False for unfilled slots and the scans
    too recent to count as a revisit). Returns ``(idx [k] int32, dist [k] float32)`` sorted by
    distance; invalid rows are never returned: when fewer than ``k`` rows are valid (or
    ``k > M``) the tail is ``idx = -1``, ``dist = inf``. Jitted once per ``(M, D, k)``.
    """
    if (
        query_desc.ndim not in (1, 2)
        or db_desc.ndim != 2
        or db_desc.shape[1] != query_desc.shape[-1]
    ):
        raise ValueError(
            f"select_candidates: need query [D] or [T, D] and database [M, D], got {query_desc.shape} and {db_desc.shape}"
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
    views = jnp.atleast_2d(jnp.asarray(query_desc))
    penalty = jnp.asarray(turn_penalty, jnp.float32)
    if penalty.ndim == 1 and penalty.shape[0] != views.shape[0]:
        raise ValueError(
            f"select_candidates: {views.shape[0]} query views but {penalty.shape[0]} penalties"
        )
    return _select(views, jnp.asarray(db_desc), valid, k, penalty)


def before(query_index: int, size: int, exclude_recent: int = 50) -> np.ndarray:
    """``[size]`` bool: rows ``0 .. query_index - exclude_recent - 1`` (older scans only)."""
    valid = np.zeros(size, bool)
    valid[: max(query_index - exclude_recent, 0)] = True
    return valid
