"""Online loop closure: scans in, accepted closures ``(query, match, tau)`` out.

:class:`PlaceRecognizer` embeds each scan once (voxelize -> encode -> describe), searches the
database of earlier scans minus the last ``exclude`` ones, verifies candidates with the overlap
head and inserts the scan. The database lives on the device in buffers whose capacity doubles
when full, so compiled shapes are capacity buckets (a handful of compiles over a long run, not
one per insert) and inserts are in-place (donated) row writes: per-scan latency stays flat.

Modes: ``ad`` (descriptor distance only), ``cf`` (coarse-to-fine: verify the top ``k``),
``exhaustive`` (verify every database scan, BEVNet-style; the paper's runtime contrast).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax import alignment, metrics
from c2f_jax.baselines import scan_context
from c2f_jax.device_store import GrowingStore
from c2f_jax.query_result import LoopClosure, QueryResult
from c2f_jax.recognizer_config import (
    ALIGN_YAWS,
    ALIGNED_VIEWS,
    MODES,
    NEAREST_MARGIN,
    NEAREST_PEAK,
    RecognizerConfig,
)
from c2f_jax.search_kernels import search_kernels
from c2f_jax.voxelize import voxelize_scan, voxelize_scan_shifted

__all__ = [
    "ALIGN_YAWS", "MODES", "STAGES", "GrowingStore", "LoopClosure", "PlaceRecognizer",
    "QueryResult", "RecognizerConfig", "context_order", "descriptor_similarity",
]  # fmt: skip

STAGES = (
    "voxelize", "encode", "describe", "select", "verify", "align", "context", "pose", "prepare",
)  # fmt: skip


def context_order(distances, context_distances, weight: float) -> np.ndarray:
    """``[M]`` order of candidates by descriptor distance + ``weight`` x Scan Context distance
    (both ``[M]``; ``nan``, a padded candidate, last), ties kept in descriptor order."""
    fused = np.asarray(distances, np.float64) + weight * np.asarray(context_distances, np.float64)
    return np.argsort(np.nan_to_num(fused, nan=np.inf), kind="stable")


def descriptor_similarity(distance):
    """AD score in [0, 1] from the Euclidean distance of L2-normalized descriptors."""
    return 1.0 - distance / 2.0


def _turns_by(degrees) -> np.ndarray:
    """``[M, 3]`` sensor moves that turn it by ``degrees`` ``[M]`` (counter-clockwise): a turn
    by ``a`` shows the scan's points turned by ``-a``."""
    moves = np.zeros((len(degrees), 3), np.float32)
    moves[:, 2] = np.radians(np.asarray(degrees, np.float64))
    return moves


def _points_of(scan) -> tuple[np.ndarray, str]:
    """``(points [N, 3+], source)`` of a ``Scan`` or a bare point array (source ``"scan"``)."""
    return getattr(scan, "points", scan), str(getattr(scan, "source", "scan"))


def _timed(timings: dict[str, float], stage: str, fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - start
    return out


class _Ranked(NamedTuple):
    """One mode's ranking of a query's candidates, each ``[R]`` (``view_taus`` ``[R, T]``):
    the fields of :class:`QueryResult` that the mode fills."""

    ranking: np.ndarray
    scores: np.ndarray
    taus: np.ndarray
    view_taus: np.ndarray | None = None
    headings: np.ndarray | None = None
    context: np.ndarray | None = None
    shifts: np.ndarray | None = None


class PlaceRecognizer:
    """Online place recognizer over a stream of scans.

    >>> rec = PlaceRecognizer(Network(config), params)
    >>> for scan in sequence:
    ...     closure = rec.process(scan).closure   # LoopClosure or None

    ``add`` inserts without searching, ``query`` searches without inserting; ``process`` does
    both (query against ``[0, len - exclude)``, then insert), embedding the scan once. The
    database keeps per scan its descriptor ``[D]`` and its verify-ready overlap entry
    (``Network.prepare_candidate``, stored as ``config.storage``); ``save`` / ``load`` write it
    to one file and read it back (:mod:`c2f_jax.maps`).
    """

    def __init__(self, network, params, config: RecognizerConfig | None = None):
        config = RecognizerConfig() if config is None else config
        self.network = network
        self.params = params
        self.config = config
        self.model_config = network.config
        self._kernels = search_kernels(network)
        self._store = GrowingStore(max(config.initial_capacity, config.depth))
        pooled = self.model_config.descriptor.turns
        if pooled > 1 and config.describe_turns > 1:
            raise ValueError(
                f"describe_turns={config.describe_turns}: the descriptor of config "
                f"{self.model_config.name!r} already pools {pooled} turned views; use 1"
            )
        if config.select_turns > 1 and pooled > 1:
            raise ValueError(
                f"select_turns={config.select_turns}: the descriptor of config "
                f"{self.model_config.name!r} already pools {pooled} turned views; "
                f"pass select_turns=1"
            )
        if (config.shifts or config.selects_oblique) and pooled > 1:
            raise ValueError(
                f"shifts={config.shifts}: the descriptor of config {self.model_config.name!r} "
                f"pools {pooled} turned views; pass shifts=()"
            )
        if config.union_turns > 1 and (pooled > 1 or config.mode != "cf"):
            raise ValueError(
                f"union_turns={config.union_turns} needs mode 'cf' and a descriptor config "
                f"without pooled turns (mode {config.mode!r}, turns {pooled})"
            )
        self._insert_turns = max(pooled, config.describe_turns, config.union_turns)
        self._turns = max(self._insert_turns, config.verify_turns, config.select_turns)
        self._describe = functools.partial(network.describe_turned, turns=config.describe_turns)
        self._describe_union = functools.partial(network.describe_turned, turns=config.union_turns)
        # view 0 unmoved, the shifted sensor positions (selected, then verified only), the
        # oblique turns: one voxelize call; the tie-break's turns: structure images alone
        shifted = (*config.shifts, *config.verify_shifts)
        moves = [(0.0, 0.0, 0.0)] + [(s, 0.0, 0.0) for s in shifted]
        moves += [(0.0, 0.0, np.radians(a)) for a in config.oblique]
        self._offsets = np.array(moves, np.float32)
        align_yaws = config.align_yaws if config.aligns else ()
        self._align_moves = _turns_by(align_yaws)
        self._turned_from = 1 + len(shifted)  # the first turned view among the voxelized ones
        penalty = np.zeros(config.select_turns + len(config.shifts), np.float32)
        penalty[1 : config.select_turns] = config.turn_penalty
        if config.selects_oblique:
            penalty = np.concatenate([penalty, np.full(len(config.oblique), config.turn_penalty)])
        # per probe view: as it is, turned, shifted (, oblique)
        self._penalty = jnp.asarray(penalty, jnp.float32)
        # rows of the encoded moved views (shifted, verified only, oblique) that probe
        selected, oblique_from = len(config.shifts), len(shifted)
        oblique = range(oblique_from, oblique_from + len(config.oblique))
        probing = [*range(selected), *(oblique if config.selects_oblique else ())]
        self._probe_rows = np.array(probing, np.int32)
        # per verified view: as it is, turned, shifted (selected, then verified only), oblique
        turns, shifts = config.verify_turns, len(shifted)
        verify_penalty = np.zeros(turns + shifts + len(config.oblique), np.float32)
        reverse = turns // 2  # the view turned by 180 degrees
        verify_penalty[[t for t in range(1, turns) if t != reverse]] = config.verify_penalty
        verify_penalty[turns + shifts :] = config.verify_penalty
        self._verify_penalty = verify_penalty
        headings = [360.0 * t / turns for t in range(turns)] + [0.0] * shifts
        headings = np.array(headings + [-a for a in config.oblique])
        self._view_headings = metrics.wrap_degrees(headings)
        # the tie-break's structure views: the quarter turns of the scan's image, the oblique
        # views, the align_yaws views (a view turned by a shows the query's heading as -a)
        turned = [-a for a in (*config.oblique, *align_yaws)]
        self._structure_headings = metrics.wrap_degrees([0.0, 90.0, 180.0, 270.0, *turned])
        if config.verify_views > len(headings):
            raise ValueError(
                f"verify_views={config.verify_views}: the query has only {len(headings)} "
                f"verified views (verify_turns, shifts, verify_shifts, oblique)"
            )

    def __len__(self) -> int:
        return self._store.size

    @property
    def capacity(self) -> int:
        return self._store.capacity

    @property
    def descriptors(self) -> np.ndarray:
        """``[len, D]`` descriptors of the inserted scans."""
        if self._store.data is None:
            return np.zeros((0, self.model_config.descriptor.output_dim), np.float32)
        return np.asarray(self._store.data["desc"][: len(self)])

    def embed(self, scan, timings: dict[str, float] | None = None, turns: int | None = None):
        """Views ``[T, h, w, C]`` (view 0: the BEV feature of the scan as it is, then the scan
        turned as :func:`~c2f_jax.descriptor.quarter_turns` lists; ``T = turns``, by default
        the largest of the descriptor's ``turns`` and the config's ``*_turns``)
        and descriptor ``[D]`` of a scan (``Scan`` or ``[N, 3+]``)."""
        timings = {} if timings is None else timings
        return self._embed_bev(self._voxelize(scan, timings)[0], timings, turns)

    def _voxelize(self, scan, timings: dict[str, float], shifted: bool = False):
        """``[1 + S + O, X, Y, Z]``: the BEV of a scan (``Scan`` or ``[N, 3+]``), then, if
        ``shifted``, the BEVs seen from its sensor moved by each of ``config.shifts`` and
        ``config.verify_shifts`` and turned by each of ``config.oblique``."""
        points, source = _points_of(scan)
        voxel = self.model_config.voxel
        if not (shifted and len(self._offsets) > 1):
            return _timed(timings, "voxelize", voxelize_scan, points, voxel, source)[None]
        moves = self._offsets
        return _timed(timings, "voxelize", voxelize_scan_shifted, points, moves, voxel, source)

    def _embed_bev(self, bev, timings: dict[str, float], turns: int | None = None):
        """:meth:`embed` of a BEV ``[X, Y, Z]``."""
        turns = self._turns if turns is None else turns
        encode = functools.partial(self.network.encode_turns, turns=turns)
        views = _timed(timings, "encode", encode, self.params, bev[None])
        desc = _timed(timings, "describe", self._describe, self.params, views)
        return views[0], desc[0]

    def _embed(
        self, bev, timings: dict[str, float], turns: int | None = None, structure: bool = True
    ):
        """:meth:`_embed_bev` + the database keys ``{"desc": [D]}`` (+ ``"union": [D]``, and
        ``"structure"`` when aligning, unless ``structure=False``: the caller adds it)."""
        views, desc = self._embed_bev(bev, timings, turns)
        keys = {"desc": desc}
        if structure and self.config.aligns:
            keys["structure"] = _timed(timings, "align", self._kernels.structure, bev[None])[0]
        if self.config.union_turns > 1:
            union = _timed(timings, "describe", self._describe_union, self.params, views[None])
            keys["union"] = union[0]
        return views, keys

    def shifted_views(self, scan, timings: dict[str, float] | None = None):
        """``[S, h, w, C]`` BEV features of a scan seen from its sensor moved by each of
        ``config.shifts`` along its x axis (``S = 0``: an empty array)."""
        timings = {} if timings is None else timings
        bevs = self._voxelize(scan, timings, shifted=True)[1 : 1 + len(self.config.shifts)]
        return self._encode_shifted(bevs, timings)

    def _encode_shifted(self, bevs, timings: dict[str, float]):
        if not len(bevs):
            return jnp.zeros((0, *self.model_config.feature_shape), jnp.float32)
        return _timed(timings, "encode", self.network.encode, self.params, bevs)

    def save(self, path) -> Path:
        """Write the database to ``path`` (:func:`c2f_jax.maps.save_map`)."""
        from c2f_jax.maps import save_map

        return save_map(self, path)

    @classmethod
    def load(cls, path, network, params, config: RecognizerConfig | None = None):
        """A recognizer holding the map saved at ``path`` (:func:`c2f_jax.maps.load_map`;
        ``config``: the saved one if ``None``)."""
        from c2f_jax.maps import load_map

        return load_map(path, network, params, config)

    def add(self, scan) -> int:
        """Insert a scan without searching; returns its database index. Encodes only the views
        the descriptor needs (not the query views of ``verify_turns``)."""
        views, keys = self._embed(self._voxelize(scan, {})[0], {}, self._insert_turns)
        return self._insert(views[0], self._with_context(scan, keys, {}), {})

    def query(self, scan, exclude: int | None = None) -> QueryResult:
        """Search the database without inserting (``exclude`` newest scans skipped)."""
        timings: dict[str, float] = {}
        _, _, query_views, probed = self._embed_query(scan, timings)
        exclude = self.config.exclude if exclude is None else exclude
        result = self._search(query_views, probed, len(self), len(self) - exclude, timings)
        return self._with_pose(scan, probed, result, timings)

    def process(self, scan) -> QueryResult:
        """Online step: query the scan against ``[0, len - exclude)``, then insert it."""
        timings: dict[str, float] = {}
        feat, keys, query_views, probed = self._embed_query(scan, timings)
        index = len(self)
        result = self._search(query_views, probed, index, index - self.config.exclude, timings)
        result = self._with_pose(scan, probed, result, timings)
        self._insert(feat, keys, timings)
        return result

    def _with_pose(self, scan, probed: dict, result: QueryResult, timings) -> QueryResult:
        """``result`` with the relative pose of its match when aligning (else ``result``
        itself): the ``translation`` of the query's structure view (every 15 degrees) that
        aligns best with the match's, and with ``pose_yaws`` the heading (``headings[0]``) and
        translation of the best of the views turned by those angles about two headings, that
        view's and the estimated one."""
        if not self.config.aligns or result.match < 0:
            return result
        structures = self._store.data["structure"]
        voxel, size = self.model_config.voxel, structures.shape[-2]
        view, shift, _, fraction = self._align(
            probed["structure_views"], np.array([result.match]), timings, "pose"
        )
        translation = alignment.shift_metres(shift[0] + fraction[0], voxel, size)
        if not (self.config.pose_yaws and result.headings is not None):
            return dataclasses.replace(result, translation=translation)
        centres = [self._structure_headings[view[0]], float(result.headings[0])]
        centres = [c for c in centres if np.isfinite(c)]
        yaws = (np.asarray(centres)[:, None] + np.asarray(self.config.pose_yaws)).ravel()
        images = self._structure_images(scan, _turns_by(-yaws), timings, "pose")
        spectra = _timed(timings, "pose", alignment.view_spectra, images)
        idx = jnp.asarray([result.match], np.int32)
        best, shift, _, fraction = _timed(
            timings, "pose", self._kernels.align_at, spectra, structures, idx
        )
        headings = result.headings.copy()
        headings[0] = metrics.wrap_degrees(yaws[int(best[0])])
        translation = alignment.shift_metres(np.asarray(shift + fraction)[0], voxel, size)
        result = dataclasses.replace(result, headings=headings, translation=translation)
        if self.config.nearest_scans:
            result = self._nearest_scan(spectra, yaws, result, timings)
        return result

    def _structure_images(self, scan, moves: np.ndarray, timings, stage: str) -> jax.Array:
        """``[M, S, S]`` structure images of a scan seen from its sensor moved by ``moves``
        ``[M, 3]`` (:func:`~c2f_jax.alignment.scan_structure_images`)."""
        points, source = _points_of(scan)
        voxel = self.model_config.voxel
        return _timed(timings, stage, alignment.scan_structure_images, points, moves, voxel, source)

    def _nearest_scan(self, spectra, yaws: np.ndarray, result: QueryResult, timings) -> QueryResult:
        """``result`` with, as its match, the scan a walk along the database reaches: from the
        match, up to ``nearest_steps`` times while its translation is longer than
        ``nearest_beyond``, the database scan within ``nearest_scans`` indices whose
        translation (aligned with the query's pose views, ``spectra`` turned by ``yaws``) is
        shortest among those peaking at least ``NEAREST_PEAK`` times as high as the current
        one, if shorter than its by ``NEAREST_MARGIN`` m. The match's score and the rest of
        the ranking follow the new match."""
        voxel = self.model_config.voxel
        size = self._store.data["structure"].shape[-2]
        reach = self.config.nearest_scans
        match, heading, translation, peak_at = result.match, None, result.translation, None
        aligned: dict[int, tuple[int, np.ndarray, float]] = {}  # row: (view, metres [2], peak)
        for _ in range(self.config.nearest_steps):
            if not np.hypot(*translation) > self.config.nearest_beyond:
                break
            rows = np.arange(max(0, match - reach), min(result.num_database, match + reach + 1))
            new = rows[[int(r) not in aligned for r in rows]]  # each row aligned once per walk
            if len(new):
                best, shift, peak, fraction = self._align(
                    spectra, new, timings, "pose", most=2 * reach + 1
                )
                cells = shift.astype(np.float32) + fraction  # as the pose search adds them
                moved = alignment.shift_metres(cells, voxel, size)
                aligned.update(zip(new.tolist(), zip(best.tolist(), moved, peak.tolist())))
            views, moved, peak = (np.asarray(part) for part in zip(*(aligned[r] for r in rows)))
            lengths = np.hypot(moved[:, 0], moved[:, 1])
            peak_at = aligned[match][2] if peak_at is None else peak_at
            lengths[peak < NEAREST_PEAK * peak_at] = np.inf
            nearest = int(np.argmin(lengths))
            if not lengths[nearest] < np.hypot(*translation) - NEAREST_MARGIN:
                break
            match, translation, peak_at = int(rows[nearest]), moved[nearest], peak[nearest]
            heading = metrics.wrap_degrees(yaws[int(views[nearest])])
        if heading is None:
            return result
        keep = result.ranking != match

        def first(value, values: np.ndarray) -> np.ndarray:
            return np.concatenate([[value], values[keep]])[: len(keep)]

        return dataclasses.replace(
            result,
            ranking=first(match, result.ranking),
            ranking_scores=first(result.ranking_scores[0], result.ranking_scores),
            headings=first(heading, result.headings),
            translation=translation,
        )

    def _embed_query(self, scan, timings):
        """``(feat [h, w, C], keys, query_views [V, h, w, C], probed)``: the scan's own BEV
        feature and database keys, the views the overlap head verifies (``verify_turns`` turned
        ones, the shifted ones, those of ``verify_shifts``, the oblique ones) and the keys + the
        selection's probe (:meth:`_with_probe`: not the ``verify_shifts`` views; the oblique
        views only with ``select_oblique``)."""
        bevs = self._voxelize(scan, timings, shifted=True)
        views, keys = self._embed(bevs[0], timings, structure=False)
        keys = self._with_context(scan, keys, timings)
        spectra = None
        turned_from = self._turned_from
        if self.config.aligns:
            structure = jnp.concatenate([bevs[:1], bevs[turned_from:]])  # the oblique views
            turned = self._structure_images(scan, self._align_moves, timings, "align")
            keys["structure"], spectra = _timed(
                timings, "align", self._kernels.structure_views, structure, turned
            )
        extra = self._encode_shifted(bevs[1 : turned_from + len(self.config.oblique)], timings)
        probed = self._with_probe(views, extra[self._probe_rows], keys, timings)
        if spectra is not None:
            probed["structure_views"] = spectra
        if self.config.reverifies_aligned:
            probed["scan"] = scan
        turned = views[:: self._turns // self.config.verify_turns]
        return views[0], keys, jnp.concatenate([turned, extra]), probed

    def _with_context(self, scan, keys: dict, timings) -> dict:
        """``keys`` + ``"context"``, the scan's Scan Context ``[R, S]``, when fusing it."""
        if not self.config.uses_context:
            return keys
        points = np.asarray(_points_of(scan)[0])
        context = _timed(timings, "context", scan_context.scan_context, points)
        return {**keys, "context": context}

    def _with_probe(self, views, moved, keys, timings) -> dict:
        """``keys`` + ``"probe"``, the query descriptors the selection compares (``[V, D]``: as
        it is, the other ``select_turns`` views, the ``moved`` ones: shifted, then oblique; not
        stored in the database), and ``"penalty"`` ``[V]``, added to each view's distance
        (fixed by the config)."""
        step = self._turns // self.config.select_turns
        extra = jnp.concatenate([views[step::step], moved])
        probe = keys["desc"][None]
        if len(extra):
            described = _timed(timings, "describe", self.network.describe, self.params, extra)
            probe = jnp.concatenate([probe, described])
        return {**keys, "probe": probe, "penalty": self._penalty}

    def _insert(self, feat, keys, timings) -> int:
        entry = _timed(
            timings, "prepare", self._kernels.prepare, self.params, feat, self.config.storage
        )
        return self._store.append({**keys, "entry": entry})

    def _search(self, feat, keys, index: int, num_database: int, timings) -> QueryResult:
        """``feat`` ``[V, h, w, C]``: the query views the overlap head verifies."""
        cfg = self.config
        num_database = max(0, num_database)
        if num_database == 0:
            empty_i, empty_f = np.full(0, -1), np.full(0, np.nan)
            return QueryResult(
                index, 0, empty_i, empty_f, empty_f, empty_i, empty_f, False, timings
            )
        idx, dist = _timed(
            timings,
            "select",
            self._kernels.select,
            keys["probe"],
            self._store.data["desc"],
            num_database,
            cfg.depth,
            keys["penalty"],
        )
        idx, dist = np.asarray(idx), np.asarray(dist, np.float64)
        if cfg.mode == "ad":
            scores = np.where(idx >= 0, descriptor_similarity(dist), np.nan)
            ranked = _Ranked(idx, scores, np.full(len(idx), np.nan))
        elif cfg.mode == "cf":
            ranked = self._rank_verified(feat, keys, idx, dist, num_database, timings)
        else:
            ranked = self._rank_all(feat, idx, num_database, timings)
        ranking, scores = ranked.ranking, ranked.scores
        accepted = bool(ranking[0] >= 0 and scores[0] >= cfg.threshold)
        pairs = cfg.k * (2 if cfg.union_turns > 1 else 1)
        verified = {"ad": 0, "cf": pairs, "exhaustive": num_database}[cfg.mode]
        return QueryResult(
            index, num_database, idx, dist, ranked.taus, ranking, scores, accepted, timings,
            verified, ranked.context, ranked.shifts, ranked.view_taus, ranked.headings,
        )  # fmt: skip

    def _verified_pool(self, keys, idx: np.ndarray, dist: np.ndarray, num_database, timings):
        """``(at [K], pool [P], context)``: the positions in ``idx`` of the ``k`` candidates
        verified (the descriptor's first ``k``, or those of its first ``k +
        select_context_extra`` that Scan Context orders first), the database rows verified
        (those, then the union's own candidates, ``-1`` padding) and their Scan Context
        ``(curves [P, S], distances [P], shifts [P])`` when the config uses it (else ``None``)."""
        cfg = self.config
        at = np.arange(cfg.k)
        if cfg.reranks_context:
            reach = idx[: cfg.k + cfg.select_context_extra]
            reach_context = self._context_curves(keys["context"], reach, timings)
            at = context_order(dist[: len(reach)], reach_context[1], cfg.select_context_weight)
            at = at[: cfg.k]
        pool = idx[at]
        if "union" in keys:
            extra = _timed(
                timings,
                "select",
                self._kernels.select,
                keys["union"],
                self._store.data["union"],
                num_database,
                cfg.k,
            )[0]
            extra = np.asarray(extra)
            extra = extra[(extra >= 0) & ~np.isin(extra, pool)]
            pool = np.concatenate([pool, extra, np.full(cfg.k - len(extra), -1)])
        context = None
        if cfg.reranks_context:
            context = [part[at] for part in reach_context]
            if len(pool) > cfg.k:  # the union's candidates
                more = self._context_curves(keys["context"], pool[cfg.k :], timings)
                context = [np.concatenate(pair) for pair in zip(context, more)]
        elif cfg.uses_context:
            context = self._context_curves(keys["context"], pool, timings)
        return at, pool, context

    def _rank_verified(self, feat, keys, idx, dist, num_database, timings) -> _Ranked:
        """``cf``: the verified candidates (:meth:`_verified_pool`) ranked by their best view's
        tau (minus ``context_weight`` x Scan Context distance), near ties broken by structure,
        then the rest of ``idx`` unscored."""
        cfg = self.config
        at, pool, context = self._verified_pool(keys, idx, dist, num_database, timings)
        curves, pool_context, pool_shifts = (None, None, None) if context is None else context
        if cfg.verify_views:
            context_headings = scan_context.shift_heading(pool_shifts, curves.shape[1])
            pool_views = self._verify_nearest(feat, pool, context_headings, timings)
        else:
            pool_views = self._verify(feat, pool, len(pool), timings)
        pool_taus, pool_headings = self._best_view(pool_views)
        if cfg.uses_context:
            refined = scan_context.heading_near(np.nan_to_num(curves, nan=1.0), pool_headings)
            pool_headings = np.where(pool >= 0, refined, np.nan)
        if cfg.reverifies_aligned:
            ranked_by = pool_taus
            if cfg.fuses_context:
                ranked_by = pool_taus - cfg.context_weight * pool_context
            aligned = self._aligned_taus(
                keys, pool, pool_taus, ranked_by, pool_headings, curves, timings
            )
            pool_taus = (1 - cfg.aligned_weight) * pool_taus + cfg.aligned_weight * aligned
        taus = np.full(len(idx), np.nan)
        taus[at] = pool_taus[: cfg.k]
        view_taus = np.full((len(idx), pool_views.shape[1]), np.nan)
        view_taus[at] = pool_views[: cfg.k]
        distances = shifts = None
        if cfg.fuses_context:
            distances, shifts = np.full(len(idx), np.nan), np.full(len(idx), np.nan)
            distances[at], shifts[at] = pool_context[: cfg.k], pool_shifts[: cfg.k]
            pool_taus = pool_taus - cfg.context_weight * pool_context
        if cfg.breaks_ties:
            order = self._tie_break(keys["structure_views"], pool, pool_taus, timings)
        else:
            order = np.argsort(-np.nan_to_num(pool_taus, nan=-np.inf), kind="stable")
        order = order[pool[order] >= 0]
        rest = idx[(idx >= 0) & ~np.isin(idx, pool)]
        pad = max(0, len(idx) - len(order) - len(rest))
        ranking = np.concatenate([pool[order], rest, np.full(pad, -1)])[: len(idx)]
        tail = np.full(len(rest) + pad, np.nan)
        scores = np.concatenate([pool_taus[order], tail])[: len(idx)]
        headings = np.concatenate([pool_headings[order], tail])[: len(idx)]
        return _Ranked(ranking, scores, taus, view_taus, headings, distances, shifts)

    def _rank_all(self, feat, idx: np.ndarray, num_database: int, timings) -> _Ranked:
        """``exhaustive``: every database scan verified and ranked by its best view's tau."""
        all_views = self._verify(feat, np.arange(num_database), self.config.chunk, timings)
        all_taus, all_headings = self._best_view(all_views)
        taus = np.where(idx >= 0, all_taus[np.maximum(idx, 0)], np.nan)
        view_taus = np.where(idx[:, None] >= 0, all_views[np.maximum(idx, 0)], np.nan)
        order = np.argsort(-all_taus, kind="stable")[: len(idx)]
        pad = np.full(len(idx) - len(order), -1)
        ranking = np.concatenate([order, pad])
        scores = np.concatenate([all_taus[order], np.full(len(pad), np.nan)])
        headings = np.concatenate([all_headings[order], np.full(len(pad), np.nan)])
        return _Ranked(ranking, scores, taus, view_taus, headings)

    def _tie_break(self, spectra, pool: np.ndarray, taus: np.ndarray, timings) -> np.ndarray:
        """``[K]`` order of the candidates ``pool`` by ``taus`` with the near ties aligned by
        structure first (:func:`~c2f_jax.alignment.tie_break`; ``spectra``: the query's)."""
        cfg = self.config
        rows = np.flatnonzero(alignment.near_ties(taus, cfg.tie_margin))
        offsets, peaks = np.full(len(pool), np.inf), np.full(len(pool), np.nan)
        if len(rows) > 1:
            _, shift, peaks[rows], _ = self._align(spectra, pool[rows], timings)
            size = self._store.data["structure"].shape[-2]
            offsets[rows] = alignment.offset_metres(shift, self.model_config.voxel, size)
        return alignment.tie_break(
            taus, offsets, cfg.tie_margin, cfg.tie_radius, peaks, cfg.tie_peak_weight
        )

    def _aligned_taus(self, keys, pool, taus, ranked_by, headings, curves, timings) -> np.ndarray:
        """``[P]``: :meth:`_verify_aligned` of the ``aligned_top`` rows of ``pool`` first by
        ``ranked_by`` (``-1`` padding: one compiled shape), ``taus`` for the others."""
        top = self.config.aligned_top or len(pool)
        if top >= len(pool):
            return self._verify_aligned(keys, pool, headings, curves, timings)
        first = np.argsort(-np.nan_to_num(ranked_by, nan=-np.inf), kind="stable")[:top]
        first = first[pool[first] >= 0]
        at = np.zeros(top, int)  # positions in pool; the padding rows are skipped by -1
        at[: len(first)] = first
        picked = np.where(np.arange(top) < len(first), pool[at], -1)
        near = None if curves is None else curves[at]
        aligned = np.array(taus, np.float64)
        verified = self._verify_aligned(keys, picked, headings[at], near, timings)
        aligned[first] = verified[: len(first)]
        return aligned

    def _verify_aligned(self, keys, pool: np.ndarray, around, curves, timings) -> np.ndarray:
        """``[P]`` tau of each database row of ``pool`` (``-1`` -> ``nan``) against the query
        (``keys["scan"]``) voxelized from that row's sensor (:func:`~c2f_jax.alignment.
        moves_onto`): the heading of the structure view whose phase correlation peaks highest
        of the ``ALIGNED_VIEWS`` nearest the row's heading ``around`` ``[P]`` (degrees),
        refined to Scan Context's within its 15 degrees when ``curves`` ``[P, S]`` (the Scan
        Context distances by column shift) are given, and the translation of the correlation
        peak of the query's structure turned by that heading; one voxelization and one encoder
        pass of ``P`` views (one compiled shape)."""
        rows = np.flatnonzero(pool >= 0)
        if not len(rows):
            return np.full(len(pool), np.nan)
        structures = self._store.data["structure"]
        packed = jnp.take(structures, np.maximum(pool, 0), axis=0)
        gap = metrics.wrap_degrees(self._structure_headings[None] - np.nan_to_num(around)[:, None])
        views = np.argsort(np.abs(gap), axis=1, kind="stable")[:, :ALIGNED_VIEWS]
        spectra = keys["structure_views"][jnp.asarray(views)]
        view, shift, _, fraction = (
            np.asarray(part)
            for part in _timed(timings, "align", alignment.subset_peaks, spectra, packed)
        )
        headings = self._structure_headings[views[np.arange(len(pool)), view]]
        voxel = self.model_config.voxel
        size = structures.shape[-2]
        if curves is not None:
            near = scan_context.heading_near(
                np.nan_to_num(curves[rows], nan=1.0), headings[rows], 7.5
            )
            headings[rows] = near
            turned = _turns_by(-headings)
            images = self._structure_images(keys["scan"], turned, timings, "align")
            spectra = _timed(timings, "align", alignment.view_spectra, images)
            shift, _, fraction = (
                np.asarray(part)
                for part in _timed(timings, "align", alignment.paired_peaks, spectra, packed)
            )
        translations = alignment.shift_metres(shift[rows] + fraction[rows], voxel, size)
        moves = np.zeros((len(pool), 3), np.float32)
        moves[rows] = alignment.moves_onto(headings[rows], translations)
        points, source = _points_of(keys["scan"])
        bevs = _timed(timings, "voxelize", voxelize_scan_shifted, points, moves, voxel, source)
        feats = _timed(timings, "encode", self.network.encode, self.params, bevs)
        pairs = np.arange(len(pool))[:, None]
        return np.asarray(self._verify_pairs(feats, pool, pairs, timings), np.float64)[:, 0]

    def _verify_pairs(self, feat, idx: np.ndarray, views: np.ndarray, timings) -> jax.Array:
        """``[K, n]`` tau of database row ``idx[k]`` (``-1`` -> ``nan``) against query view
        ``views[k, j]`` of ``feat`` ``[T, h, w, C]``."""
        return _timed(
            timings,
            "verify",
            self._kernels.verify_pairs_at,
            self.params,
            feat,
            self._store.data["entry"],
            jnp.asarray(idx, np.int32),
            jnp.asarray(views, np.int32),
        )

    def _align(self, spectra, rows: np.ndarray, timings, stage: str = "align", most: int = 0):
        """:func:`~c2f_jax.alignment.phase_peaks` of the query's structure views against the
        database scans ``rows`` ``[M]``: ``(view [M], shift [M, 2] cells, peak [M], fraction
        [M, 2])``, in calls padded to the next power of two rows (at least 2), or to ``most``
        rows when that holds them and is fewer (a few compiled shapes)."""
        padded = max(2, 1 << (len(rows) - 1).bit_length())
        idx = np.zeros(min(padded, most) if len(rows) <= most else padded, np.int32)
        idx[: len(rows)] = rows
        structures = self._store.data["structure"]
        out = _timed(timings, stage, self._kernels.align_at, spectra, structures, jnp.asarray(idx))
        return tuple(np.asarray(part)[: len(rows)] for part in out)

    def _context_curves(self, context, pool: np.ndarray, timings):
        """Scan Context of the query (``context`` ``[R, S]``) against the database rows
        ``pool`` ``[K]``: ``(distance at every column shift [K, S], the smallest [K], its shift
        [K])``, ``nan`` where ``pool < 0``."""
        start = time.perf_counter()
        rows = np.asarray(jnp.take(self._store.data["context"], np.maximum(pool, 0), axis=0))
        curves = scan_context.shift_distances(context, rows)
        shifts = np.argmin(curves, axis=1)
        valid = pool >= 0
        distances = np.where(valid, curves[np.arange(len(pool)), shifts], np.nan)
        shifts = np.where(valid, shifts, np.nan)
        curves = np.where(valid[:, None], curves, np.nan)
        timings["context"] = timings.get("context", 0.0) + time.perf_counter() - start
        return curves, distances, shifts

    @property
    def view_headings(self) -> np.ndarray:
        """``[T]`` degrees: the heading of the query relative to a database scan (counter-
        clockwise) that each verified query view matches, in the order of ``view_taus``: the
        quarter turns (``+360 t / verify_turns``), the shifted views (0), the oblique views
        (``-angle``: those views turn the query's sensor by ``+angle``)."""
        return self._view_headings

    def _best_view(self, view_taus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``([K], [K])``: the best tau over the views of ``view_taus`` ``[K, T]`` after
        ``verify_penalty``, and that view's :attr:`view_headings` (``nan`` rows: ``nan``)."""
        penalised = np.nan_to_num(view_taus - self._verify_penalty, nan=-np.inf)
        best = np.argmax(penalised, axis=1)
        unverified = np.isnan(view_taus).all(axis=1)
        taus = np.take_along_axis(penalised, best[:, None], axis=1)[:, 0]
        return np.where(unverified, np.nan, taus), np.where(
            unverified, np.nan, self._view_headings[best]
        )

    def _verify_nearest(self, feat, idx: np.ndarray, headings: np.ndarray, timings) -> np.ndarray:
        """``[K, T]`` as :meth:`_verify`, each row ``idx[k]`` verified only against the
        ``verify_views`` query views whose headings are nearest ``headings[k]`` (degrees; the
        others ``nan``)."""
        gap = np.abs(metrics.wrap_degrees(self._view_headings[None] - headings[:, None]))
        views = np.argsort(np.nan_to_num(gap), axis=1, kind="stable")[:, : self.config.verify_views]
        taus = self._verify_pairs(feat, idx, views, timings)
        out = np.full((len(idx), len(self._view_headings)), np.nan)
        np.put_along_axis(out, views, np.asarray(taus, np.float64), axis=1)
        return out

    def _verify(self, feat, idx: np.ndarray, size: int, timings) -> np.ndarray:
        """``[K, T]`` overlap score of each of the query views ``feat`` ``[T, h, w, C]`` against
        database rows ``idx`` ``[K]`` (``-1`` -> ``nan``), in calls of ``size`` pairs (one
        compiled shape)."""
        padded = np.full(-(-len(idx) // size) * size, -1, np.int32)
        padded[: len(idx)] = idx
        entries = self._store.data["entry"]
        taus = [
            _timed(
                timings,
                "verify",
                self._kernels.verify_at,
                self.params,
                feat,
                entries,
                jnp.asarray(padded[i : i + size]),
            )
            for i in range(0, len(padded), size)
        ]
        return np.asarray(jnp.concatenate(taus), np.float64)[: len(idx)]
