"""Stage-3 option: train the overlap head's choice among the descriptor's candidates.

Coarse-to-fine keeps, of a query's ``K`` nearest descriptors, the candidate of highest tau (each
candidate's best over the query's quarter turns, ``RecognizerConfig.verify_turns = 4``). The
per-cell and pair losses train tau one pair at a time; ``stage3.rank_weight`` adds a listwise
loss on that choice (:func:`~c2f_jax.training.losses.listwise_softmax`): for revisit queries of
the training split, the taus of a subset of their candidates, as the pipeline computes them,
are pushed to rank the candidates within 10 m above the others.

Candidate lists follow the evaluation protocol (:func:`candidate_lists`): the database of a
query is its own sequence up to ``exclude_frames`` source frames earlier; with
``stage3.rank_select_turns``, ``stage3.rank_shifts`` and ``stage3.rank_oblique`` they are
selected and verified as ``RecognizerConfig.select_turns``, ``shifts`` and ``oblique`` (with
``select_oblique``) select and verify; each query's views are encoded once
(:func:`query_views`), for both, and kept only for the queries that make a list
(:func:`listed_views`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from c2f_jax import metrics
from c2f_jax.descriptor import quarter_turns
from c2f_jax.model import Network
from c2f_jax.training.cache import ScanSet
from c2f_jax.training.data import step_rng
from c2f_jax.training.evaluate import (
    descriptors,
    encode_set,
    nearest_view_distance,
    sequence_revisits,
)

TURNS = 4


class CandidateLists(NamedTuple):
    """Per revisit query: its ``K`` nearest descriptors and which of them are the same place."""

    queries: np.ndarray  # [Q] scan index
    candidates: np.ndarray  # [Q, K] scan index, descriptor order
    positive: np.ndarray  # [Q, K] bool, within the radius of the query
    injected: np.ndarray  # [Q] bool: the last candidate is the nearest scan, put in by hand


def revisit_queries(
    scans: ScanSet, exclude_frames: int = metrics.EXCLUDE, radius: float = metrics.RADIUS
) -> np.ndarray:
    """``[Q]`` indices of the scans with a revisit in their own sequence's database."""
    found = sequence_revisits(scans, exclude_frames, radius)
    return np.concatenate([idx[queries] for idx, _, queries in found])


def shift_cells(net: Network, shifts) -> tuple[int, ...]:
    """The whole cells along x nearest each of ``shifts`` metres (``RecognizerConfig.shifts``):
    how the cached grids (their points gone) approximate the pipeline's shifted views."""
    size = net.config.voxel.cell_size[0]
    return tuple(int(round(float(s) / size)) for s in shifts)


def view_penalties(turns: int, shifts: int, turn_penalty: float, oblique: int = 0) -> np.ndarray:
    """``[turns + shifts + oblique]`` distance penalty of each probe view: 0 as it is,
    ``turn_penalty`` turned, 0 shifted, ``turn_penalty`` oblique (the pipeline's)."""
    penalty = np.zeros(turns + shifts + oblique)
    penalty[1:turns] = turn_penalty
    penalty[turns + shifts :] = turn_penalty
    return penalty


def query_moves(turns: int, shifts: tuple[int, ...], oblique=()) -> list[dict]:
    """:func:`~c2f_jax.training.evaluate.encode_set` arguments of a query's extra views: each
    quarter turn of ``quarter_turns(turns)`` but the first, each shift of ``shifts`` cells, then
    each turn by ``oblique`` degrees (the pipeline's order)."""
    moves: list[dict] = [dict(turn=t) for t in quarter_turns(turns)[1:]]
    return moves + [dict(shift=c) for c in shifts] + [dict(yaw=float(a)) for a in oblique]


class QueryViews(NamedTuple):
    """The views the pipeline verifies of each of ``queries`` ``[Q]`` (scan indices), encoded
    once for the selection and the listwise batches: ``feats [Q, 4 + S + O, h, w, C]``
    float16, the scan as it is, its three quarter turns, then ``S`` shifted and ``O`` oblique
    views (:func:`query_moves`)."""

    queries: np.ndarray
    feats: np.ndarray

    def rows(self, scan_indices: np.ndarray) -> np.ndarray:
        """Rows of ``feats`` holding the scans ``scan_indices`` (each one of ``queries``)."""
        row_of = {int(q): r for r, q in enumerate(self.queries)}
        missing = [int(q) for q in scan_indices if int(q) not in row_of]
        if missing:
            raise KeyError(f"scans {missing[:5]} have no encoded query views")
        return np.array([row_of[int(q)] for q in scan_indices], np.int64)


def query_views(
    net: Network,
    params,
    scans: ScanSet,
    feats: np.ndarray,
    queries: np.ndarray,
    shifts: tuple[int, ...] = (),
    oblique=(),
) -> QueryViews:
    """:class:`QueryViews` of ``queries``: view 0 from ``feats [N, h, w, C]`` (the scans as they
    are), the others encoded from the cached grids quarter-turned, moved by ``shifts`` cells
    (:func:`shift_cells`) and turned by ``oblique`` degrees."""
    queries = np.asarray(queries)
    moves = query_moves(TURNS, shifts, oblique)
    views = np.empty((len(queries), 1 + len(moves), *feats.shape[1:]), np.float16)
    views[:, 0] = feats[queries]
    subset = scans.subset(queries)
    for v, move in enumerate(moves, start=1):
        views[:, v] = encode_set(net, params, subset, **move)[0]
    return QueryViews(queries, views)


def listed_views(
    net: Network,
    params,
    scans: ScanSet,
    feats: np.ndarray,
    desc: np.ndarray,
    k: int,
    inject: bool,
    turns: int = 1,
    shifts: tuple[int, ...] = (),
    oblique=(),
    turn_penalty: float = 0.0,
    chunk: int = 512,
) -> tuple[CandidateLists, QueryViews]:
    """The :func:`candidate_lists` of every revisit query of ``scans`` and the
    :class:`QueryViews` of the listed queries alone (``views.queries == lists.queries``).

    With ``turns > 1``, ``shifts`` or ``oblique``, a query selects by the nearest of its views
    (:func:`probe_descriptors`, :func:`view_penalties` with ``turn_penalty``). Queries are
    encoded ``chunk`` at a time and the views of those that make no list dropped, so memory
    holds the listed queries' views, not every revisit query's."""
    probing = turns > 1 or bool(shifts) or bool(oblique)
    penalty = view_penalties(turns, len(shifts), turn_penalty, len(oblique)) if probing else 0.0
    queries = revisit_queries(scans)
    parts, kept = [], []
    for start in range(0, len(queries), chunk):
        views = query_views(
            net, params, scans, feats, queries[start : start + chunk], shifts, oblique
        )
        probes = (
            (views.queries, probe_descriptors(net, params, views, desc, turns)) if probing else None
        )
        part = candidate_lists(
            desc, scans, k, inject=inject, probes=probes, turn_penalty=penalty, among=views.queries
        )
        parts.append(part)
        kept.append(views.feats[views.rows(part.queries)])
    lists = CandidateLists(*(np.concatenate(field) for field in zip(*parts)))
    if not len(lists.queries):
        raise _no_lists(scans, k)
    return lists, QueryViews(lists.queries, np.concatenate(kept))


def probe_descriptors(
    net: Network, params, views: QueryViews, desc: np.ndarray, turns: int
) -> np.ndarray:
    """``[Q, turns + S + O, D]`` descriptors of the query views the pipeline's selection
    describes: view 0 ``desc`` of the scan as it is, then the quarter turns of
    ``quarter_turns(turns)``, the shifted and the oblique views."""
    keep = list(quarter_turns(turns)[1:]) + list(range(TURNS, views.feats.shape[1]))
    probes = [desc[views.queries]]
    probes += [descriptors(net, params, views.feats[:, v, None]) for v in keep]
    return np.stack(probes, axis=1)


def candidate_lists(
    desc: np.ndarray,
    scans: ScanSet,
    k: int = 25,
    exclude_frames: int = metrics.EXCLUDE,
    radius: float = metrics.RADIUS,
    inject: bool = False,
    probes: tuple[np.ndarray, np.ndarray] | None = None,
    turn_penalty=0.0,
    among: np.ndarray | None = None,
) -> CandidateLists:
    """The candidate lists of every revisit query of ``scans`` (descriptors ``desc [N, D]``).

    With ``inject``, a list with no candidate within ``radius`` gets the nearest database scan
    in its last place, and lists whose candidates are all positive are dropped: the lists that
    teach the choice. Without it, every revisit query is kept as the pipeline would see it.
    ``probes = (queries [Q], views [Q, S, D])`` (:func:`probe_descriptors`): those queries
    select by the nearest of their views, ``turn_penalty`` (a scalar for views 1.., or ``[S]``,
    :func:`view_penalties`) added, as the pipeline's ``select_turns`` and ``shifts`` do.
    ``among`` (scan indices): only those queries, and no error when none makes a list.
    """
    probe_of = {} if probes is None else dict(zip(probes[0].tolist(), probes[1]))
    wanted = None if among is None else set(np.asarray(among).tolist())
    queries, cands, pos, injected = [], [], [], []
    for idx, ex, revisits in sequence_revisits(scans, exclude_frames, radius):
        xy = scans.positions[idx]
        for q in revisits:
            if wanted is not None and int(idx[q]) not in wanted:
                continue
            near = np.linalg.norm(xy[: q - ex] - xy[q], axis=1)
            views = probe_of.get(int(idx[q]), desc[idx[q]][None])
            dist = nearest_view_distance(views, desc[idx[: q - ex]], turn_penalty)
            top = np.argsort(dist, kind="stable")[:k]
            ok = near[top] < radius
            added = False
            if inject:
                if not ok.any():
                    top[-1], ok[-1], added = int(np.argmin(near)), True, True
                if ok.all():
                    continue
            if len(top) < k:
                continue
            queries.append(idx[q])
            cands.append(idx[top])
            pos.append(ok)
            injected.append(added)
    if not queries and among is None:
        raise _no_lists(scans, k)
    return CandidateLists(
        np.array(queries, np.int64),
        np.array(cands, np.int64).reshape(len(queries), k),
        np.array(pos, bool).reshape(len(queries), k),
        np.array(injected, bool),
    )


def _no_lists(scans: ScanSet, k: int) -> ValueError:
    return ValueError(
        f"no revisit query with a {k}-candidate list in {len(scans)} scans of "
        f"{', '.join(scans.names)}; ranking needs sources that revisit places"
    )


def choose_subset(
    positive: np.ndarray, size: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``size`` columns of one list (``positive [K]``) drawn at random, at least one positive:
    ``(columns [size], positive [size])``."""
    cols = rng.permutation(len(positive))[:size]
    if not positive[cols].any():
        cols[-1] = rng.choice(np.flatnonzero(positive))
    return cols, positive[cols]


class RankingData:
    """Listwise batches on precomputed features: a pure function of ``(seed, step)``.

    ``feats [N, h, w, C]`` are the scans as they are (candidates); ``views``
    (:func:`query_views`) holds every list's query as the pipeline verifies it:
    ``self.views [Q, 4 + S + O, h, w, C]``, float16.
    """

    def __init__(self, feats: np.ndarray, lists: CandidateLists, views: QueryViews):
        self.feats, self.lists = feats, lists
        rows = views.rows(lists.queries)
        same = np.array_equal(rows, np.arange(len(views.queries)))
        self.views = views.feats if same else views.feats[rows]

    def __len__(self) -> int:
        return len(self.lists.queries)

    def batch(self, seed: int, step: int, queries: int, size: int) -> dict[str, np.ndarray]:
        """``queries`` lists of ``size`` candidates each: ``query_views [B, V, h, w, C]``,
        ``cand_feats [B, size, h, w, C]``, ``positive [B, size]``."""
        rng = step_rng(seed, 107, step)
        rows = rng.integers(len(self), size=queries)
        cols, pos = zip(*(choose_subset(self.lists.positive[r], size, rng) for r in rows))
        cands = self.lists.candidates[rows[:, None], np.stack(cols)]
        return dict(
            query_views=self.views[rows].astype(np.float32),
            cand_feats=self.feats[cands].astype(np.float32),
            positive=np.stack(pos),
        )


def choice_recall(net: Network, params, data: RankingData, rows: np.ndarray) -> float:
    """Share of the lists ``rows`` whose highest tau (best over the query's views) is a positive:
    the coarse-to-fine Recall@1 of those queries, with the default ``verify_turns``."""
    hits = []
    for r in rows:
        cands = data.feats[data.lists.candidates[r]].astype(np.float32)
        tau, _ = net.verify_turned(params, data.views[r].astype(np.float32), cands)
        hits.append(data.lists.positive[r][int(np.argmax(np.asarray(tau)))])
    return float(np.mean(hits))
