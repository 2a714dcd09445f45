"""Validation during training: overlap-map IoU (stage 1) and descriptor Recall@1 (stage 2)."""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from c2f_jax import metrics
from c2f_jax.model import Network
from c2f_jax.training.cache import ScanSet, augment_bev
from c2f_jax.training.data import PairSampler
from c2f_jax.training.supervision import map_iou
from c2f_jax.voxelize import shift_grid


def overlap_validation(
    net: Network, params: dict, sampler: PairSampler, pairs: list[tuple[int, int]], chunk: int = 8
) -> dict[str, float]:
    """IoU of predicted (logit > 0) vs ground-truth maps on occupied cells, over overlapping pairs.

    Also: ``far_fp``, the share of occupied cells predicted positive in pairs without overlap, and
    ``tau_near`` / ``tau_far``, the mean overlap score of each kind of pair.
    """
    ious, far_fp, tau_near, tau_far = [], [], [], []
    for start in range(0, len(pairs), chunk):
        items = [sampler.pair(i, j, None) for i, j in pairs[start : start + chunk]]
        batch = {k: np.stack([it[k] for it in items]) for k in items[0]}
        b = len(items)
        feat = net.encode(params, np.concatenate([batch["bev_p"], batch["bev_q"]]))
        lp, lq = net.overlap_logits(params, feat[:b], feat[b:], batch["mask_p"], batch["mask_q"])
        lp, lq = np.asarray(lp), np.asarray(lq)
        for n in range(b):
            for logits, side in ((lp[n], "p"), (lq[n], "q")):
                mask, gt = batch[f"mask_{side}"][n], batch[f"gt_{side}"][n]
                if not mask.any():
                    continue
                tau = float(np.mean(1.0 / (1.0 + np.exp(-logits[mask]))))
                if gt.any():
                    ious.append(map_iou(logits > 0, gt, mask))
                    tau_near.append(tau)
                else:
                    far_fp.append(float(np.mean(logits[mask] > 0)))
                    tau_far.append(tau)
    mean = lambda xs: float(np.mean(xs)) if xs else float("nan")  # noqa: E731
    return {
        "iou": mean(ious),
        "far_fp": mean(far_fp),
        "tau_near": mean(tau_near),
        "tau_far": mean(tau_far),
    }


def padded_map(fn, items: np.ndarray, chunk: int) -> np.ndarray:
    """``fn`` over fixed-size chunks of ``items`` (the last one zero-padded: one compilation)."""
    out = []
    for s in range(0, len(items), chunk):
        part = np.asarray(items[s : s + chunk])
        n = len(part)
        if n < chunk:
            part = np.concatenate([part, np.zeros((chunk - n, *part.shape[1:]), part.dtype)])
        out.append(np.asarray(fn(part))[:n])
    return np.concatenate(out)


def encode_set(
    net: Network,
    params,
    scans: ScanSet,
    batch: int = 32,
    turn: int = 0,
    shift: int = 0,
    yaw: float = 0.0,
):
    """Features ``[N, h, w, C]``, masks ``[N, h, w]`` of a :class:`ScanSet`, each scan seen from
    its sensor moved ``shift`` whole cells along x (:func:`~c2f_jax.voxelize.shift_grid`), then
    turned by ``turn`` quarter turns (as :meth:`~c2f_jax.model.Network.apply_encode_turns` does),
    then by ``yaw`` degrees (:func:`turned_grids`). A progress bar when there is more than
    one batch."""
    feats, masks = [], []
    view = ", ".join(
        f"{name} {value}"
        for name, value in (("turn", turn), ("shift", shift), ("yaw", yaw))
        if value
    )
    for start in tqdm(
        range(0, len(scans), batch),
        desc=f"encoding {len(scans)} scans" + (f" ({view})" if view else ""),
        unit="batch",
        leave=False,
        disable=len(scans) <= batch,
    ):
        bev = scans.bev(np.arange(start, min(start + batch, len(scans))))
        bev = np.rot90(shift_grid(bev, shift) if shift else bev, turn, (1, 2))
        if yaw:
            bev = turned_grids(bev, net.config.voxel, yaw, seed=start)
        feats.append(padded_map(lambda b: net.encode(params, b), bev, batch))
        masks.append(padded_map(net.feature_mask, bev, batch))
    return np.concatenate(feats), np.concatenate(masks)


def turned_grids(bev: np.ndarray, voxel, degrees: float, seed: int = 0) -> np.ndarray:
    """Occupancy ``[B, X, Y, Z]`` as the sensor turned ``degrees`` counter-clockwise sees it (the
    pipeline's ``oblique`` views, ``voxelize_shifted`` with that yaw), for grids whose points are
    gone: each occupied voxel re-sampled by :func:`~c2f_jax.training.cache.augment_bev`."""
    rng = np.random.default_rng(seed)
    return np.stack([augment_bev(b, voxel, rng, -np.radians(degrees)) for b in bev])


def descriptors(net: Network, params: dict, feats: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Descriptors ``[N, D]`` of cached views ``[N, T, h, w, C]`` (any float dtype)."""
    return padded_map(lambda f: net.describe(params, f.astype(np.float32)), feats, chunk)


def view_descriptors(net: Network, params: dict, feats: np.ndarray, chunk: int = 16) -> np.ndarray:
    """Descriptors ``[N, S, D]`` of each of the ``S`` turned views ``[N, S, h, w, C]`` of a scan
    (a descriptor config that describes one view at a time)."""

    def describe(f):
        flat = f.reshape(-1, 1, *f.shape[2:]).astype(np.float32)
        return np.asarray(net.describe(params, flat)).reshape(*f.shape[:2], -1)

    return padded_map(describe, feats, chunk)


def bev_descriptors(net: Network, params: dict, scans: ScanSet, chunk: int = 32) -> np.ndarray:
    """Descriptors ``[N, D]`` of every scan of ``scans``, through encoder and descriptor."""
    out = []
    for start in range(0, len(scans), chunk):
        bev = scans.bev(np.arange(start, min(start + chunk, len(scans))))
        out.append(padded_map(lambda b: net.describe_bev(params, b), bev, chunk))
    return np.concatenate(out)


def window_scans(frames: np.ndarray, exclude_frames: int) -> int:
    """The exclusion window in scans of one sequence kept every n-th frame (``frames [N]``)."""
    stride = max(1, int(np.median(np.diff(frames)))) if len(frames) > 1 else 1
    return max(1, exclude_frames // stride)


def sequence_revisits(
    scans: ScanSet, exclude_frames: int = metrics.EXCLUDE, radius: float = metrics.RADIUS
):
    """Per sequence of ``scans``: ``(idx [n], exclude, queries)``, its scans' indices, the
    exclusion window in scans (:func:`window_scans`) and the positions in ``idx`` of the
    queries with a revisit (:func:`~c2f_jax.metrics.revisits`)."""
    for s in np.unique(scans.seq):
        idx = np.flatnonzero(scans.seq == s)
        exclude = window_scans(scans.frames[idx], exclude_frames)
        has = metrics.revisits(scans.positions[idx], exclude=exclude, radius=radius)
        yield idx, exclude, np.flatnonzero(has)


def nearest_view_distance(views: np.ndarray, database: np.ndarray, turn_penalty=0.0) -> np.ndarray:
    """``[M]`` Euclidean distance of each row of ``database`` ``[M, D]`` to the nearest of a
    query's ``views`` ``[S, D]`` (view 0: as it is), ``turn_penalty`` added for views 1..S-1
    (a scalar) or for view ``s`` ``turn_penalty[s]`` (``[S]``): the numpy form of
    :func:`~c2f_jax.retrieval.turned_distance`."""
    dist = np.linalg.norm(database[None] - views[:, None], axis=-1)
    penalty = np.asarray(turn_penalty, np.float64)
    if penalty.ndim == 0:
        penalty = np.where(np.arange(len(views)) > 0, penalty, 0.0)
    return (dist + penalty[:, None]).min(axis=0)


def recall_at_1(
    desc: np.ndarray,
    scans: ScanSet,
    exclude_frames: int = 50,
    radius: float = 10.0,
    turn_penalty: float = 0.0,
) -> float:
    """Descriptor-only Recall@1 with the evaluation protocol, per sequence of ``scans``, pooled.

    A query is counted when a scan more than ``exclude_frames`` source frames earlier lies within
    ``radius`` m; it is correct when its nearest earlier descriptor (outside the window) does.
    ``desc`` ``[N, D]``, or ``[N, S, D]``: each scan turned ``S`` ways, the query's distance the
    smallest over its views (``turn_penalty`` added for a turned one), to view 0 of the others
    (``RecognizerConfig.select_turns``).
    """
    views = desc if desc.ndim == 3 else desc[:, None]
    hits, counted = 0, 0
    for idx, exclude, queries in sequence_revisits(scans, exclude_frames, radius):
        if len(queries) == 0:
            continue
        d = views[idx]
        best = np.array(
            [
                np.argmin(nearest_view_distance(d[q], d[: q - exclude, 0], turn_penalty))
                for q in queries
            ],
            np.int64,
        )
        correct = metrics.match_correct(scans.positions[idx], queries, best[:, None], radius=radius)
        hits += int(correct.sum())
        counted += len(queries)
    return float(hits / counted) if counted else float("nan")
