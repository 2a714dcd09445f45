"""Run a place recognizer over a sequence and judge it by the paper's protocol.

``evaluate(EvalConfig(...))`` loads a sequence and a model, streams the scans through
:class:`~c2f_jax.pipeline.PlaceRecognizer` (the same online path a SLAM front end uses),
computes the metrics of :mod:`c2f_jax.metrics` (Scan Context beside them) and writes a
results folder with :mod:`c2f_jax.report`::

    <out>/<sequence name>-<mode>-<YYYYmmdd-HHMMSS>/   (+ <out>/latest -> it)
      config.json  metrics.json  closures.csv  runtime.csv  rankings.npz  summary.txt  *.png

A long pass keeps a journal in ``<out>/.journal/`` (:mod:`c2f_jax.run_journal`): stopped and
started again with the same settings, it goes on from its last save.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from c2f_jax import metrics
from c2f_jax.pipeline import (
    STAGES,
    PlaceRecognizer,
    QueryResult,
    RecognizerConfig,
    descriptor_similarity,
)
from c2f_jax.recognizer_config import PAPER
from c2f_jax.run_journal import JournalError, Progress, RunJournal, run_key

DEMO_TRAJECTORY = "07"
DEFAULT_SEQUENCE = {"sim": DEMO_TRAJECTORY, "kitti": "00", "kitti360": "0009", "folder": None}
DEMO_STRIDE = 1  # all 1101 scans of 07 (161 revisit queries): about 3 minutes on a 2-core CPU
RANDOM_CHECKPOINT = "random"


class EvaluationError(ValueError):
    """An evaluation that cannot run as asked (sequence too short, K too large, ...)."""


@dataclass(frozen=True)
class EvalConfig:
    """Everything one run depends on (written to ``config.json``).

    ``checkpoint``: a shipped name (``small``), a folder with ``params.npz`` +
    ``model_config.json``, or ``random`` (fresh init of ``model``; for tests and smoke runs).
    ``model``: preset name; with a checkpoint it must match the checkpoint's config.
    ``focus_query``: scan for the descriptor-distance plot (default: the last revisit query).
    ``stride``: every stride-th scan; default :data:`DEMO_STRIDE` for ``sim``, else 1.
    ``sequence``: default per dataset (:data:`DEFAULT_SEQUENCE`; ``folder``: the root itself).
    ``scan_context``: also run the Scan Context baseline (needs poses) for the table.
    ``save_map``: also save the recognizer's database as ``map.npz`` in the run folder
    (:meth:`~c2f_jax.pipeline.PlaceRecognizer.load` reads it; :mod:`c2f_jax.maps`).
    ``verify_turns``: views of the query the overlap head verifies; ``describe_turns``: views
    whose descriptors are summed into each scan's descriptor; ``union_turns``: also verify the
    top ``k`` of the descriptor summed over that many views; ``select_turns``: query views whose
    nearest descriptor distance selects the candidates, ``turn_penalty`` added for a turned one;
    ``verify_penalty``: subtracted from the tau of a verified view turned across the road;
    ``shifts``: metres the query's sensor is moved along its x axis for more views, selected
    and verified; ``verify_shifts``: more such metres, verified only; ``oblique``: degrees
    the query is also turned by for more verified views;
    ``select_oblique``: the oblique views also select; ``tie_margin`` / ``tie_radius`` /
    ``tie_peak_weight`` / ``align_yaws``: near ties of tau broken by structure alignment;
    ``context_weight``: tau minus this times the Scan Context distance ranks; ``verify_views``:
    query views verified per candidate, nearest its Scan Context heading (0: all);
    ``select_context_extra`` / ``select_context_weight``: the descriptor's first ``k`` and that
    many more re-ranked with the weighted Scan Context distance, the first ``k`` verified (0: off);
    ``pose_yaws``: degrees searched about the match's heading for its relative pose;
    ``nearest_scans`` / ``nearest_beyond``: a match farther than that many metres replaced by
    the nearest of the database scans that many indices around it, ``nearest_steps`` times at
    most (0: off); ``aligned_weight``: each verified tau blended with the tau of the query
    voxelized from the candidate's aligned pose (0: off), ``aligned_top`` candidates (0: all; see
    :class:`~c2f_jax.pipeline.RecognizerConfig`). :meth:`paper`: the paper's recognizer
    (:data:`~c2f_jax.recognizer_config.PAPER`).
    """

    dataset: str = "sim"
    root: str | None = None
    sequence: str | None = None
    stride: int | None = None
    limit: int | None = None
    checkpoint: str = "small"
    model: str | None = None
    seed: int = 0
    mode: str = "cf"
    k: int = 25
    exclude: int = metrics.EXCLUDE
    radius: float = metrics.RADIUS
    threshold: float = 0.5
    verify_turns: int = RecognizerConfig.verify_turns
    describe_turns: int = RecognizerConfig.describe_turns
    union_turns: int = RecognizerConfig.union_turns
    select_turns: int = RecognizerConfig.select_turns
    turn_penalty: float = RecognizerConfig.turn_penalty
    verify_penalty: float = RecognizerConfig.verify_penalty
    shifts: tuple[float, ...] = RecognizerConfig.shifts
    verify_shifts: tuple[float, ...] = RecognizerConfig.verify_shifts
    oblique: tuple[float, ...] = RecognizerConfig.oblique
    select_oblique: bool = RecognizerConfig.select_oblique
    tie_margin: float = RecognizerConfig.tie_margin
    tie_radius: float = RecognizerConfig.tie_radius
    tie_peak_weight: float = RecognizerConfig.tie_peak_weight
    align_yaws: tuple[float, ...] = RecognizerConfig.align_yaws
    context_weight: float = RecognizerConfig.context_weight
    verify_views: int = RecognizerConfig.verify_views
    select_context_extra: int = RecognizerConfig.select_context_extra
    select_context_weight: float = RecognizerConfig.select_context_weight
    pose_yaws: tuple[float, ...] = RecognizerConfig.pose_yaws
    nearest_scans: int = RecognizerConfig.nearest_scans
    nearest_beyond: float = RecognizerConfig.nearest_beyond
    nearest_steps: int = RecognizerConfig.nearest_steps
    aligned_weight: float = RecognizerConfig.aligned_weight
    aligned_top: int = RecognizerConfig.aligned_top
    out: str = "results"
    focus_query: int | None = None
    plots: bool = True
    progress: bool = True
    scan_context: bool = True
    save_map: bool = False
    journal_every: float = 600.0

    @classmethod
    def paper(cls, **changes) -> EvalConfig:
        """An evaluation of the paper's recognizer (every addition of this project off, as
        :meth:`RecognizerConfig.paper <c2f_jax.recognizer_config.RecognizerConfig.paper>`),
        ``changes`` on top."""
        return cls(**{**PAPER, **changes})

    def resolved(self) -> EvalConfig:
        """Defaults that depend on other fields filled in."""
        stride = self.stride or (DEMO_STRIDE if self.dataset == "sim" else 1)
        sequence = (
            self.sequence if self.sequence is not None else DEFAULT_SEQUENCE.get(self.dataset)
        )
        return dataclasses.replace(self, stride=stride, sequence=sequence)


@dataclass
class RunRecord:
    """Per-scan outputs of one pass: query results, descriptors ``[N, D]``, load seconds ``[N]``;
    ``seconds``: its wall time (over every leg when resumed), ``resumed_at``: the scan it was
    resumed from (0: run whole) and ``resumed_seconds`` the wall time of the legs before."""

    name: str
    results: list[QueryResult]
    descriptors: np.ndarray
    load_seconds: np.ndarray
    recognizer: RecognizerConfig
    seconds: float = 0.0
    resumed_at: int = 0
    resumed_seconds: float = 0.0

    @property
    def answered(self) -> list[QueryResult]:
        """Queries that had a non-empty database."""
        return [r for r in self.results if r.num_database > 0]

    def stacked(self) -> dict[str, np.ndarray]:
        """``queries [Q]``, ``candidates/distances/taus/ranking/ranking_scores [Q, R]``, ``accepted [Q]``
        (and ``context_distances``, ``context_shifts [Q, R]`` when the recognizer fused Scan
        Context, ``view_taus [Q, R, T]`` and ``headings [Q, R]`` when it verified,
        ``translations [Q, 2]`` when it aligned structure)."""
        rs = self.answered
        out = {"queries": np.asarray([r.index for r in rs], np.int64)}
        for key in ("candidates", "distances", "taus", "ranking", "ranking_scores"):
            width = self.recognizer.depth
            dtype = np.int64 if key in ("candidates", "ranking") else np.float64
            out[key] = np.asarray([getattr(r, key) for r in rs], dtype).reshape(len(rs), width)
        out["accepted"] = np.asarray([r.accepted for r in rs], bool)
        for key in ("context_distances", "context_shifts", "view_taus", "headings"):
            if rs and all(getattr(r, key) is not None for r in rs):
                stacked = np.stack([getattr(r, key) for r in rs])
                out[key] = stacked.astype(np.float32) if key == "view_taus" else stacked
        if rs and all(r.translation is not None for r in rs):
            out["translations"] = np.stack([r.translation for r in rs])
        return out


# --- running -----------------------------------------------------------------------------------


def run_sequence(
    recognizer: PlaceRecognizer,
    sequence,
    progress: bool = True,
    observers: tuple = (),
    queries: np.ndarray | None = None,
    journal: RunJournal | None = None,
) -> RunRecord:
    """Stream every scan of ``sequence`` through ``recognizer.process`` in order.

    Each of ``observers`` (callables) also sees every scan, e.g. to describe it for a baseline.
    ``queries`` ``[N]`` bool: only these scans are searched (the others are only inserted, and
    have no result), e.g. the queries with a revisit when only Recall is wanted. ``journal``:
    saved to as it goes and, when it holds a save, resumed from it (``recognizer`` empty; the
    observers then need ``journal_state`` / ``restore_journal_state``).
    """
    results, load, start, before = [], np.zeros(len(sequence)), 0, 0.0
    restored = journal.restore(recognizer, observers) if journal is not None else None
    if restored is not None:
        if len(restored.load_seconds) != len(sequence):
            raise JournalError(
                f"{journal.folder}: the journal of a sequence of {len(restored.load_seconds)} "
                f"scans, {sequence.name} has {len(sequence)}"
            )
        results, load, start = list(restored.results), restored.load_seconds, restored.next
        before = restored.seconds
        if progress:
            tqdm.write(f"{sequence.name}: resumed at scan {start} from {journal.folder}")
    began = time.perf_counter()
    closures = sum(r.accepted for r in results)
    bar = tqdm(
        range(start, len(sequence)),
        desc=f"{sequence.name}",
        unit="scan",
        initial=start,
        total=len(sequence),
        disable=not progress,
    )
    for i in bar:
        loading = time.perf_counter()
        scan = sequence[i]
        load[i] = time.perf_counter() - loading
        searched = queries is None or bool(queries[i])
        result = recognizer.process(scan) if searched else recognizer.add(scan)
        for observe in observers:
            observe(scan)
        if searched:
            closures += result.accepted
            results.append(result)
        if i % 10 == 0:
            bar.set_postfix(closures=closures, refresh=False)
        if journal is not None and journal.due() and i + 1 < len(sequence):
            seconds = before + time.perf_counter() - began
            journal.save(recognizer, Progress(i + 1, results, load, seconds), observers)
    seconds = before + time.perf_counter() - began
    descriptors = recognizer.descriptors
    config = recognizer.config
    return RunRecord(sequence.name, results, descriptors, load, config, seconds, start, before)


class ScanContextBaseline:
    """Collects Scan Context descriptors during the pass, then ranks with the same protocol.

    The ring-key search keeps ``candidates`` scans, or 1 % of the sequence if that is more, so
    Recall@1% ranks as deep as the metric asks.
    """

    def __init__(self, exclude: int, candidates: int = metrics.RECALL_NS[-1]):
        from c2f_jax.baselines import scan_context

        self._sc = scan_context
        self.config = scan_context.ScanContextConfig(candidates=candidates, exclude=exclude)
        self.descriptors: list[np.ndarray] = []
        self.seconds: list[float] = []

    def __call__(self, scan) -> None:
        start = time.perf_counter()
        self.descriptors.append(self._sc.scan_context(scan.points, self.config))
        self.seconds.append(time.perf_counter() - start)

    def journal_state(self) -> tuple[list[np.ndarray], list[float]]:
        return self.descriptors, self.seconds

    def restore_journal_state(self, state: tuple[list[np.ndarray], list[float]]) -> None:
        self.descriptors, self.seconds = list(state[0]), list(state[1])

    def metrics(self, positions_2d: np.ndarray, radius: float) -> dict[str, Any]:
        start = time.perf_counter()
        depth = max(self.config.candidates, metrics.one_percent(len(positions_2d)))
        config = dataclasses.replace(self.config, candidates=depth)
        ranked, dists = self._sc.retrieve(np.stack(self.descriptors), config)
        seconds = time.perf_counter() - start
        queries = np.arange(self.config.exclude + 1, len(ranked))
        out = metrics.place_recognition_metrics(
            positions_2d,
            queries,
            ranked[queries],
            -dists[queries, 0],
            exclude=self.config.exclude,
            radius=radius,
        )
        out["describe_ms"] = 1e3 * float(np.median(self.seconds))
        out["search_ms"] = 1e3 * seconds / max(1, len(queries))
        return out


RUNTIME_LABELS = {
    "load": "Data loading / rendering",
    "voxelize": "Voxelization",
    "encode": "BEV feature extraction",
    "describe": "Attention-guided descriptor generation",
    "select": "Affinity-based candidate selection",
    "verify": "Pairwise overlap estimation (per query)",
    "align": "Structure alignment of near ties (per query)",
    "context": "Scan Context in the selection and ranking (per query)",
    "pose": "Relative pose of the match (per query)",
    "prepare": "Overlap entry of the new scan (database side)",
}


def _runtime_row(module: str, seconds: np.ndarray, calls: int | None = None) -> dict[str, Any]:
    ms = np.asarray(seconds, np.float64) * 1e3
    return {
        "module": module,
        "mean_ms": float(ms.mean()),
        "median_ms": float(np.median(ms)),
        "calls": len(ms) if calls is None else calls,
    }


def runtime_table(record: RunRecord) -> list[dict[str, Any]]:
    """Table IV: milliseconds per module (mean, median over the scans that ran it; the first
    scan, which compiles everything, is left out), per verified pair, and per scan."""
    rest = record.results[1:]
    per_stage = {"load": record.load_seconds[1:]}
    per_stage |= {st: np.asarray([r.timings[st] for r in rest if st in r.timings]) for st in STAGES}
    rows = [_runtime_row(RUNTIME_LABELS[st], v) for st, v in per_stage.items() if len(v)]
    pairs = sum(r.num_verified for r in rest if "verify" in r.timings)
    if pairs:
        per_pair = np.full(1, per_stage["verify"].sum() / pairs)
        rows.append(_runtime_row("Pairwise overlap estimation (per pair)", per_pair, pairs))
    if rest:
        total = np.asarray([sum(r.timings.values()) for r in rest])
        rows.append(_runtime_row("Total per scan (without loading)", total))
    return rows


def compute_metrics(
    record: RunRecord,
    positions_2d: np.ndarray,
    radius: float = metrics.RADIUS,
    precision: bool = True,
    poses: np.ndarray | None = None,
) -> dict[str, Any]:
    """Recall@N, Recall@1%, PR figures for AD and this run's mode, the K ablation, the
    operating point (precision / recall of the accepted closures at the threshold) and, with
    ``poses`` and estimated headings, ``heading_error`` (:func:`~c2f_jax.metrics.heading_errors`
    of the revisit queries ranked right), and with estimated translations ``translation_error``
    (:func:`~c2f_jax.metrics.translation_errors`, the same queries).

    ``precision=False``: Recall and the K ablation only, for a run that searched only the
    queries with a revisit (``run_sequence(queries=...)``), where precision means nothing."""
    cfg = record.recognizer
    s = record.stacked()
    q = s["queries"]
    kw = {"exclude": cfg.exclude, "radius": radius}
    ad_scores = descriptor_similarity(s["distances"][:, 0]) if precision else None
    cf_scores = s["ranking_scores"][:, 0] if precision else None
    out: dict[str, Any] = {
        "ad": metrics.place_recognition_metrics(positions_2d, q, s["candidates"], ad_scores, **kw)
    }
    if cfg.mode != "ad":
        out[cfg.mode] = metrics.place_recognition_metrics(
            positions_2d, q, s["ranking"], cf_scores, **kw
        )
        if not cfg.reranks_context:  # else the verified ones are not the first k
            ks = sorted({*metrics.ABLATION_KS, cfg.k})
            out["k_ablation"] = metrics.k_ablation(
                positions_2d, q, s["candidates"], s["taus"], ks, **kw
            )
    has = metrics.revisits(positions_2d, cfg.exclude, radius)[q]
    correct = metrics.match_correct(positions_2d, q, s["ranking"][:, :1], radius)[:, 0]
    if poses is not None and "headings" in s:
        out["heading_error"] = metrics.heading_errors(
            poses, q, s["ranking"][:, 0], s["headings"][:, 0], correct & has
        )
    if poses is not None and "translations" in s:
        out["translation_error"] = metrics.translation_errors(
            poses, q, s["ranking"][:, 0], s["translations"], correct & has
        )
    if not precision:
        return out
    tp = int((s["accepted"] & correct).sum())
    accepted = int(s["accepted"].sum())
    out["operating_point"] = {
        "threshold": cfg.threshold,
        "accepted": accepted,
        "true_positives": tp,
        "false_positives": accepted - tp,
        "precision": tp / accepted if accepted else float("nan"),
        "recall": tp / int(has.sum()) if has.any() else float("nan"),
    }
    return out


# --- loading -----------------------------------------------------------------------------------


def load_sequence(config: EvalConfig):
    """The sequence named by ``config`` (dataset registry), strided / cut as asked."""
    from c2f_jax import datasets

    if config.dataset == "sim":
        seq = _demo_sequence(config)
    else:
        kwargs: dict[str, Any] = {"sequence": config.sequence}
        if config.root is None:
            raise EvaluationError(f"dataset {config.dataset!r} needs --root (the dataset folder)")
        seq = datasets.load(config.dataset, root=config.root, **kwargs)
    if config.dataset != "sim" and (config.stride > 1 or config.limit is not None):
        seq = Subsequence(seq, config.stride, config.limit)
    return seq


def _demo_sequence(config: EvalConfig):
    """A simulated sequence along a shipped KITTI trajectory; scans rendered once, then read
    back from ``--root`` or the project cache (``c2f_jax.paths.cache_dir() / "sim"``)."""
    from c2f_jax import datasets

    return datasets.load("sim", **_sim_arguments(config))


def _sim_arguments(config: EvalConfig) -> dict[str, Any]:
    """The ``SimSequence`` arguments of a ``sim`` evaluation (its renders cached on disk)."""
    return dict(
        trajectory=config.sequence,
        seed=config.seed,
        stride=config.stride,
        limit=config.limit,
        cache=config.root or True,
    )


def prerender_sim(config: EvalConfig, workers: int = 0, min_scans: int = 100) -> int:
    """For ``dataset="sim"``, render the scans :func:`load_sequence` will read and its cache
    lacks, first, in ``workers`` processes (0: one per core) of at least ``min_scans`` scans
    (:func:`c2f_jax.sim.prerender.prerender`); returns how many were rendered (0 for other
    datasets)."""
    if config.dataset != "sim":
        return 0
    from c2f_jax.sim.prerender import prerender

    return prerender(**_sim_arguments(config.resolved()), workers=workers, min_scans=min_scans)


class Subsequence:
    """Every ``stride``-th scan of ``base`` (at most ``limit``), same sequence interface."""

    def __init__(self, base, stride: int = 1, limit: int | None = None):
        if stride < 1:
            raise EvaluationError(f"stride must be >= 1, got {stride}")
        self.base, self.stride = base, stride
        self.indices = np.arange(0, len(base), stride)[: None if limit is None else limit]
        self.name = base.name if stride == 1 else f"{base.name}-stride{stride}"
        self.poses, self.positions_2d = self._pick(base.poses), self._pick(base.positions_2d)
        self.timestamps = self._pick(base.timestamps)

    def _pick(self, values):
        return None if values is None else np.asarray(values)[self.indices]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int):
        return self.base[int(self.indices[i])]


def load_model(config: EvalConfig):
    """``(Network, params)`` from ``config.checkpoint`` (checked against ``config.model``)."""
    import jax

    from c2f_jax.config import get_config
    from c2f_jax.model import Network

    if config.checkpoint == RANDOM_CHECKPOINT:
        model_config = get_config(config.model or "tiny")
        warnings.warn(
            f"checkpoint 'random': untrained {model_config.name} params (seed {config.seed})",
            stacklevel=2,
        )
        net = Network(model_config)
        return net, net.init(jax.random.key(config.seed))
    from c2f_jax.training.checkpointing import load_pretrained

    model_config, params = load_pretrained(config.checkpoint)
    if config.model is not None and get_config(config.model) != model_config:
        raise EvaluationError(
            f"checkpoint {config.checkpoint!r} was trained with config {model_config.name!r}, "
            f"which differs from the requested --model={config.model!r}; drop --model or pick a matching checkpoint"
        )
    return Network(model_config), params


def check_inputs(config: EvalConfig, sequence) -> None:
    """Fail early, naming the sequence, for runs that cannot produce what was asked."""
    n = len(sequence)
    if n <= config.exclude:
        raise EvaluationError(
            f"{sequence.name}: {n} scans, too short for the exclusion window of {config.exclude} "
            f"scans (no query would have a database); use a longer sequence or a smaller --exclude"
        )
    largest = n - 1 - config.exclude
    if config.mode == "cf" and config.k > largest:
        raise EvaluationError(
            f"{sequence.name}: --k={config.k} is larger than the largest database ({largest} scans: "
            f"{n} scans minus the exclusion window of {config.exclude} minus the query); lower --k"
        )


def recognizer_config(config: EvalConfig, num_scans: int) -> RecognizerConfig:
    """The recognizer of a run: ``config``'s settings, ranking deep enough for Recall@25 and
    Recall@1% of ``num_scans``."""
    depth = max(metrics.RECALL_NS[-1], metrics.one_percent(num_scans), config.k)
    return RecognizerConfig(
        mode=config.mode,
        k=config.k,
        num_ranked=depth,
        exclude=config.exclude,
        threshold=config.threshold,
        verify_turns=config.verify_turns,
        describe_turns=config.describe_turns,
        union_turns=config.union_turns,
        select_turns=config.select_turns,
        turn_penalty=config.turn_penalty,
        verify_penalty=config.verify_penalty,
        shifts=config.shifts,
        verify_shifts=config.verify_shifts,
        oblique=config.oblique,
        select_oblique=config.select_oblique,
        tie_margin=config.tie_margin,
        tie_radius=config.tie_radius,
        tie_peak_weight=config.tie_peak_weight,
        align_yaws=config.align_yaws,
        context_weight=config.context_weight,
        verify_views=config.verify_views,
        select_context_extra=config.select_context_extra,
        select_context_weight=config.select_context_weight,
        pose_yaws=config.pose_yaws,
        nearest_scans=config.nearest_scans,
        nearest_beyond=config.nearest_beyond,
        nearest_steps=config.nearest_steps,
        aligned_weight=config.aligned_weight,
        aligned_top=config.aligned_top,
    )


# settings that do not change what a pass computes (where it writes, what it shows)
_UNJOURNALED = ("out", "plots", "progress", "focus_query", "save_map", "journal_every")


def run_journal(config: EvalConfig, sequence, params, *what: str) -> RunJournal | None:
    """The journal of this pass (``None`` with ``journal_every=0``), keyed by the settings,
    the sequence, the weights and ``what`` else the caller's pass depends on (e.g. which
    scans it searches)."""
    if config.journal_every <= 0:
        return None
    from c2f_jax.maps import params_fingerprint

    settings = {k: v for k, v in dataclasses.asdict(config).items() if k not in _UNJOURNALED}
    key = run_key(settings, sequence.name, len(sequence), params_fingerprint(params), *what)
    name = f"{sequence.name}-{config.mode}-{key}".replace("/", "_")
    return RunJournal(Path(config.out).expanduser() / ".journal" / name, key, config.journal_every)


# --- the whole run -----------------------------------------------------------------------------


def evaluate(config: EvalConfig, sequence=None) -> tuple[Path, dict[str, Any]]:
    """Load (unless ``sequence`` is given: then strided / cut as asked), run, judge and write one
    evaluation.

    Returns the results folder and ``{"metrics": ... or None, "runtime": [...], "closures": n,
    "pass_s": the pass's wall seconds, "resumed_at": its first scan this time (0: all),
    "resumed_s": the seconds of its earlier legs}``.
    """
    if sequence is None:
        config = config.resolved()
        sequence = load_sequence(config)
    else:
        config = dataclasses.replace(config, stride=config.stride or 1)
        if config.stride > 1 or config.limit is not None:
            sequence = Subsequence(sequence, config.stride, config.limit)
    check_inputs(config, sequence)
    net, params = load_model(config)
    rec_config = recognizer_config(config, len(sequence))
    has_poses = sequence.positions_2d is not None
    baseline = ScanContextBaseline(config.exclude) if config.scan_context and has_poses else None
    recognizer = PlaceRecognizer(net, params, rec_config)
    observers = (baseline,) if baseline else ()
    journal = run_journal(config, sequence, params)
    record = run_sequence(recognizer, sequence, config.progress, observers, journal=journal)
    result: dict[str, Any] = {"metrics": None, "runtime": runtime_table(record)}
    result["pass_s"], result["resumed_at"] = record.seconds, record.resumed_at
    result["resumed_s"] = record.resumed_seconds
    result["closures"] = int(sum(r.accepted for r in record.results))
    if not has_poses:
        warnings.warn(
            f"{sequence.name}: no poses, so loop closures are written but no metrics", stacklevel=2
        )
    else:
        result["metrics"] = compute_metrics(
            record, sequence.positions_2d, config.radius, poses=getattr(sequence, "poses", None)
        )
        if baseline is not None:
            sc = baseline.metrics(sequence.positions_2d, config.radius)
            result["metrics"]["scan_context"] = sc
            for what in ("describe", "search"):
                result["runtime"].append(
                    {
                        "module": f"Scan Context baseline: {what}",
                        "mean_ms": sc[f"{what}_ms"],
                        "median_ms": sc[f"{what}_ms"],
                        "calls": len(sequence),
                    }
                )
    from c2f_jax.report import write_results

    folder = write_results(config, record, sequence, net.config, result)
    if config.save_map:
        recognizer.save(folder / "map.npz")
    if journal is not None:
        journal.clear()
    return folder, result
