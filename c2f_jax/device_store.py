"""A database on the device that grows row by row in capacity buckets."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


@functools.partial(jax.jit, donate_argnums=0)
def _set_rows(buffers, index: jax.Array, rows):
    return jax.tree.map(
        lambda b, r: jax.lax.dynamic_update_index_in_dim(b, r.astype(b.dtype), index, 0),
        buffers,
        rows,
    )


class GrowingStore:
    """A pytree of device arrays ``[capacity, ...]`` filled row by row.

    Capacity doubles when full (one copy, then in-place donated writes), so jitted consumers
    see only a few distinct shapes over a long run.
    """

    def __init__(self, capacity: int = 256):
        self.size = 0
        self.data = None
        self._initial = capacity

    @property
    def capacity(self) -> int:
        return 0 if self.data is None else jax.tree.leaves(self.data)[0].shape[0]

    def append(self, rows) -> int:
        if self.data is None:
            self.data = jax.tree.map(lambda r: jnp.zeros((self._initial, *r.shape), r.dtype), rows)
        elif self.size == self.capacity:
            self.data = jax.tree.map(lambda b: jnp.concatenate([b, jnp.zeros_like(b)]), self.data)
        self.data = _set_rows(self.data, jnp.int32(self.size), rows)
        self.size += 1
        return self.size - 1

    def restore(self, rows, size: int) -> None:
        """Replace the contents with ``rows`` (a pytree of ``[size, ...]`` arrays), padded to a
        capacity that doubles from the initial one, as appending them one by one would."""
        capacity = self._initial
        while capacity < size:
            capacity *= 2

        def pad(leaf):
            return jnp.concatenate(
                [leaf, jnp.zeros((capacity - size, *leaf.shape[1:]), leaf.dtype)]
            )

        self.data, self.size = jax.tree.map(pad, rows), size
