"""Stage 3: re-fit the overlap head alone on the final (frozen) encoder's features.

    python train.py --config=configs/small.py --workdir=W --config.stages=3 --config.init_from=small

Needed whenever stage 2 trained the encoder (``stage2.train_encoder``): the stage-1 head no
longer matches the features. The head is re-initialised (``stage3.reinit``) and trained on
pairs of the training split (weighted per-cell BCE on both maps + the pair-level BCE on tau);
encoder features are computed once, so a step costs only the head (~0.1-0.2 s for 16 pairs on
2 CPU cores). Validation: the AUC of tau between pairs < 10 m apart and pairs > 80 m apart.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from c2f_jax.model import Network
from c2f_jax.overlap import overlap_score
from c2f_jax.training import checkpointing as ckpt_lib
from c2f_jax.training import steps
from c2f_jax.training.cache import ScanSet
from c2f_jax.training.data import step_rng
from c2f_jax.training.evaluate import padded_map
from c2f_jax.training.metrics_log import MetricsLog
from c2f_jax.training.supervision import overlap_ground_truth, planar_relative_pose


def encode_set(net: Network, params, scans: ScanSet, batch: int = 32):
    """Features ``[N, h, w, C]``, masks ``[N, h, w]`` of a :class:`ScanSet`."""
    feats, masks = [], []
    for start in range(0, len(scans), batch):
        bev = scans.bev(np.arange(start, min(start + batch, len(scans))))
        feats.append(padded_map(lambda b: net.encode(params, b), bev, batch))
        masks.append(padded_map(net.feature_mask, bev, batch))
    return np.concatenate(feats), np.concatenate(masks)


def sample_pairs(scans: ScanSet, masks, voxel, rng: np.random.Generator, n: int):
    """``n`` pairs ``(i, j, gt_i, gt_j, distance)``: 40 % within 10 m (other scans), 30 % within
    60 m, 30 % farther than 80 m or from another sequence (distance inf)."""
    out = []
    while len(out) < n:
        i = int(rng.integers(len(scans)))
        same = scans.seq == scans.seq[i]
        d = np.where(same, np.linalg.norm(scans.positions - scans.positions[i], axis=1), np.inf)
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
            gp, gq = overlap_ground_truth(masks[i], masks[j], rel, voxel)
        else:
            gp, gq = np.zeros_like(masks[i]), np.zeros_like(masks[j])
        out.append((i, j, gp, gq, d[j]))
    i, j, gp, gq, d = zip(*out)
    return np.array(i), np.array(j), np.stack(gp), np.stack(gq), np.array(d)


class FeaturePairs:
    """Stage-3 batches on precomputed features: a pure function of ``(seed, step)``."""

    def __init__(self, net: Network, params, scans: ScanSet):
        self.scans, self.voxel = scans, net.config.voxel
        self.feats, self.masks = encode_set(net, params, scans)

    def make(self, i, j, gp, gq) -> dict[str, np.ndarray]:
        f, m = self.feats, self.masks
        return dict(feat_p=f[i], feat_q=f[j], mask_p=m[i], mask_q=m[j], gt_p=gp, gt_q=gq)

    def batch(self, seed: int, step: int, size: int) -> dict[str, np.ndarray]:
        rng = step_rng(seed, 5, step)
        i, j, gp, gq, _ = sample_pairs(self.scans, self.masks, self.voxel, rng, size)
        return self.make(i, j, gp, gq)


def tau_separation(net: Network, params, pairs: FeaturePairs, fixed, chunk: int = 32) -> dict:
    """Mean tau of near (< 10 m) and far (> 80 m) pairs and the AUC between them."""
    i, j, gp, gq, d = fixed
    tau = []
    for s in range(0, len(i), chunk):
        b = pairs.make(i[s : s + chunk], j[s : s + chunk], gp[s : s + chunk], gq[s : s + chunk])
        lp, lq = net.overlap_logits(params, b["feat_p"], b["feat_q"], b["mask_p"], b["mask_q"])
        prob_p, prob_q = jax.nn.sigmoid(lp), jax.nn.sigmoid(lq)
        tau.append(np.asarray(overlap_score(prob_p, prob_q, b["mask_p"], b["mask_q"])))
    tau = np.concatenate(tau)
    near, far = tau[d < 10], tau[d > 80]
    if not (len(near) and len(far)):
        raise ValueError(
            f"stage 3 validation needs near and far pairs, got {len(near)} and {len(far)}"
        )
    return {
        "auc": float(np.mean(near[:, None] > far[None, :])),
        "tau_near": float(near.mean()),
        "tau_far": float(far.mean()),
    }


def run_stage3(
    config, model, net, params, train: ScanSet, val: ScanSet, workdir: Path, log: MetricsLog
) -> tuple[dict, dict]:
    """Train the overlap head on frozen features; returns ``(best params, summary)``."""
    from c2f_jax.training import loop

    c = config.stage3
    if c.reinit:
        params = {**params, "overlap": net.init(jax.random.PRNGKey(config.seed + 3))["overlap"]}
    tx = steps.make_optimizer(c.lr, c.steps, c.warmup, c.weight_decay, c.clip)
    fresh = steps.init_state(params, tx, steps.STAGE_TRAINABLE[3], config.seed + 3)
    tic = time.time()
    data, val_data = FeaturePairs(net, params, train), FeaturePairs(net, params, val)
    rng = step_rng(config.seed, 105, 0)
    fixed = sample_pairs(val, val_data.masks, model.voxel, rng, c.val_pairs)
    with ckpt_lib.Checkpointer(workdir / "stage3", max_to_keep=c.keep) as ckpt:
        abstract = loop._abstract(fresh)
        state = loop._restore_or_init(ckpt, fresh)
        state = loop._fit(
            3,
            c,
            state,
            steps.make_stage1_step(net, tx, False, c.pair_weight, steps.STAGE_TRAINABLE[3]),
            lambda s: data.batch(config.seed, s, c.batch_size),
            lambda st: tau_separation(net, st["params"], val_data, fixed),
            "auc",
            ckpt,
            log,
            workdir,
            c.batch_size,
        )
        best, summary = loop._stage_result(ckpt, abstract, 3, "auc", tic)
    loop._export(config, model, best, summary)
    return best, summary
