"""Attention-guided global descriptor: ``[B, h, w, C]`` BEV feature -> ``[B, D]`` (paper Sec. III-B).

Self-attention over the ``h*w`` cells (Q, K, V: C->C, ``softmax(QK^T / sqrt(C)) V``), then
``f' = f + MLP(cat(f, A))`` with a three-layer MLP, NetVLAD with soft assignment, intra- and
global L2 normalization, an FC layer to ``D``, optional context gating, L2 normalization.

Empty cells (``mask`` False) are masked out as attention keys and carry zero VLAD weight, so
their features cannot change the descriptor. With ``range_frequencies = 0`` (the paper) there
is no positional encoding, so the descriptor is invariant to any permutation of the cells of a
feature map. ``range_frequencies = F > 0`` adds to every occupied cell a learned projection of
``F`` sine/cosine pairs of its distance from the sensor (the grid centre): the descriptor then
knows *how far* each structure is, which tells places apart, while staying invariant to every
permutation that keeps distances, such as rotating the feature map by 90 or 180 degrees.
``layout_bins = B > 0`` adds to every cell a learned projection (zero at init) of its
:func:`occupancy_layout`, how much of the grid is occupied at each of ``B`` distances from it:
where a structure stands relative to the others, not only how far from the sensor.
``distance_bins = B > 0`` adds to the self-attention's logit of every pair of cells a learned
bias of the bin of their distance apart (zero at init), so a cell's context can weigh the
structures at a given distance from it: the layout of the place, not only the ranges of its
parts, still invariant to the permutations that keep distances. The convolutional encoder
before it is not rotation-equivariant.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax.config import TURNS, DescriptorConfig


def l2_normalize(x: jax.Array, axis: int = -1, eps: float = 1e-12) -> jax.Array:
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(jnp.square(x), axis=axis, keepdims=True), eps))


def masked_softmax(logits: jax.Array, key_mask: jax.Array) -> jax.Array:
    """Softmax over the last axis of ``logits`` ``[..., Nq, Nk]`` restricted to ``key_mask`` ``[..., Nk]``.

    Rows whose keys are all masked come out all zero instead of uniform.
    """
    weights, total = _masked_exp(logits, key_mask)
    return weights / total


def masked_attention(
    query: jax.Array,
    key: jax.Array,
    value: jax.Array,
    key_mask: jax.Array,
    bias: jax.Array | None = None,
) -> jax.Array:
    """``softmax(q k^T / sqrt(d) + bias) v`` over the keys in ``key_mask``: ``[..., Nq, d]`` ->
    ``[..., Nq, dv]``; ``bias`` broadcasts to ``[..., Nq, Nk]``.

    Normalizes after the value product (one pass less over the ``Nq x Nk`` weights); queries
    with no valid key get zeros.
    """
    logits = jnp.einsum("...qd,...kd->...qk", query, key) * (1.0 / jnp.sqrt(float(query.shape[-1])))
    if bias is not None:
        logits = logits + bias
    weights, total = _masked_exp(logits, key_mask)
    return jnp.einsum("...qk,...kv->...qv", weights, value) / total


def _masked_exp(logits: jax.Array, key_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    keep = key_mask[..., None, :]
    peak = jax.lax.stop_gradient(jnp.max(jnp.where(keep, logits, -1e30), axis=-1, keepdims=True))
    weights = jnp.where(keep, jnp.exp(jnp.minimum(logits - peak, 0.0)), 0.0)
    return weights, jnp.maximum(jnp.sum(weights, axis=-1, keepdims=True), 1e-30)


def cell_ranges(h: int, w: int) -> jax.Array:
    """``[h * w]`` distance of each cell centre from the grid centre, in half-widths (1 at an edge)."""
    i = (jnp.arange(h) + 0.5 - h / 2) / (h / 2)
    j = (jnp.arange(w) + 0.5 - w / 2) / (w / 2)
    return jnp.hypot(i[:, None], j[None, :]).reshape(h * w)


# the bias is this times its parameter, so that optimizer steps of the learning rate's size
# move it as far as the logits of the projections move
DISTANCE_BIAS_SCALE = 4.0


def distance_bins(h: int, w: int, bins: int, views: int = 1) -> np.ndarray:
    """``[views * h * w, views * h * w]`` int32 bin of the distance between two cell centres of
    an ``h x w`` grid, ``bins`` equal bins from 0 to that of opposite corners; cells of different
    views are compared by their grid positions. A constant of the shapes (numpy, not traced)."""
    i, j = np.divmod(np.arange(h * w), w)
    gap = np.hypot(i[:, None] - i[None, :], j[:, None] - j[None, :])
    index = np.minimum(
        (gap * (bins / max(math.hypot(h - 1, w - 1), 1.0))).astype(np.int32), bins - 1
    )
    return np.tile(index, (views, views))


def occupancy_layout(mask: jax.Array, bins: int) -> jax.Array:
    """``[B, T, h, w]`` occupancy -> ``[B, T, h * w, bins]``: for each cell, the occupied fraction
    of the grid's cells in each :func:`distance_bins` bin of distance from it (a shape context
    of the cell, unchanged by the permutations that keep distances)."""
    b, t, h, w = mask.shape
    ring = np.eye(bins, dtype=np.float32)[distance_bins(h, w, bins)]  # [hw, hw, bins]
    ring = ring / np.maximum(ring.sum(axis=1, keepdims=True), 1.0)
    return jnp.einsum("ijk,btj->btik", ring.astype(mask.dtype), mask.reshape(b, t, h * w))


def range_features(h: int, w: int, frequencies: int) -> jax.Array:
    """``[h * w, 2F]`` sines and cosines of ``k pi r / 2`` (``k = 1..F``) of :func:`cell_ranges`."""
    phase = cell_ranges(h, w)[:, None] * (jnp.pi / 2) * jnp.arange(1, frequencies + 1)
    return jnp.concatenate([jnp.sin(phase), jnp.cos(phase)], -1)


class MLP(nn.Module):
    """Dense layers with ReLU between them (none after the last)."""

    widths: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, width in enumerate(self.widths):
            if i:
                x = nn.relu(x)
            x = nn.Dense(width, name=f"dense{i}")(x)
        return x


class SelfAttention(nn.Module):
    """``f + MLP(cat(f, softmax(QK^T/sqrt(C) + b)V))`` over cells ``[B, N, C]`` with key mask
    ``[B, N]``; with ``distance_bins``, ``b`` is a learned bias (zero at init) per bin of
    ``pair_bins`` ``[N, N]``."""

    mlp_hidden: int
    distance_bins: int = 0

    @nn.compact
    def __call__(self, f: jax.Array, mask: jax.Array, pair_bins: np.ndarray | None = None):
        c = f.shape[-1]
        q, k, v = (nn.Dense(c, name=n)(f) for n in ("query", "key", "value"))
        bias = None
        if self.distance_bins:
            shape = (self.distance_bins,)
            table = self.param("distance_bias", nn.initializers.zeros, shape, f.dtype)
            bias = DISTANCE_BIAS_SCALE * table[pair_bins]
        context = masked_attention(q, k, v, mask, bias)
        fused = MLP((self.mlp_hidden, self.mlp_hidden, c), name="mlp")(
            jnp.concatenate([f, context], -1)
        )
        return f + fused


class NetVLAD(nn.Module):
    """Masked NetVLAD: cells ``[B, N, C]``, weights ``[B, N]`` -> ``[B, clusters * C]`` (L2-normalized)."""

    clusters: int

    @nn.compact
    def __call__(self, x: jax.Array, weight: jax.Array) -> jax.Array:
        c = x.shape[-1]
        assign = jax.nn.softmax(nn.Dense(self.clusters, name="assign")(x), axis=-1)
        assign = assign * weight[..., None]
        centers = self.param(
            "centers", nn.initializers.normal(1.0 / jnp.sqrt(c)), (self.clusters, c)
        )
        vlad = jnp.einsum("bnk,bnc->bkc", assign, x) - jnp.sum(assign, axis=1)[..., None] * centers
        vlad = l2_normalize(vlad, axis=-1)
        return l2_normalize(vlad.reshape(x.shape[0], -1))


def quarter_turns(turns: int) -> tuple[int, ...]:
    """Quarter turns of ``turns`` views: 1 -> (0,), 2 -> (0, 2), 4 -> (0, 1, 2, 3).

    The views of ``t`` turns are every ``T // t``-th of those of ``T >= t`` turns."""
    if turns not in TURNS:
        raise ValueError(f"turns must be one of {TURNS}, got {turns}")
    return tuple(range(0, 4, 4 // turns))


class Descriptor(nn.Module):
    """``[B, T, h, w, C]`` features of ``T`` views + ``[B, T, h, w]`` masks -> ``[B, dim]``
    (``[B, members * dim]``: the heads ``member0 ...`` concatenated, divided by
    ``sqrt(members)``, so squared distances are the mean of the heads').

    The cells of all views form one set (self-attention and NetVLAD run over ``T*h*w`` cells).
    A scan without any occupied cell gets a constant (parameter-only) descriptor.
    """

    config: DescriptorConfig

    @nn.compact
    def __call__(self, feat: jax.Array, mask: jax.Array) -> jax.Array:
        cfg = self.config
        if cfg.members > 1:
            single = dataclasses.replace(cfg, members=1)
            heads = [Descriptor(single, name=f"member{i}")(feat, mask) for i in range(cfg.members)]
            return jnp.concatenate(heads, axis=-1) / math.sqrt(cfg.members)
        b, t, h, w, c = feat.shape
        m = mask.reshape(b, t * h * w).astype(feat.dtype)
        f = feat.reshape(b, t, h * w, c)
        if cfg.range_frequencies:
            position = range_features(h, w, cfg.range_frequencies).astype(f.dtype)
            f = f + nn.Dense(c, name="range")(position)
        if cfg.layout_bins:
            layout = occupancy_layout(m.reshape(b, t, h, w), cfg.layout_bins)
            f = f + nn.Dense(c, use_bias=False, kernel_init=nn.initializers.zeros, name="layout")(
                layout
            )
        f = f.reshape(b, t * h * w, c) * m[..., None]
        pairs = distance_bins(h, w, cfg.distance_bins, t) if cfg.distance_bins else None
        f = SelfAttention(cfg.mlp_hidden, cfg.distance_bins, name="attention")(f, m > 0, pairs)
        v = NetVLAD(cfg.clusters, name="netvlad")(f, m)
        v = nn.Dense(cfg.dim, name="fc")(v)
        if cfg.context_gating:
            v = v * jax.nn.sigmoid(nn.Dense(cfg.dim, name="gating")(v))
        return l2_normalize(v)
