"""Training losses: weighted per-cell BCE for the overlap head, lazy triplet for descriptors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def weighted_bce(
    logits: jax.Array,
    labels: jax.Array,
    mask: jax.Array,
    floor: float = 0.1,
    per_sample: bool = False,
) -> jax.Array:
    """Class-balanced binary cross-entropy over the masked cells of ``[B, h, w]`` maps.

    With ``p`` the positive fraction of the valid cells (of the whole batch, or of each map when
    ``per_sample``), positives weigh ``max(1 - p, floor)`` and negatives ``max(p, floor)``.
    Returns the weighted mean over all valid cells (scalar).
    """
    mask = mask.astype(jnp.float32)
    labels = labels.astype(jnp.float32)
    axes = tuple(range(1 if per_sample else 0, logits.ndim))
    valid = jnp.maximum(jnp.sum(mask, axis=axes, keepdims=True), 1.0)
    p = jnp.sum(labels * mask, axis=axes, keepdims=True) / valid
    weight = jnp.where(labels > 0.5, jnp.maximum(1.0 - p, floor), jnp.maximum(p, floor))
    bce = optax.sigmoid_binary_cross_entropy(logits.astype(jnp.float32), labels)
    return jnp.sum(weight * bce * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def squared_distance(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared Euclidean distance of ``a`` ``[B, D]`` to each of ``b`` ``[B, K, D]`` -> ``[B, K]``."""
    return jnp.sum((a[:, None, :] - b) ** 2, axis=-1)


def _triplet_hinge(
    d_pos: jax.Array,
    d_neg: jax.Array,
    margin: float,
    reduce_negatives: str,
    positive: str,
    valid: jax.Array | None = None,
) -> jax.Array:
    """Mean over queries of ``[margin + d_pos - d_neg]_+`` from distances ``[B, P]``, ``[B, N]``
    (``valid`` ``[B, N]``: negatives that count)."""
    if positive == "hardest":
        d_pos = jnp.max(d_pos, axis=1)
    elif positive == "best":
        d_pos = jnp.min(d_pos, axis=1)
    else:
        raise ValueError(f"positive must be 'hardest' or 'best', got {positive!r}")
    hinge = jax.nn.relu(margin + d_pos[:, None] - d_neg)
    if valid is not None:
        hinge = jnp.where(valid, hinge, 0.0)
    if reduce_negatives == "max":
        per_query = jnp.max(hinge, axis=1)
    elif reduce_negatives == "sum":
        per_query = jnp.sum(hinge, axis=1)
    else:
        raise ValueError(f"reduce_negatives must be 'max' or 'sum', got {reduce_negatives!r}")
    return jnp.mean(per_query)


def lazy_triplet(
    query: jax.Array,
    positives: jax.Array,
    negatives: jax.Array,
    margin: float = 0.3,
    reduce_negatives: str = "max",
    positive: str = "hardest",
) -> jax.Array:
    """Lazy triplet loss (mean over the batch).

    ``query`` ``[B, D]``, ``positives`` ``[B, P, D]``, ``negatives`` ``[B, N, D]``. The positive
    term is the largest (``hardest``) or smallest (``best``) query-positive squared distance;
    hinge ``[margin + d_pos - d_neg]_+`` is reduced over negatives by ``max`` (lazy) or ``sum``.
    """
    return _triplet_hinge(
        squared_distance(query, positives),
        squared_distance(query, negatives),
        margin,
        reduce_negatives,
        positive,
    )


def turned_squared_distance(
    query_views: jax.Array, others: jax.Array, turn_penalty: float
) -> jax.Array:
    """Query views ``[B, S, D]`` (view 0: as it is) to ``others`` ``[B, K, D]`` -> ``[B, K]``:
    the square of the retrieval distance of ``select_turns``, the smallest over the views of
    the Euclidean distance plus ``turn_penalty`` for a turned view."""
    sq = jnp.sum((query_views[:, :, None, :] - others[:, None]) ** 2, axis=-1)
    penalty = jnp.where(jnp.arange(query_views.shape[1]) > 0, turn_penalty, 0.0)
    dist = jnp.sqrt(sq + 1e-12) + penalty[None, :, None]
    return jnp.min(dist, axis=1) ** 2


def turned_lazy_triplet(
    query_views: jax.Array,
    positives: jax.Array,
    negatives: jax.Array,
    turn_penalty: float,
    margin: float = 0.3,
    reduce_negatives: str = "max",
    positive: str = "hardest",
) -> jax.Array:
    """:func:`lazy_triplet` with the query's turned views ``[B, S, D]``
    (:func:`turned_squared_distance`): a place seen at a crossing may be matched by a turned
    view, while a negative must be far from every view."""
    return _triplet_hinge(
        turned_squared_distance(query_views, positives, turn_penalty),
        turned_squared_distance(query_views, negatives, turn_penalty),
        margin,
        reduce_negatives,
        positive,
    )


def in_batch_lazy_triplet(
    desc: jax.Array,
    negative: jax.Array,
    num_neg: int = 10,
    margin: float = 0.3,
    reduce_negatives: str = "max",
    positive: str = "hardest",
) -> jax.Array:
    """Lazy triplet over a batch of places ``desc`` ``[B, 1 + P, D]`` (query, positives).

    The negatives of query ``b`` are the ``num_neg`` nearest scans of the places ``b'`` with
    ``negative[b, b']`` ``[B, B]``; fewer valid ones leave the rest out of the hinge.
    """
    b, m, _ = desc.shape
    d = squared_distance(desc[:, 0], desc.reshape(1, b * m, -1))
    valid = jnp.repeat(negative, m, axis=1)
    order = jnp.argsort(jnp.where(valid, d, jnp.inf), axis=1)[:, :num_neg]
    return _triplet_hinge(
        squared_distance(desc[:, 0], desc[:, 1:]),
        jnp.take_along_axis(d, order, axis=1),
        margin,
        reduce_negatives,
        positive,
        jnp.take_along_axis(valid, order, axis=1),
    )


def pair_score_bce(
    tau: jax.Array, gt_p: jax.Array, gt_q: jax.Array, mask_p: jax.Array, mask_q: jax.Array
) -> jax.Array:
    """BCE of predicted scores ``tau`` ``[B]`` against the true overlap share of each pair.

    The target is the paper's score computed on the ground-truth maps ``[B, h, w]``; this pair
    term pushes whole pairs apart, where the per-cell loss alone allows a partner-blind prior.
    """
    from c2f_jax.overlap import overlap_score

    target = overlap_score(gt_p.astype(jnp.float32), gt_q.astype(jnp.float32), mask_p, mask_q)
    tau = jnp.clip(tau, 1e-6, 1.0 - 1e-6)
    return -jnp.mean(target * jnp.log(tau) + (1.0 - target) * jnp.log(1.0 - tau))


def listwise_softmax(
    scores: jax.Array, positive: jax.Array, temperature: float = 0.05
) -> jax.Array:
    """Cross-entropy of a softmax over each list's ``scores`` ``[B, K]`` towards its positives.

    ``-log(sum_pos exp(s / T) / sum_all exp(s / T))``, averaged over the lists; a list must hold
    at least one positive (``positive [B, K]`` bool). Zero when the positives take all the mass.
    """
    logits = scores.astype(jnp.float32) / temperature
    on_positive = jnp.where(positive, logits, -jnp.inf)
    return jnp.mean(jax.nn.logsumexp(logits, axis=-1) - jax.nn.logsumexp(on_positive, axis=-1))
