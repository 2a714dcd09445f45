"""Jitted train steps and optimizers of the two stages; the state is a plain pytree.

``state = {"step": int32[], "params": {"encoder", "descriptor", "overlap"}, "opt_state", "rng"}``;
only the networks named in ``trainable`` get gradients and optimizer slots.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax

from c2f_jax.model import Network
from c2f_jax.overlap import overlap_score
from c2f_jax.training.losses import (
    in_batch_lazy_triplet,
    lazy_triplet,
    listwise_softmax,
    pair_score_bce,
    turned_lazy_triplet,
    weighted_bce,
)

STAGE_TRAINABLE = {1: ("encoder", "overlap"), 2: ("descriptor",), 3: ("overlap",)}


def stage_trainable(stage: int, train_encoder: bool = False) -> tuple[str, ...]:
    """Networks trained in ``stage``; stage 2 with ``train_encoder`` trains the encoder too."""
    if stage == 2 and train_encoder:
        return ("encoder", "descriptor")
    return STAGE_TRAINABLE[stage]


def make_optimizer(
    lr: float, steps: int, warmup: int, weight_decay: float, clip: float
) -> optax.GradientTransformation:
    """AdamW on a warmup + cosine schedule, after global-norm clipping."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=lr * 0.01,
        peak_value=lr,
        warmup_steps=max(1, warmup),
        decay_steps=max(steps, warmup + 1),
        end_value=lr * 0.01,
    )
    return optax.chain(
        optax.clip_by_global_norm(clip), optax.adamw(schedule, weight_decay=weight_decay)
    )


def _split(params: dict, trainable: tuple[str, ...]) -> tuple[dict, dict]:
    return {k: params[k] for k in trainable}, {
        k: v for k, v in params.items() if k not in trainable
    }


def init_state(
    params: dict, tx: optax.GradientTransformation, trainable: tuple[str, ...], seed: int
) -> dict[str, Any]:
    """A fresh state over a copy of ``params`` (the steps donate their state)."""
    params = jax.tree.map(jnp.copy, params)
    train, _ = _split(params, trainable)
    return {
        "step": jnp.zeros((), jnp.int32),
        "params": params,
        "opt_state": tx.init(train),
        "rng": jax.random.PRNGKey(seed),
    }


def _apply(
    state: dict, grads: dict, tx: optax.GradientTransformation, trainable: tuple[str, ...]
) -> dict:
    train, frozen = _split(state["params"], trainable)
    updates, opt_state = tx.update(grads, state["opt_state"], train)
    train = optax.apply_updates(train, updates)
    return {
        "step": state["step"] + 1,
        "params": {**frozen, **train},
        "opt_state": opt_state,
        "rng": jax.random.fold_in(state["rng"], state["step"]),
    }


def overlap_loss(
    net: Network, params: dict, batch: dict, per_sample: bool = False, pair_weight: float = 0.0
):
    """Weighted BCE of both sides of the pairs in ``batch`` (+ ``pair_weight`` x the pair-level
    BCE of tau, :func:`~c2f_jax.training.losses.pair_score_bce`); returns
    ``(loss, (logits_p, logits_q))``. ``batch`` holds BEV grids ``bev_p``/``bev_q`` or, for the
    head alone, encoder features ``feat_p``/``feat_q``."""
    if "feat_p" in batch:
        feat_p, feat_q = batch["feat_p"], batch["feat_q"]
    else:
        b = batch["bev_p"].shape[0]
        feat = net.apply_encode(params, jnp.concatenate([batch["bev_p"], batch["bev_q"]]))
        feat_p, feat_q = feat[:b], feat[b:]
    lp, lq = net.apply_overlap_logits(params, feat_p, feat_q, batch["mask_p"], batch["mask_q"])
    loss = 0.5 * (
        weighted_bce(lp, batch["gt_p"], batch["mask_p"], per_sample=per_sample)
        + weighted_bce(lq, batch["gt_q"], batch["mask_q"], per_sample=per_sample)
    )
    if pair_weight:
        mp, mq = batch["mask_p"], batch["mask_q"]
        tau = overlap_score(jax.nn.sigmoid(lp), jax.nn.sigmoid(lq), mp, mq)
        loss = loss + pair_weight * pair_score_bce(tau, batch["gt_p"], batch["gt_q"], mp, mq)
    return loss, (lp, lq)


def ranking_loss(net: Network, params: dict, batch: dict, temperature: float) -> jax.Array:
    """Listwise loss of the candidates' taus, each the best over the query's turned views.

    ``batch``: ``query_views [B, T, h, w, C]``, ``cand_feats [B, K, h, w, C]``, ``positive
    [B, K]`` (see :class:`~c2f_jax.training.ranking.RankingData`)."""
    tau = jax.vmap(lambda v, c: net.apply_verify_turned(params, v, c)[0])(
        batch["query_views"], batch["cand_feats"]
    )
    return listwise_softmax(tau, batch["positive"], temperature)


def make_stage1_step(
    net: Network,
    tx: optax.GradientTransformation,
    per_sample: bool = False,
    pair_weight: float = 0.0,
    trainable: tuple[str, ...] = STAGE_TRAINABLE[1],
    rank_weight: float = 0.0,
    rank_temperature: float = 0.05,
):
    """The overlap step: stage 1 on BEV pairs, or with ``trainable=("overlap",)`` the head alone
    on feature pairs (stage 3). With ``rank_weight``, ``batch["rank"]`` adds that much of
    :func:`ranking_loss`."""

    @functools.partial(jax.jit, donate_argnums=0)
    def step(state: dict, batch: dict):
        def loss_fn(train):
            _, frozen = _split(state["params"], trainable)
            params = {**frozen, **train}
            pairs = {k: v for k, v in batch.items() if k != "rank"}
            loss, aux = overlap_loss(net, params, pairs, per_sample, pair_weight)
            if rank_weight:
                loss = loss + rank_weight * ranking_loss(
                    net, params, batch["rank"], rank_temperature
                )
            return loss, aux

        train, _ = _split(state["params"], trainable)
        (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(train)
        return _apply(state, grads, tx, trainable), {
            "loss": loss,
            "grad_norm": optax.tree.norm(grads),
        }

    return step


def triplet_loss(net: Network, params: dict, feats: jax.Array, num_pos: int, **kwargs) -> jax.Array:
    """Lazy triplet on cached views ``[B, 1 + P + N, T, h, w, C]`` (query, positives, negatives)."""
    b, m = feats.shape[:2]
    desc = net.apply_describe(params, feats.reshape(b * m, *feats.shape[2:]).astype(jnp.float32))
    desc = desc.reshape(b, m, -1)
    return lazy_triplet(desc[:, 0], desc[:, 1 : 1 + num_pos], desc[:, 1 + num_pos :], **kwargs)


def turned_triplet_loss(
    net: Network, params: dict, batch: dict, num_pos: int, turn_penalty: float, **kwargs
) -> jax.Array:
    """:func:`~c2f_jax.training.losses.turned_lazy_triplet` on cached features: ``"query"``
    ``[B, S, h, w, C]`` (the query turned ``S`` ways) and ``"others"`` ``[B, P + N, 1, h, w, C]``."""
    query, others = batch["query"], batch["others"]
    b, s = query.shape[:2]
    m = others.shape[1]
    views = net.apply_describe(
        params, query.reshape(b * s, 1, *query.shape[2:]).astype(jnp.float32)
    )
    desc = net.apply_describe(params, others.reshape(b * m, *others.shape[2:]).astype(jnp.float32))
    views, desc = views.reshape(b, s, -1), desc.reshape(b, m, -1)
    return turned_lazy_triplet(views, desc[:, :num_pos], desc[:, num_pos:], turn_penalty, **kwargs)


def end_to_end_triplet_loss(
    net: Network, params: dict, bev: jax.Array, num_pos: int, negative_grad: bool, **kwargs
) -> jax.Array:
    """Lazy triplet on BEV grids ``[B, 1 + P + N, X, Y, Z]`` through encoder and descriptor.

    Unless ``negative_grad``, negatives are encoded without a gradient into the encoder (the
    descriptor still gets one): the query is still pushed away from them, at a fraction of the cost.
    """
    b, m = bev.shape[:2]

    def embed(p, grids):
        flat = grids.reshape(-1, *grids.shape[2:])
        return net.apply_describe_bev(p, flat).reshape(b, grids.shape[1], -1)

    anchors = embed(params, bev[:, : 1 + num_pos])
    neg_params = (
        params if negative_grad else {**params, "encoder": jax.lax.stop_gradient(params["encoder"])}
    )
    negatives = embed(neg_params, bev[:, 1 + num_pos :])
    return lazy_triplet(anchors[:, 0], anchors[:, 1:], negatives, **kwargs)


def in_batch_triplet_loss(
    net: Network, params: dict, batch: dict, num_neg: int, from_bev: bool, **kwargs
) -> jax.Array:
    """Lazy triplet with in-batch negatives: ``batch["grids"]`` ``[B, 1 + P, ...]`` BEV grids
    (``from_bev``) or cached features, ``batch["negative"]`` ``[B, B]`` (see ``PlaceSampler``)."""
    grids = batch["grids"]
    b, m = grids.shape[:2]
    flat = grids.reshape(b * m, *grids.shape[2:])
    feat = net.apply_encode_turns(params, flat) if from_bev else flat.astype(jnp.float32)
    desc = net.apply_describe(params, feat).reshape(b, m, -1)
    return in_batch_lazy_triplet(desc, batch["negative"], num_neg, **kwargs)


def make_stage2_step(
    net: Network,
    tx: optax.GradientTransformation,
    num_pos: int,
    margin: float = 0.3,
    reduce_negatives: str = "max",
    positive: str = "hardest",
    train_encoder: bool = False,
    negative_grad: bool = False,
    in_batch_negatives: int = 0,
    turn_penalty: float | None = None,
):
    """The stage-2 step: on cached features ``[B, 1+P+N, h, w, C]``, or with ``train_encoder``
    on BEV grids ``[B, 1+P+N, X, Y, Z]`` (encoder + descriptor trained). With
    ``in_batch_negatives = N > 0`` the batch is ``{"grids": [B, 1+P, ...], "negative": [B, B]}``
    and each query's N hardest in-batch negatives are used. With a ``turn_penalty`` the batch
    is that of :func:`turned_triplet_loss` (the query's turned views)."""
    trainable = stage_trainable(2, train_encoder)

    @functools.partial(jax.jit, donate_argnums=0)
    def step(state: dict, batch):
        def loss_fn(train):
            _, frozen = _split(state["params"], trainable)
            params = {**frozen, **train}
            kwargs = dict(margin=margin, reduce_negatives=reduce_negatives, positive=positive)
            if in_batch_negatives:
                return in_batch_triplet_loss(
                    net, params, batch, in_batch_negatives, train_encoder, **kwargs
                )
            if train_encoder:
                return end_to_end_triplet_loss(net, params, batch, num_pos, negative_grad, **kwargs)
            if turn_penalty is not None:
                return turned_triplet_loss(net, params, batch, num_pos, turn_penalty, **kwargs)
            return triplet_loss(net, params, batch, num_pos, **kwargs)

        train, _ = _split(state["params"], trainable)
        loss, grads = jax.value_and_grad(loss_fn)(train)
        return _apply(state, grads, tx, trainable), {
            "loss": loss,
            "grad_norm": optax.tree.norm(grads),
        }

    return step
