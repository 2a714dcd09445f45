"""Stage 3: re-fit the overlap head alone on the final (frozen) encoder's features.

    python train.py --config=configs/small.py --workdir=W --config.stages=3 --config.init_from=small

Needed whenever stage 2 trained the encoder (``stage2.train_encoder``): the stage-1 head no
longer matches the features. The head is re-initialised (``stage3.reinit``) and trained on
pairs of the training split (weighted per-cell BCE on both maps + the pair-level BCE on tau);
encoder features are computed once, so a step costs only the head (~0.1-0.2 s for 16 pairs on
2 CPU cores). Validation: the AUC of tau between pairs < 10 m apart and pairs > 80 m apart.

``stage3.hard_fraction`` of the pairs pair a scan with one of the ``stage3.hard_pool`` scans of
other places whose descriptors are nearest to its own: the candidates coarse-to-fine must
reject. Half of them show the scan turned by a quarter turn, as ``verify_turns`` does. Re-fit
from the shipped head (``--config.stage3.reinit=False``), these lift coarse-to-fine Recall@1 on
the validation set (see c2f_jax/pretrained/small/TRAINING.md). ``stage3.rank_weight`` adds a
listwise loss on the head's choice among each revisit query's candidates and selects by that
choice on validation queries (c2f_jax/training/ranking.py).
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from c2f_jax.model import Network
from c2f_jax.overlap import overlap_score
from c2f_jax.training import checkpointing as ckpt_lib
from c2f_jax.training import fitting, steps
from c2f_jax.training.cache import ScanSet
from c2f_jax.training.data import step_rng
from c2f_jax.training.evaluate import bev_descriptors, descriptors, encode_set
from c2f_jax.training.metrics_log import MetricsLog
from c2f_jax.training.ranking import RankingData, choice_recall, listed_views, shift_cells
from c2f_jax.training.supervision import overlap_ground_truth, planar_relative_pose, yaw_matrix


def sample_pairs(
    scans: ScanSet,
    masks,
    voxel,
    rng: np.random.Generator,
    n: int,
    hard: list[np.ndarray] | None = None,
    hard_fraction: float = 0.0,
    views: tuple[np.ndarray, np.ndarray] | None = None,
    align_deg: float = 0.0,
):
    """``n`` pairs ``(i, j, gt_i, gt_j, distance, turned)``: 40 % within 10 m (other scans), 30 %
    within 60 m, 30 % farther than 80 m or from another sequence (distance inf).

    With ``hard`` (per scan, the scans the descriptor confuses it with; :func:`hard_partners`),
    a ``hard_fraction`` of the pairs are such confusions instead; with ``views`` (``turns [N]``
    and the masks ``[N, h, w]`` of each scan turned that many quarter turns), half of those show
    scan i turned (``turned``), as the pipeline's ``verify_turns`` shows every candidate the
    turned query. Ground truth then comes from the turned mask and pose.

    ``align_deg > 0`` (``stage3.align_deg``) makes the head alignment-sensitive: a pair whose
    shown view of scan i is turned more than that from scan j's heading is a negative (all-zero
    maps), however much it overlaps; a near pair (< 10 m) of which one view of scan i (as it is
    or turned) is aligned is shown through that view two times in three, through the other (a
    negative) otherwise (needs ``views``)."""
    out = []
    while len(out) < n:
        i = int(rng.integers(len(scans)))
        same = scans.seq == scans.seq[i]
        d = np.where(same, np.linalg.norm(scans.positions - scans.positions[i], axis=1), np.inf)
        turned = False
        if hard is not None and len(hard[i]) and rng.random() < hard_fraction:
            cand, turned = hard[i], views is not None and bool(rng.random() < 0.5)
        else:
            r = rng.random()
            if r < 0.4:
                cand = np.flatnonzero((d < 10) & (np.arange(len(d)) != i))
            elif r < 0.7:
                cand = np.flatnonzero(d < 60)
            else:
                cand = np.flatnonzero(d > 80)
        if len(cand) == 0:
            continue
        j = int(rng.choice(cand))
        if np.isfinite(d[j]):
            rel = planar_relative_pose(scans.poses[i], scans.poses[j])
            # the grid turned by k quarter turns is the frame turned by k * 90 deg
            turn = None if views is None else yaw_matrix(-views[0][i] * np.pi / 2)
            if align_deg and turn is not None and not turned and d[j] < 10:
                as_is = misalignment(rel) <= align_deg
                if as_is != (misalignment(rel @ turn) <= align_deg):
                    turned = as_is == bool(rng.random() < 1 / 3)
            if turned:
                rel = rel @ turn
            mask_i = views[1][i] if turned else masks[i]
            gp, gq = overlap_ground_truth(mask_i, masks[j], rel, voxel)
            if align_deg and misalignment(rel) > align_deg:
                gp, gq = np.zeros_like(gp), np.zeros_like(gq)
        else:
            mask_i = views[1][i] if turned else masks[i]
            gp, gq = np.zeros_like(mask_i), np.zeros_like(masks[j])
        out.append((i, j, gp, gq, d[j], turned))
    i, j, gp, gq, d, t = zip(*out)
    return np.array(i), np.array(j), np.stack(gp), np.stack(gq), np.array(d), np.array(t)


def misalignment(rel: np.ndarray) -> float:
    """Degrees ``[0, 180]`` by which the SE(2) ``rel`` ``[3, 3]`` turns."""
    return float(abs(np.degrees(np.arctan2(rel[1, 0], rel[0, 0]))))


def hard_partners(
    descriptors: np.ndarray, scans: ScanSet, pool: int, min_distance: float = 80.0
) -> list[np.ndarray]:
    """Per scan, its ``pool`` nearest descriptors ``[N, D]`` among scans farther than
    ``min_distance`` m or of another sequence: the wrong candidates the head must reject."""
    out = []
    for i in range(len(scans)):
        d = np.linalg.norm(scans.positions - scans.positions[i], axis=1)
        neg = np.flatnonzero((d > min_distance) | (scans.seq != scans.seq[i]))
        dist = np.sum((descriptors[neg] - descriptors[i]) ** 2, axis=1)
        out.append(neg[np.argsort(dist)[:pool]])
    return out


class FeaturePairs:
    """Stage-3 batches on precomputed features: a pure function of ``(seed, step)``.

    With ``hard_fraction > 0`` it also holds each scan's hard partners (descriptor neighbours
    that are not the same place, :func:`hard_partners`), and with it or ``align_deg > 0``
    (:func:`sample_pairs`) one turned view per scan: ``turns``
    ``[N]`` quarter turns drawn from ``seed``, ``turned_feats`` and ``turned_masks`` of the scan
    encoded turned that way."""

    def __init__(
        self,
        net: Network,
        params,
        scans: ScanSet,
        hard_fraction: float = 0.0,
        hard_pool: int = 25,
        seed: int = 0,
        align_deg: float = 0.0,
    ):
        self.scans, self.voxel = scans, net.config.voxel
        self.feats, self.masks = encode_set(net, params, scans)
        self.hard_fraction, self.hard, self._desc = hard_fraction, None, None
        self.align_deg, self.turns = align_deg, None
        if hard_fraction > 0:
            self.hard = hard_partners(self.descriptors(net, params), scans, hard_pool)
        if hard_fraction > 0 or align_deg > 0:
            self.turns = step_rng(seed, 106, 0).integers(1, 4, len(scans))
            self.turned_feats = np.empty_like(self.feats)
            self.turned_masks = np.empty_like(self.masks)
            for k in (1, 2, 3):
                idx = np.flatnonzero(self.turns == k)
                f, m = encode_set(net, params, scans.subset(idx), turn=k)
                self.turned_feats[idx], self.turned_masks[idx] = f, m

    def descriptors(self, net: Network, params) -> np.ndarray:
        """``[N, D]`` descriptors of the scans as the pipeline makes them (computed once)."""
        if self._desc is None:
            if net.config.descriptor.turns == 1:
                self._desc = descriptors(net, params, self.feats[:, None])
            else:
                self._desc = bev_descriptors(net, params, self.scans)
        return self._desc

    def make(self, i, j, gp, gq, turned=None) -> dict[str, np.ndarray]:
        """A batch of the pairs ``i``, ``j`` ``[B]`` (``turned [B]``: scan i seen turned)."""
        turned = np.zeros(len(i), bool) if turned is None else turned
        f, m = self.feats[i], self.masks[i]
        if turned.any():
            f[turned], m[turned] = self.turned_feats[i[turned]], self.turned_masks[i[turned]]
        return dict(
            feat_p=f, feat_q=self.feats[j], mask_p=m, mask_q=self.masks[j], gt_p=gp, gt_q=gq
        )

    def sample(self, rng: np.random.Generator, n: int):
        """``n`` pairs as :func:`sample_pairs` draws them from these scans."""
        views = None if self.turns is None else (self.turns, self.turned_masks)
        return sample_pairs(
            self.scans,
            self.masks,
            self.voxel,
            rng,
            n,
            self.hard,
            self.hard_fraction,
            views,
            self.align_deg,
        )

    def batch(self, seed: int, step: int, size: int) -> dict[str, np.ndarray]:
        i, j, gp, gq, _, turned = self.sample(step_rng(seed, 5, step), size)
        return self.make(i, j, gp, gq, turned)


def tau_separation(net: Network, params, pairs: FeaturePairs, fixed, chunk: int = 32) -> dict:
    """Mean tau of near (< 10 m) and far (> 80 m) pairs and the AUC between them; with hard
    pairs in ``fixed``, also ``auc_hard`` (near against the hard pairs alone)."""
    i, j, gp, gq, d, turned = fixed
    tau = []
    for s in range(0, len(i), chunk):
        c = slice(s, s + chunk)
        b = pairs.make(i[c], j[c], gp[c], gq[c], turned[c])
        lp, lq = net.overlap_logits(params, b["feat_p"], b["feat_q"], b["mask_p"], b["mask_q"])
        prob_p, prob_q = jax.nn.sigmoid(lp), jax.nn.sigmoid(lq)
        tau.append(np.asarray(overlap_score(prob_p, prob_q, b["mask_p"], b["mask_q"])))
    tau = np.concatenate(tau)
    near = d < 10
    if pairs.align_deg:  # misaligned near pairs are negatives
        near &= gp.reshape(len(gp), -1).any(axis=1)
    near, far = tau[near], tau[d > 80]
    if not (len(near) and len(far)):
        raise ValueError(
            f"stage 3 validation needs near and far pairs, got {len(near)} and {len(far)}"
        )
    out = {
        "auc": float(np.mean(near[:, None] > far[None, :])),
        "tau_near": float(near.mean()),
        "tau_far": float(far.mean()),
    }
    if pairs.hard is not None:
        hard = tau[_hard_mask(pairs, i, j)]
        if len(hard):
            out["auc_hard"] = float(np.mean(near[:, None] > hard[None, :]))
    return out


def _hard_mask(pairs: FeaturePairs, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    return np.array([j[n] in pairs.hard[i[n]] for n in range(len(i))], bool)


def run_stage3(
    config, model, net, params, train: ScanSet, val: ScanSet, workdir: Path, log: MetricsLog
) -> tuple[dict, dict]:
    """Train the overlap head on frozen features; returns ``(best params, summary)``."""
    c = config.stage3
    if c.reinit:
        params = {**params, "overlap": net.init(jax.random.PRNGKey(config.seed + 3))["overlap"]}
    tx = steps.make_optimizer(c.lr, c.steps, c.warmup, c.weight_decay, c.clip)
    fresh = steps.init_state(params, tx, steps.STAGE_TRAINABLE[3], config.seed + 3)
    tic = time.time()
    stride = c.get("scan_stride", 1)
    if stride > 1:
        kept = train.every(stride)
        print(f"stage 3: {len(kept)} of {len(train)} training scans (scan_stride {stride})")
        train = kept
    # configs recorded before these keys existed resume without hard pairs
    hard = dict(
        hard_fraction=c.get("hard_fraction", 0.0),
        hard_pool=c.get("hard_pool", 25),
        align_deg=c.get("align_deg", 0.0),
    )
    data = FeaturePairs(net, params, train, seed=config.seed, **hard)
    val_data = FeaturePairs(net, params, val, seed=config.seed + 1, **hard)
    fixed = val_data.sample(step_rng(config.seed, 105, 0), c.val_pairs)

    def next_batch(s: int) -> dict:
        return data.batch(config.seed, s, c.batch_size)

    def validate(state) -> dict:
        return tau_separation(net, state["params"], val_data, fixed)

    rank_weight, best_key = c.get("rank_weight", 0.0), "auc"
    if rank_weight:
        next_batch, validate = _with_ranking(
            config, net, params, (train, data), (val, val_data), next_batch, validate
        )
        best_key = "choice_r1"
    step = steps.make_stage1_step(
        net,
        tx,
        False,
        c.pair_weight,
        steps.STAGE_TRAINABLE[3],
        rank_weight,
        c.get("rank_temperature", 0.05),
    )
    with ckpt_lib.Checkpointer(workdir / "stage3", max_to_keep=c.keep) as ckpt:
        abstract = fitting.abstract_shapes(fresh)
        state = fitting.restore_or_init(ckpt, fresh)
        state = fitting.fit(
            3, c, state, step, next_batch, validate, best_key, ckpt, log, workdir, c.batch_size
        )
        best, summary = fitting.stage_result(ckpt, abstract, 3, best_key, tic)
    fitting.export_best(config, model, best, summary)
    return best, summary


def _with_ranking(config, net, params, train, val, next_batch, validate):
    """Stage-3 batches and validation with the listwise term (``stage3.rank_weight``): each
    batch gains ``"rank"``, validation ``choice_r1`` (:func:`~c2f_jax.training.ranking.choice_recall`
    on ``stage3.rank_val_queries`` validation queries, the selection metric)."""
    c = config.stage3
    (scans, pairs), (val_scans, val_pairs) = train, val
    rank = _ranking_data(net, params, scans, pairs, c, inject=True)
    val_rank, rows = validation_ranking(config, net, params, val_scans, val_pairs)
    lists = rank.lists
    print(
        f"stage 3 ranking: {len(rank)} training lists ({int(lists.injected.sum())} with the "
        f"nearest scan put in), {len(rows)} of {len(val_rank)} validation queries"
    )

    def ranked_batch(s: int) -> dict:
        return {
            **next_batch(s),
            "rank": rank.batch(config.seed, s, c.rank_queries, c.rank_candidates),
        }

    def ranked_validate(state) -> dict:
        return {**validate(state), "choice_r1": choice_recall(net, state["params"], val_rank, rows)}

    return ranked_batch, ranked_validate


def validation_ranking(config, net, params, val: ScanSet, val_pairs: FeaturePairs):
    """``(RankingData, rows)``: the validation lists of stage 3's listwise term (every revisit
    query, none put in) and the ``stage3.rank_val_queries`` of them its ``choice_r1`` scores."""
    data = _ranking_data(net, params, val, val_pairs, config.stage3, inject=False)
    rows = step_rng(config.seed, 108, 0).permutation(len(data))[: config.stage3.rank_val_queries]
    return data, rows


def _ranking_data(net, params, scans, pairs, c, inject: bool):
    """:class:`RankingData` on candidate lists selected as the pipeline selects them:
    ``stage3.rank_select_turns`` query views (1: the scan as it is), ``stage3.rank_turn_penalty``
    added for a turned one, the views moved by ``stage3.rank_shifts`` metres (whole cells,
    :func:`shift_cells`) and those turned by ``stage3.rank_oblique`` degrees (penalised as
    turned views). Each query's views are encoded once, for both, and kept only for the
    queries that make a list (:func:`~c2f_jax.training.ranking.listed_views`)."""
    shifts = shift_cells(net, c.get("rank_shifts", ()))
    oblique = tuple(float(a) for a in c.get("rank_oblique", ()))
    desc = pairs.descriptors(net, params)
    turns, penalty = c.get("rank_select_turns", 1), c.get("rank_turn_penalty", 0.0)
    if (turns > 1 or shifts or oblique) and net.config.descriptor.turns > 1:
        raise ValueError(
            f"stage3.rank_select_turns={turns}, rank_shifts={tuple(c.rank_shifts)}, "
            f"rank_oblique={oblique} need a descriptor that pools no turns "
            f"(descriptor.turns={net.config.descriptor.turns}); use 1, () and ()"
        )
    lists, views = listed_views(
        net, params, scans, pairs.feats, desc, c.rank_pool, inject, turns, shifts, oblique, penalty
    )
    return RankingData(pairs.feats, lists, views)
