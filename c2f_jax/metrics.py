"""The paper's loop-closure protocol (Sec. IV-D) and the SLAM-side precision-recall view.

Pure numpy. Conventions:

- Query ``i`` searches the database ``[0, i - exclude)``; ``exclude = 50`` in the paper.
- A query *counts* for Recall@N when some database scan lies within ``radius`` (10 m) of it in
  2-D (``positions_2d``; KITTI: camera pose columns 3 and 11).
- Rankings are ``[Q, M]`` int arrays of database indices, best first, padded with ``-1``.
- Scores are "higher = more similar" (tau for coarse-to-fine, descriptor similarity for AD).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

EXCLUDE = 50
RADIUS = 10.0
RECALL_NS = tuple(range(1, 26))
ABLATION_KS = (1, 10, 15, 20, 25)


def one_percent(num_scans: int) -> int:
    """N of Recall@1%: ``int(0.01 * num_scans)``, at least 1."""
    return max(1, int(0.01 * num_scans))


def _pairwise_within(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """``[len(a), len(b)]`` bool: 2-D distance ``<= radius``."""
    diff = a[:, None, :] - b[None, :, :]
    return np.einsum("ijk,ijk->ij", diff, diff) <= radius * radius


def revisits(
    positions_2d: np.ndarray, exclude: int = EXCLUDE, radius: float = RADIUS, chunk: int = 1024
) -> np.ndarray:
    """``[N]`` bool: query ``i`` has a database scan (index ``< i - exclude``) within ``radius``."""
    pos = np.asarray(positions_2d, np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"positions_2d must be [N, 2], got shape {pos.shape}")
    n = len(pos)
    out = np.zeros(n, bool)
    for start in range(0, n, chunk):
        rows = np.arange(start, min(n, start + chunk))
        limit = rows - exclude
        if limit[-1] <= 0:
            continue
        near = _pairwise_within(pos[rows], pos[: limit[-1]], radius)
        near &= np.arange(limit[-1])[None, :] < limit[:, None]
        out[rows] = near.any(axis=1)
    return out


def revisit_geometry(
    positions_2d: np.ndarray, exclude: int = EXCLUDE, radius: float = RADIUS, reach: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """How each scan revisits a place: ``(distance [N], turn [N])``.

    ``distance``: metres to the nearest database scan (index ``< i - exclude``), ``inf`` for
    scans with none within ``radius``; ``turn``: degrees (0-180) between the directions of
    travel of the scan and of that nearest one, ``nan`` where there is no revisit. 0 is a
    same-direction revisit, 180 a reverse one, 90 a crossing. The direction of travel at a scan
    joins the positions ``reach`` metres of path behind and ahead of it, so a stopped car keeps
    the heading it arrived (or leaves) with.
    """
    pos = np.asarray(positions_2d, np.float64)
    n = len(pos)
    has = revisits(pos, exclude, radius)
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    ahead = np.minimum(np.searchsorted(path, path + reach), n - 1)
    behind = np.maximum(np.searchsorted(path, path - reach, side="right") - 1, 0)
    travel = pos[ahead] - pos[behind]
    heading = np.arctan2(travel[:, 1], travel[:, 0])
    distance, turn = np.full(n, np.inf), np.full(n, np.nan)
    for i in np.flatnonzero(has):
        d = np.linalg.norm(pos[: i - exclude] - pos[i], axis=1)
        j = int(np.argmin(d))
        distance[i] = d[j]
        turn[i] = np.degrees(abs(np.angle(np.exp(1j * (heading[i] - heading[j])))))
    return distance, turn


def wrap_degrees(degrees) -> np.ndarray:
    """Angles in degrees wrapped to ``(-180, 180]``."""
    return 180.0 - (180.0 - np.asarray(degrees, np.float64)) % 360.0


def relative_heading(poses: np.ndarray, queries, matches) -> np.ndarray:
    """``[Q]`` degrees: the heading of each query's sensor relative to its match's (the yaw,
    counter-clockwise about the match's sensor z axis, of the rotation from the query's frame
    to the match's), from ``poses`` ``[N, 4, 4]`` sensor -> world in any world frame."""
    rot = np.asarray(poses, np.float64)[:, :3, :3]
    relative = np.einsum("nji,njk->nik", rot[np.asarray(matches)], rot[np.asarray(queries)])
    return np.degrees(np.arctan2(relative[:, 1, 0], relative[:, 0, 0]))


def heading_errors(
    poses: np.ndarray, queries, matches, headings, correct: np.ndarray
) -> dict[str, float | int]:
    """Error of estimated ``headings`` ``[Q]`` (degrees) of the ``correct`` ``[Q]`` matches
    against the poses: ``count``, ``median_deg``, ``p95_deg``, ``within_10_deg`` (fraction);
    ``nan`` where no correct match has a heading."""
    keep = np.asarray(correct, bool) & np.isfinite(headings)
    true = relative_heading(poses, np.asarray(queries)[keep], np.asarray(matches)[keep])
    error = np.abs(wrap_degrees(np.asarray(headings)[keep] - true))
    return _error_summary(error, "deg", 10.0)


def _error_summary(error: np.ndarray, unit: str, within: float) -> dict[str, float | int]:
    """``count``, ``median_<unit>``, ``p95_<unit>``, ``within_<within>_<unit>`` (the fraction
    of ``error`` ``[Q]`` at most ``within``), ``nan`` for an empty ``error``."""
    stats = (np.median, lambda e: np.percentile(e, 95), lambda e: np.mean(e <= within))
    names = (f"median_{unit}", f"p95_{unit}", f"within_{within:g}_{unit}")
    values = [float(f(error)) if len(error) else float("nan") for f in stats]
    return {"count": int(len(error)), **dict(zip(names, values))}


def relative_translation(poses: np.ndarray, queries, matches) -> np.ndarray:
    """``[Q, 2]`` metres: where each query's sensor lies in its match's sensor frame (x, y of
    the match's inverse pose applied to the query's position), from ``poses`` ``[N, 4, 4]``
    sensor -> world."""
    poses = np.asarray(poses, np.float64)
    q, m = poses[np.asarray(queries)], poses[np.asarray(matches)]
    offset = q[:, :3, 3] - m[:, :3, 3]
    return np.einsum("nji,nj->ni", m[:, :3, :3], offset)[:, :2]


def translation_errors(
    poses: np.ndarray, queries, matches, translations, correct: np.ndarray
) -> dict[str, float | int]:
    """Error (metres, in the plane) of estimated ``translations`` ``[Q, 2]`` of the ``correct``
    ``[Q]`` matches against :func:`relative_translation`: ``count``, ``median_m``, ``p95_m``,
    ``within_2_m`` (fraction); ``nan`` where no correct match has a translation."""
    translations = np.asarray(translations, np.float64).reshape(-1, 2)
    keep = np.asarray(correct, bool) & np.isfinite(translations).all(axis=1)
    true = relative_translation(poses, np.asarray(queries)[keep], np.asarray(matches)[keep])
    error = np.linalg.norm(translations[keep] - true, axis=1)
    return _error_summary(error, "m", 2.0)


def match_correct(
    positions_2d: np.ndarray, queries: np.ndarray, candidates: np.ndarray, radius: float = RADIUS
) -> np.ndarray:
    """``[Q, M]`` bool: candidate ``candidates[q, m]`` lies within ``radius`` of ``queries[q]``.

    Padding entries (``-1``) are never correct.
    """
    pos = np.asarray(positions_2d, np.float64)
    candidates = np.asarray(candidates)
    valid = candidates >= 0
    diff = pos[np.where(valid, candidates, 0)] - pos[np.asarray(queries)][:, None, :]
    return valid & (np.einsum("qmk,qmk->qm", diff, diff) <= radius * radius)


def match_distance(
    positions_2d: np.ndarray, queries: np.ndarray, matches: np.ndarray
) -> np.ndarray:
    """``[Q]`` 2-D distance between each query and its match (``nan`` where match is ``-1``)."""
    pos = np.asarray(positions_2d, np.float64)
    matches = np.asarray(matches)
    dist = np.linalg.norm(
        pos[np.where(matches >= 0, matches, 0)] - pos[np.asarray(queries)], axis=-1
    )
    return np.where(matches >= 0, dist, np.nan)


def recall_at_n(
    correct: np.ndarray, counted: np.ndarray, ns: Sequence[int] = RECALL_NS
) -> np.ndarray:
    """``[len(ns)]``: share of counted queries with a correct candidate in their first ``n``.

    ``correct``: ``[Q, M]`` from :func:`match_correct`; ``counted``: ``[Q]`` bool (has a revisit).
    ``n`` beyond ``M`` uses all ``M`` columns. Empty ``counted`` gives ``nan``.
    """
    correct = np.asarray(correct, bool)[np.asarray(counted, bool)]
    if len(correct) == 0:
        return np.full(len(ns), np.nan)
    hit_rank = np.where(correct.any(axis=1), np.argmax(correct, axis=1), np.iinfo(np.int64).max)
    return np.asarray([np.mean(hit_rank < n) for n in ns])


def rerank(candidates: np.ndarray, scores: np.ndarray, k: int) -> np.ndarray:
    """Coarse-to-fine: reorder the first ``k`` columns by ``scores`` (descending, stable).

    ``candidates`` ``[Q, M]`` (descriptor order), ``scores`` ``[Q, >=k]`` (tau; ``nan`` or ``-inf``
    for padding). Columns from ``k`` on keep descriptor order.
    """
    candidates = np.asarray(candidates)
    k = min(k, candidates.shape[1])
    top = np.nan_to_num(np.asarray(scores, np.float64)[:, :k], nan=-np.inf)
    top = np.where(candidates[:, :k] >= 0, top, -np.inf)
    order = np.argsort(-top, axis=1, kind="stable")
    head = np.take_along_axis(candidates[:, :k], order, axis=1)
    return np.concatenate([head, candidates[:, k:]], axis=1)


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall of accepting each query's top-1 when its score >= threshold."""

    thresholds: np.ndarray  # [T] descending
    precision: np.ndarray  # [T]
    recall: np.ndarray  # [T]
    f1_max: float
    f1_threshold: float
    recall_at_full_precision: float


def precision_recall(
    scores: np.ndarray, top1_correct: np.ndarray, has_revisit: np.ndarray
) -> PRCurve:
    """PR over the acceptance threshold; every query counts.

    Accepted and correct: true positive. Accepted and wrong (also a query with no revisit):
    false positive. Recall's denominator is the number of queries with a revisit, so a revisit
    query whose top-1 is rejected or wrong is missed; a rejected query with no revisit is a true
    negative. ``scores``, ``top1_correct``, ``has_revisit``: ``[Q]``.
    """
    scores = np.asarray(scores, np.float64)
    correct = np.asarray(top1_correct, bool)
    positives = int(np.asarray(has_revisit, bool).sum())
    keep = np.isfinite(scores)
    scores, correct = scores[keep], correct[keep]
    order = np.argsort(-scores, kind="stable")
    scores, correct = scores[order], correct[order]
    tp = np.cumsum(correct)
    fp = np.cumsum(~correct)
    last_of_tie = np.r_[scores[1:] != scores[:-1], True] if len(scores) else np.zeros(0, bool)
    thresholds, tp, fp = scores[last_of_tie], tp[last_of_tie], fp[last_of_tie]
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / positives if positives else np.zeros_like(precision)
    f1 = np.where(
        precision + recall > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0
    )
    best = int(np.argmax(f1)) if len(f1) else 0
    exact = fp == 0
    return PRCurve(
        thresholds=thresholds,
        precision=precision,
        recall=recall,
        f1_max=float(f1[best]) if len(f1) else 0.0,
        f1_threshold=float(thresholds[best]) if len(f1) else float("nan"),
        recall_at_full_precision=float(recall[exact].max()) if exact.any() else 0.0,
    )


def place_recognition_metrics(
    positions_2d: np.ndarray,
    queries: np.ndarray,
    candidates: np.ndarray,
    scores: np.ndarray | None = None,
    *,
    exclude: int = EXCLUDE,
    radius: float = RADIUS,
    ns: Sequence[int] = RECALL_NS,
) -> dict:
    """Recall@N (``ns``), Recall@1% and PR figures of one ranking.

    ``queries`` ``[Q]`` scan indices; ``candidates`` ``[Q, M]`` ranked best first; ``scores``
    ``[Q]`` the top-1's score (higher = more similar) for the PR curve, omitted to skip it.
    The sequence length for Recall@1% is ``len(positions_2d)``.
    """
    queries = np.asarray(queries)
    has_revisit = revisits(positions_2d, exclude, radius)[queries]
    correct = match_correct(positions_2d, queries, candidates, radius)
    n1 = one_percent(len(positions_2d))
    recalls = recall_at_n(correct, has_revisit, [*ns, n1])
    out = {
        "num_queries": len(queries),
        "num_revisits": int(has_revisit.sum()),
        "recall_at_n": {int(n): float(r) for n, r in zip(ns, recalls[:-1])},
        "recall_at_1": float(recall_at_n(correct, has_revisit, [1])[0]),
        "one_percent_n": n1,
        "recall_at_1pct": float(recalls[-1]),
    }
    if scores is not None:
        top1 = correct[:, 0] if correct.shape[1] else np.zeros(len(queries), bool)
        pr = precision_recall(scores, top1, has_revisit)
        out.update(
            f1_max=pr.f1_max,
            f1_threshold=pr.f1_threshold,
            recall_at_100_precision=pr.recall_at_full_precision,
        )
    return out


def k_ablation(
    positions_2d: np.ndarray,
    queries: np.ndarray,
    candidates: np.ndarray,
    taus: np.ndarray,
    ks: Sequence[int] = ABLATION_KS,
    *,
    exclude: int = EXCLUDE,
    radius: float = RADIUS,
) -> dict[str, float]:
    """Table III: Recall@1 of coarse-to-fine verifying only the top ``k`` descriptor candidates,
    ranked by tau alone (the paper's; without ``RecognizerConfig.tie_margin``'s tie-break).

    ``candidates`` ``[Q, M]`` in descriptor order, ``taus`` ``[Q, M']`` the overlap score of each
    (``nan`` where not verified). ``1%`` is added as a key. A ``k`` deeper than the verified
    columns (``nan`` tau at a real candidate) is reported as ``nan``.
    """
    queries = np.asarray(queries)
    has_revisit = revisits(positions_2d, exclude, radius)[queries]
    taus = np.asarray(taus, np.float64)
    unverified = (np.asarray(candidates)[:, : taus.shape[1]] >= 0) & np.isnan(taus)
    verified = int(np.argmax(unverified.any(axis=0))) if unverified.any() else taus.shape[1]
    out = {}
    for name, k in [*((str(k), k) for k in ks), ("1%", one_percent(len(positions_2d)))]:
        if k > verified:
            out[name] = float("nan")
            continue
        top1 = rerank(candidates, taus, k)[:, :1]
        out[name] = float(
            recall_at_n(match_correct(positions_2d, queries, top1, radius), has_revisit, [1])[0]
        )
    return out
