"""Compact storage of verify-ready database entries (the paper's main memory limitation).

A database scan is kept as an :class:`~c2f_jax.overlap.Entry` (what ``Network.prepare_candidate``
returns). :func:`compress` stores its arrays as ``float32``, ``bfloat16`` or ``int8`` (symmetric,
one float32 scale per cell and array); ``Network.verify`` accepts any of them and decodes inside
its jit. Entries already hold only occupied cells, padded to a static count;
:func:`pack_occupied` / :func:`unpack_occupied` drop / restore that padding for host-side
storage (variable length per scan, so unpack before stacking a batch).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax.overlap import Entry

FORMATS = ("float32", "bfloat16", "int8")


class Int8(NamedTuple):
    """``values * scale`` with ``values`` int8 ``[..., d]`` and ``scale`` float32 ``[..., 1]``."""

    values: jax.Array
    scale: jax.Array


def _is_leaf(x) -> bool:
    return isinstance(x, Int8)


_FLOATS = Entry._fields[:5]


def compress(entry: Entry, fmt: str = "bfloat16") -> Entry:
    """Entry with its float arrays stored in ``fmt`` (one of :data:`FORMATS`), ``valid`` as bool."""
    if fmt not in FORMATS:
        raise ValueError(f"compress: unknown format {fmt!r}; choose one of {FORMATS}")

    def encode(x):
        if fmt == "float32":
            return jnp.asarray(x, jnp.float32)
        if fmt == "bfloat16":
            return jnp.asarray(x, jnp.bfloat16)
        scale = jnp.max(jnp.abs(x), axis=-1, keepdims=True) / 127.0
        safe = jnp.where(scale > 0, scale, 1.0)
        return Int8(jnp.round(x / safe).astype(jnp.int8), scale.astype(jnp.float32))

    arrays = [encode(getattr(entry, name)) for name in _FLOATS]
    return Entry(*arrays, jnp.asarray(entry.cells, jnp.int32), jnp.asarray(entry.valid) > 0)


def decompress(entry: Entry) -> Entry:
    """Inverse of :func:`compress` (float32 arrays and ``valid``); float32 entries pass through."""

    def decode(x):
        if isinstance(x, Int8):
            return x.values.astype(jnp.float32) * x.scale
        return jnp.asarray(x).astype(jnp.float32)

    arrays = [decode(getattr(entry, name)) for name in _FLOATS]
    return Entry(*arrays, jnp.asarray(entry.cells, jnp.int32), decode(entry.valid))


def stack(entries: list[Entry]) -> Entry:
    """Stack unbatched entries (same format) into one database entry with leading axis ``M``."""
    if not entries:
        raise ValueError("stack: no entries given")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *entries)


def take(entries: Entry, idx: jax.Array) -> Entry:
    """Rows ``idx`` ``[K]`` of a stacked database entry (e.g. from ``select_candidates``).

    ``idx = -1`` (no candidate) picks row 0; mask the resulting ``tau`` with ``idx >= 0``.
    """
    safe = jnp.maximum(jnp.asarray(idx), 0)
    return jax.tree.map(lambda x: jnp.take(x, safe, axis=0), entries)


def nbytes(tree) -> int:
    """Bytes held by the arrays of a pytree."""
    return int(sum(np.asarray(x).nbytes for x in jax.tree.leaves(tree)))


def pack_occupied(entry: Entry) -> dict[str, np.ndarray]:
    """Host copy of one (unbatched) entry without its padding rows; cell indices as int16."""
    keep = np.asarray(entry.valid).reshape(-1) > 0
    cells = np.asarray(entry.cells)[keep]
    packed: dict[str, np.ndarray] = {
        "cells": cells.astype(np.int16 if cells.max(initial=0) < 2**15 else np.int32)
    }
    packed["rows"] = np.asarray(keep.size, np.int32)
    packed["dense"] = np.asarray(np.array_equal(np.asarray(entry.cells), np.arange(keep.size)))
    for name in _FLOATS:
        x = getattr(entry, name)
        leaves = (
            {f"{name}.values": x.values, f"{name}.scale": x.scale}
            if isinstance(x, Int8)
            else {name: x}
        )
        packed.update({key: np.asarray(leaf)[keep] for key, leaf in leaves.items()})
    return packed


def unpack_occupied(packed: dict[str, np.ndarray]) -> Entry:
    """Padded :class:`Entry` (as :func:`compress` left it) from :func:`pack_occupied` output."""
    rows, n = int(packed["rows"]), len(packed["cells"])
    at = packed["cells"].astype(np.int64) if bool(packed["dense"]) else np.arange(n)

    def pad(x):
        out = np.zeros((rows, *x.shape[1:]), x.dtype)
        out[at] = x
        return jnp.asarray(out)

    fields = []
    for name in _FLOATS:
        if name in packed:
            fields.append(pad(packed[name]))
        else:
            fields.append(Int8(pad(packed[f"{name}.values"]), pad(packed[f"{name}.scale"])))
    valid = np.zeros(rows, bool)
    valid[at] = True
    cells = (
        np.arange(rows, dtype=np.int32)
        if bool(packed["dense"])
        else np.asarray(pad(packed["cells"].astype(np.int32)))
    )
    return Entry(*fields, jnp.asarray(cells), jnp.asarray(valid))
