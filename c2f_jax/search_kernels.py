"""The recognizer's jitted kernels over its device database: select, verify, prepare, structure
images, their alignment and the relative pose search."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from c2f_jax import alignment
from c2f_jax.compact import compress
from c2f_jax.retrieval import select_candidates


class SearchKernels(NamedTuple):
    """The jitted functions of :func:`search_kernels`, each documented where it is defined."""

    select: Callable
    verify_at: Callable
    verify_pairs_at: Callable
    prepare: Callable
    structure: Callable
    structure_views: Callable
    align_at: Callable


@functools.lru_cache(maxsize=8)
def search_kernels(network):
    """Jitted search kernels of ``network`` (compiled once per capacity bucket and ``k``)."""

    @functools.partial(jax.jit, static_argnames="k")
    def select(query_desc, db_desc, num_database, k, turn_penalty=0.0):
        valid = jnp.arange(db_desc.shape[0]) < num_database
        return select_candidates(query_desc, db_desc, k, valid, turn_penalty)

    @jax.jit
    def verify_at(params, query_views, entries, idx):
        """``[K, T]`` tau of each of the query's views ``[T, h, w, C]`` against the database
        rows ``idx`` ``[K]`` (``nan`` where ``idx < 0``)."""
        rows = jax.tree.map(lambda b: jnp.take(b, jnp.maximum(idx, 0), axis=0), entries)
        taus = network.apply_verify_views(params, query_views, rows).T
        return jnp.where(idx[:, None] >= 0, taus, jnp.nan)

    @jax.jit
    def verify_pairs_at(params, query_views, entries, idx, views):
        """``[K, n]`` tau of database row ``idx[k]`` against query view ``views[k, j]``."""
        rows = jax.tree.map(lambda b: jnp.take(b, jnp.maximum(idx, 0), axis=0), entries)
        taus = network.apply_verify_pairs(params, query_views, rows, views)
        return jnp.where(idx[:, None] >= 0, taus, jnp.nan)

    @functools.partial(jax.jit, static_argnames="storage")
    def prepare(params, feat, storage):
        return compress(network.apply_prepare_candidate(params, feat), storage)

    @jax.jit
    def structure(bevs):
        """``[B, X, Y, Z]`` -> packed structure images ``[B, S, S / 8]``."""
        return alignment.pack(alignment.structure_image(bevs, network.config.voxel))

    @jax.jit
    def structure_views(bevs, turned):
        """``(packed structure of bevs[0], spectra of it under every quarter turn, of
        bevs[1:] and of the structure images turned [A, S, S])``: the query's database key and
        its views for the tie-break, one pass."""
        images = alignment.structure_image(bevs, network.config.voxel)
        images = jnp.concatenate([images, turned])
        return alignment.pack(images[0]), alignment.view_spectra(alignment.query_views(images))

    @jax.jit
    def align_at(spectra, structures, idx):
        """:func:`~c2f_jax.alignment.phase_peaks` against the database rows ``idx``."""
        return alignment.phase_peaks(spectra, jnp.take(structures, idx, axis=0))

    return SearchKernels(
        select, verify_at, verify_pairs_at, prepare, structure, structure_views, align_at
    )
