"""Scan Context (Kim & Kim, IROS 2018): a hand-crafted baseline, evaluated with the paper's protocol.

A scan becomes a ``rings x sectors`` polar image of the maximum point height per bin (20 x 60
out to 80 m). Retrieval: the ``candidates`` nearest database scans by ring key (the mean of each
ring, rotation invariant), then the column-shift distance: one minus the mean cosine similarity of
corresponding non-empty sector columns, minimised over all cyclic shifts (rotations).
Pure numpy; evaluation goes through :mod:`c2f_jax.metrics`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from c2f_jax import metrics


@dataclass(frozen=True)
class ScanContextConfig:
    rings: int = 20
    sectors: int = 60
    max_range: float = 80.0
    lidar_height: float = 2.0  # added to z so ground bins are positive and empty bins are 0
    candidates: int = 10
    exclude: int = metrics.EXCLUDE


def scan_context(points: np.ndarray, config: ScanContextConfig = ScanContextConfig()) -> np.ndarray:
    """``[rings, sectors]`` float32 max height (+ ``lidar_height``) of ``points`` ``[N, >=3]``."""
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"scan_context: expected points [N, 3+], got {points.shape}")
    r = np.hypot(points[:, 0], points[:, 1])
    keep = (r < config.max_range) & np.isfinite(points[:, :3]).all(1)
    r, pts = r[keep], points[keep]
    ring = np.minimum((r / config.max_range * config.rings).astype(np.int64), config.rings - 1)
    theta = np.arctan2(pts[:, 1], pts[:, 0]) + np.pi
    sector = np.minimum((theta / (2 * np.pi) * config.sectors).astype(np.int64), config.sectors - 1)
    flat = np.zeros(config.rings * config.sectors)
    np.maximum.at(
        flat, ring * config.sectors + sector, np.maximum(pts[:, 2] + config.lidar_height, 0)
    )
    return flat.reshape(config.rings, config.sectors).astype(np.float32)


def ring_key(desc: np.ndarray) -> np.ndarray:
    """Rotation-invariant key ``[..., rings]``: the mean of each ring of ``desc`` ``[..., R, S]``."""
    return np.asarray(desc).mean(axis=-1)


def shift_distances(query: np.ndarray, cands: np.ndarray) -> np.ndarray:
    """``[K, S]`` Scan Context distance of ``query`` ``[R, S]`` to each of ``cands``
    ``[K, R, S]`` at every cyclic shift ``s`` (query column ``a`` vs candidate ``(a + s) % S``):
    ``1 - mean cosine`` over sector columns non-empty in both; 1.0 where none overlap."""
    q = np.asarray(query, np.float64)
    c = np.asarray(cands, np.float64)
    sectors = q.shape[1]
    qn = np.linalg.norm(q, axis=0)
    cn = np.linalg.norm(c, axis=1)  # [K, S]
    cos = np.einsum("ra,krb->kab", q, c) / np.maximum(qn[None, :, None] * cn[:, None, :], 1e-12)
    both = (qn[None, :, None] > 0) & (cn[:, None, :] > 0)
    shift = (np.arange(sectors)[:, None] + np.arange(sectors)[None, :]) % sectors  # [s, a]
    a = np.arange(sectors)[None, :]
    sims = np.where(both, cos, 0.0)[:, a, shift]  # [K, s, a]
    counts = both[:, a, shift].sum(-1)
    mean = np.where(counts > 0, sims.sum(-1) / np.maximum(counts, 1), 0.0)
    return 1.0 - mean


def column_shift_distance(query: np.ndarray, cands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scan Context distance of ``query`` ``[R, S]`` to each of ``cands`` ``[K, R, S]``:
    ``(distance [K], shift [K])``, the smallest of :func:`shift_distances` and its shift."""
    dist = shift_distances(query, cands)
    best = np.argmin(dist, axis=1)
    return dist[np.arange(len(dist)), best], best


def shift_heading(shift, sectors: int = ScanContextConfig.sectors) -> np.ndarray:
    """Degrees in ``(-180, 180]``: the query's heading relative to the candidate (counter-clockwise
    seen from above) that a best column ``shift`` of :func:`column_shift_distance` implies."""
    return metrics.wrap_degrees(360.0 * np.asarray(shift, np.float64) / sectors)


def heading_near(distances: np.ndarray, around, window: float = 25.0) -> np.ndarray:
    """``[K]`` degrees: the heading (:func:`shift_heading`) of the best shift of each row of
    :func:`shift_distances` ``[K, S]`` among those within ``window`` degrees of ``around``
    ``[K]`` (a coarse heading, e.g. the best verified view's; ``nan``: every shift). A street
    that looks alike both ways can put the best shift of the whole circle 180 degrees off."""
    distances = np.asarray(distances, np.float64)
    headings = shift_heading(np.arange(distances.shape[1]), distances.shape[1])
    around = np.asarray(around, np.float64)[:, None]
    near = np.abs(metrics.wrap_degrees(headings[None] - around)) <= window
    near |= np.isnan(around)
    return headings[np.argmin(np.where(near, distances, np.inf), axis=1)]


def retrieve(
    descs: np.ndarray, config: ScanContextConfig = ScanContextConfig(), progress: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Loop-closure search over a sequence of descriptors ``[N, R, S]``.

    Query ``i`` searches scans ``[0, i - exclude)``. Returns candidates ``[N, K]`` ranked by
    Scan Context distance (``-1`` padding) and their distances ``[N, K]`` (``inf`` padding).
    """
    descs = np.asarray(descs, np.float32)
    keys = ring_key(descs)
    n, k = len(descs), config.candidates
    ranked = np.full((n, k), -1, np.int64)
    dists = np.full((n, k), np.inf)
    for i in tqdm(range(n), desc="scan context", unit="query", disable=not progress):
        limit = i - config.exclude
        if limit <= 0:
            continue
        key_dist = np.sum((keys[:limit] - keys[i]) ** 2, axis=1)
        m = min(k, limit)
        cand = np.argpartition(key_dist, m - 1)[:m] if limit > m else np.arange(limit)
        d, _ = column_shift_distance(descs[i], descs[cand])
        order = np.argsort(d, kind="stable")
        ranked[i, :m], dists[i, :m] = cand[order], d[order]
    return ranked, dists


def evaluate(
    sequence, config: ScanContextConfig = ScanContextConfig(), progress: bool = True
) -> dict:
    """Scan Context on a sequence object (``__getitem__`` -> Scan, ``positions_2d``) with the
    paper's protocol: ``metrics.place_recognition_metrics`` over all scans as queries."""
    n = len(sequence)
    descs = np.stack(
        [
            scan_context(sequence[i].points, config)
            for i in tqdm(range(n), desc="describe", disable=not progress)
        ]
    )
    return evaluate_descriptors(descs, sequence.positions_2d, config, progress)


def evaluate_descriptors(
    descs: np.ndarray,
    positions_2d: np.ndarray,
    config: ScanContextConfig = ScanContextConfig(),
    progress: bool = False,
) -> dict:
    """Metrics of Scan Context retrieval over precomputed descriptors ``[N, R, S]``."""
    ranked, dists = retrieve(descs, config, progress)
    queries = np.arange(len(descs))
    scores = -dists[:, 0]
    return metrics.place_recognition_metrics(
        positions_2d, queries, ranked, scores, exclude=config.exclude, ns=(1, 5, 10)
    )
