"""Shared tiny-network fixtures for the network tests (tiny config only; no paper forward)."""

from __future__ import annotations

import functools

import jax
import numpy as np

from c2f_jax.config import get_config
from c2f_jax.model import Network


@functools.cache
def tiny_net() -> Network:
    return Network(get_config("tiny"))


@functools.cache
def tiny_params(seed: int = 0):
    return tiny_net().init(jax.random.key(seed))


def random_bev(batch: int, seed: int = 0, empty_rows: int = 10) -> np.ndarray:
    """``[batch, X, Y, Z]`` uint8 occupancy with the first ``empty_rows`` rows of X empty."""
    shape = get_config("tiny").voxel.shape
    rng = np.random.default_rng(seed)
    bev = (rng.random((batch, *shape)) < 0.08).astype(np.uint8)
    bev[:, :empty_rows] = 0
    return bev
