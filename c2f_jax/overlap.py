"""Overlap head: cross-attention both ways with shared weights and a conv classification head.

Paper Sec. III-C, for a pair of BEV features ``f_P, f_Q`` ``[h, w, C]``::

    r_P = f_P + MLP(cat(f_P, att(f_P, f_Q, f_Q)))        (and the same with P, Q swapped)
    gamma_P = sigmoid(conv3x3(relu(conv3x3(r_P))))       [h, w]
    tau = (sum(gamma_P) / N_P + sum(gamma_Q) / N_Q) / 2  over the occupied cells

``att`` is single-head scaled dot-product attention whose keys are restricted to the partner's
occupied cells; the MLP is ``cat(f, att) -> mlp_hidden -> C``. The computation is regrouped
(exactly, by linearity) so that everything that depends on one scan only is done once per scan:

* the value projection maps straight to the MLP's hidden width (``W_v W_1b`` as one matrix);
* ``f W_1a + b_1`` (the MLP's own-feature half) is precomputed;
* the MLP's output layer ``W_2`` is folded into the first head conv (``K_1' = W_2 K_1``), and
  ``conv(f + b_2) + c_1`` is precomputed, because ``conv(r) = conv(f + b_2) + conv_{K_1'}(h)``.

:func:`prepare` turns one feature map into such an :class:`Entry`; :func:`pair_logits` is the
per-pair work: two ``M x M`` attentions, one ``3x3 mlp_hidden -> head_hidden`` conv and one
``3x3 head_hidden -> 1`` conv per side. Only occupied cells are attended over and carried:
an entry holds the ``max_cells`` occupied cells nearest the sensor (all when 0), gathered and
padded to a static count, and cells outside it are zeroed after every conv (submanifold
emulation), so empty cells change nothing; with a cap, attention costs ``M^2``, not ``(h*w)^2``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from c2f_jax.config import OverlapConfig
from c2f_jax.descriptor import masked_attention

Params = dict[str, jax.Array]


class Entry(NamedTuple):
    """Verify-ready arrays of one scan's ``M`` kept cells (leading batch axes allowed).

    Rows are the scan's occupied cells nearest the sensor, at most ``M`` (``max_cells``),
    padded to ``M`` with ``valid = 0`` rows; without a cap, ``M = h*w`` rows in grid order.
    """

    query: jax.Array  # [M, attn_dim]
    key: jax.Array  # [M, attn_dim]
    value: jax.Array  # [M, mlp_hidden]
    own: jax.Array  # [M, mlp_hidden]  f W_1a + b_1
    base: jax.Array  # [M, head_hidden]  (conv_{K_1}(f + b_2 mask) + c_1) at the cell
    cells: jax.Array  # [M] int32 flat index into the h*w grid
    valid: jax.Array  # [M] float32, 1 for real rows


def param_shapes(config: OverlapConfig, channels: int) -> dict[str, jax.ShapeDtypeStruct]:
    """Shapes of the overlap head's parameters for ``channels``-wide BEV features."""
    dk, hid, hh = config.attn_dim, config.mlp_hidden, config.head_hidden
    kernels = {
        "query": (channels, dk),
        "key": (channels, dk),
        "value": (channels, hid),
        "own": (channels, hid),
        "out": (hid, channels),
        "conv1": (3, 3, channels, hh),
        "conv2": (3, 3, hh, 1),
    }
    shapes = {}
    for name, shape in kernels.items():
        shapes[name] = jax.ShapeDtypeStruct(shape, jnp.float32)
        shapes[f"{name}_bias"] = jax.ShapeDtypeStruct(shape[-1:], jnp.float32)
    return shapes


def _conv3x3(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """``[..., h, w, ci]`` * ``[3, 3, ci, co]`` -> ``[..., h, w, co]``, SAME padding."""
    lead = x.shape[:-3]
    x4 = x.reshape((-1,) + x.shape[-3:])
    y = jax.lax.conv_general_dilated(
        x4, kernel, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    return y.reshape(lead + y.shape[1:])


def keep_cells(mask: jax.Array, max_cells: int) -> tuple[jax.Array, jax.Array]:
    """``(cells [M], valid [M])``: the occupied cells of ``mask`` ``[h, w]`` nearest the grid centre.

    Without a cap (``max_cells`` 0 or >= ``h*w``) every cell is a row, in grid order (dense layout).
    """
    h, w = mask.shape
    if not 0 < max_cells < h * w:
        return jnp.arange(h * w, dtype=jnp.int32), mask.reshape(-1).astype(jnp.float32)
    m = max_cells
    ii, jj = jnp.meshgrid(jnp.arange(h) - (h - 1) / 2, jnp.arange(w) - (w - 1) / 2, indexing="ij")
    near = -(ii**2 + jj**2).reshape(-1) - jnp.arange(h * w) * 1e-6
    priority = jnp.where(mask.reshape(-1), near, -jnp.inf)
    score, cells = jax.lax.top_k(priority, m)
    return cells.astype(jnp.int32), jnp.isfinite(score).astype(jnp.float32)


def _scatter(rows: jax.Array, cells: jax.Array, h: int, w: int) -> jax.Array:
    """``[M, d]`` rows at ``cells`` -> ``[h, w, d]`` grid, zeros elsewhere (dense layout: a reshape)."""
    if rows.shape[0] == h * w:
        return rows.reshape(h, w, -1)
    grid = jnp.zeros((h * w, rows.shape[-1]), rows.dtype).at[cells].add(rows)
    return grid.reshape(h, w, -1)


def _gather(grid: jax.Array, cells: jax.Array) -> jax.Array:
    """``[h, w, d]`` grid -> ``[M, d]`` rows at ``cells`` (dense layout: a reshape)."""
    flat = grid.reshape(-1, grid.shape[-1])
    return flat if cells.shape[0] == flat.shape[0] else flat[cells]


def dense_mask(entry: Entry, h: int, w: int) -> jax.Array:
    """``[h, w]`` float32 mask of the entry's kept cells."""
    return _scatter(entry.valid[:, None], entry.cells, h, w)[..., 0]


def _centred_unit_rows(rows: jax.Array, valid: jax.Array) -> jax.Array:
    """``[M, d]`` rows minus their mean over the valid rows, L2-normalized; invalid rows 0."""
    mean = jnp.sum(rows * valid[:, None], axis=0) / jnp.maximum(jnp.sum(valid), 1.0)
    centred = (rows - mean) * valid[:, None]
    return centred * jax.lax.rsqrt(jnp.sum(centred * centred, axis=-1, keepdims=True) + 1e-6)


def similarity_init(params: Params) -> Params:
    """Overlap parameters for similarity attention: key tied to query, value = -own (no bias).

    The fusion MLP's hidden layer then starts as ``relu(W (f - att))``: small where the partner
    holds a matching cell.
    """
    return {
        **params,
        "key": params["query"],
        "key_bias": params["query_bias"],
        "value": -params["own"],
        "value_bias": jnp.zeros_like(params["value_bias"]),
    }


def prepare(
    params: Params,
    feat: jax.Array,
    mask: jax.Array | None = None,
    max_cells: int = 0,
    temperature: float = 0.0,
) -> Entry:
    """``[h, w, C]`` feature (+ ``[h, w]`` mask; default: nonzero cells) -> :class:`Entry`.

    Cells beyond ``max_cells`` are treated as empty (dropped before any conv), so an entry is
    exactly the scan restricted to its kept cells. ``temperature > 0``: similarity attention
    (see :class:`~c2f_jax.config.OverlapConfig`).
    """
    feat = feat.astype(jnp.float32)
    h, w, c = feat.shape
    if mask is None:
        mask = jnp.any(feat != 0, axis=-1)
    cells, valid = keep_cells(mask, max_cells)
    kept = _scatter(valid[:, None], cells, h, w)
    f = feat * kept
    rows = _gather(f, cells)
    proj = [
        (rows @ params[n] + params[f"{n}_bias"]) * valid[:, None]
        for n in ("query", "key", "value", "own")
    ]
    if temperature > 0:
        scale = temperature * jnp.sqrt(
            float(proj[0].shape[-1])
        )  # masked_attention divides by sqrt(d)
        proj[0] = scale * _centred_unit_rows(proj[0], valid)
        proj[1] = _centred_unit_rows(proj[1], valid)
    base = _conv3x3(f + params["out_bias"] * kept, params["conv1"]) + params["conv1_bias"]
    base = _gather(base, cells) * valid[:, None]
    return Entry(*proj, base, cells, valid)


def _side_logits(
    params: Params, folded: jax.Array, p: Entry, q: Entry, grid: tuple[int, int]
) -> jax.Array:
    """Overlap logits ``[h, w]`` of side ``p`` given partner ``q``."""
    h, w = grid
    hidden = (
        jax.nn.relu(p.own + masked_attention(p.query, q.key, q.value, q.valid > 0))
        * p.valid[:, None]
    )
    y = _gather(_conv3x3(_scatter(hidden, p.cells, h, w), folded), p.cells)
    y = jax.nn.relu(y + p.base) * p.valid[:, None]
    return (_conv3x3(_scatter(y, p.cells, h, w), params["conv2"]) + params["conv2_bias"])[..., 0]


def fold(params: Params) -> jax.Array:
    """``W_2`` folded into the first head conv: ``[3, 3, mlp_hidden, head_hidden]``."""
    return jnp.einsum("hc,ijco->ijho", params["out"], params["conv1"])


def pair_logits(
    params: Params, p: Entry, q: Entry, grid: tuple[int, int], folded: jax.Array | None = None
):
    """Per-cell overlap logits ``([h, w], [h, w])`` of the pair ``(p, q)``; empty cells meaningless."""
    folded = fold(params) if folded is None else folded
    return _side_logits(params, folded, p, q, grid), _side_logits(params, folded, q, p, grid)


def overlap_score(gamma_p: jax.Array, gamma_q: jax.Array, mask_p: jax.Array, mask_q: jax.Array):
    """``tau = (sum gamma_P / N_P + sum gamma_Q / N_Q) / 2`` over occupied cells; maps ``[..., h, w]``."""

    def mean(g, m):
        m = m.reshape(g.shape).astype(g.dtype)
        return jnp.sum(g * m, axis=(-2, -1)) / jnp.maximum(jnp.sum(m, axis=(-2, -1)), 1.0)

    return 0.5 * (mean(gamma_p, mask_p) + mean(gamma_q, mask_q))


def pair_verify(
    params: Params, p: Entry, q: Entry, grid: tuple[int, int], folded: jax.Array | None = None
):
    """``(tau, gamma_p [h, w], gamma_q [h, w])`` of one pair; gammas are 0 at empty cells."""
    logit_p, logit_q = pair_logits(params, p, q, grid, folded)
    mask_p, mask_q = dense_mask(p, *grid), dense_mask(q, *grid)
    gamma_p = jax.nn.sigmoid(logit_p) * mask_p
    gamma_q = jax.nn.sigmoid(logit_q) * mask_q
    return overlap_score(gamma_p, gamma_q, mask_p, mask_q), gamma_p, gamma_q
