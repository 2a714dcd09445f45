"""The recognizer's settings: :class:`RecognizerConfig`, one frozen dataclass, checked once."""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from c2f_jax.compact import FORMATS as STORAGE_FORMATS
from c2f_jax.config import TURNS

MODES = ("ad", "cf", "exhaustive")

ALIGN_YAWS = tuple(float(a) for a in range(15, 360, 15) if a % 45)  # 16 headings between views
POSE_YAWS = tuple(float(a) for a in np.arange(-9.0, 9.01, 1.5))  # 13 turns about the heading
NEAREST_MARGIN = 0.3  # metres a neighbour of the match must be nearer to replace it
NEAREST_PEAK = 0.5  # and the fraction of the match's correlation peak its own must reach
ALIGNED_VIEWS = 5  # structure views nearest a candidate's heading that aligned_weight aligns
# every addition of this project off: the paper's coarse-to-fine (RecognizerConfig.paper)
PAPER = MappingProxyType(
    {
        "verify_turns": 1,
        "describe_turns": 1,
        "union_turns": 1,
        "select_turns": 1,
        "verify_penalty": 0.0,
        "shifts": (),
        "verify_shifts": (),
        "oblique": (),
        "tie_margin": 0.0,
        "context_weight": 0.0,
        "verify_views": 0,
        "select_context_extra": 0,
        "pose_yaws": (),
        "nearest_scans": 0,
        "aligned_weight": 0.0,
    }
)
# the fields that hold lists of numbers, with their unit (for messages and command lines)
NUMBER_LISTS = (
    ("shifts", "metres"),
    ("verify_shifts", "metres"),
    ("oblique", "degrees"),
    ("align_yaws", "degrees"),
    ("pose_yaws", "degrees"),
)


@dataclass(frozen=True)
class RecognizerConfig:
    """The defaults are this project's recognizer; :meth:`paper` gives the paper's (every
    addition below that says "the paper" at its off value).
    ``k``: candidates verified in ``cf``; ``num_ranked``: descriptor candidates kept per query
    (Recall@N depth, >= ``k``); ``threshold``: accept a loop when its score >= threshold;
    ``chunk``: pairs per verification call in ``exhaustive``; ``storage``: dtype of the stored
    overlap entries (``float32``, ``bfloat16``, ``int8``; see :mod:`c2f_jax.compact`);
    ``verify_turns``: verify the query as it is and turned by 180 degrees (2), by every quarter
    turn (4) or only as it is (1, the paper), keeping each candidate's best tau. The overlap
    head is not rotation-equivariant, so a reverse revisit is only recognised against the
    turned query; each turn costs one more encoder pass and ``k`` more pair verifications.
    ``describe_turns``: the descriptor of every scan is the normalized sum of the descriptors of
    the scan as it is and turned by 180 degrees (2), by every quarter turn (4), or of the scan
    alone (1, the paper); see :meth:`~c2f_jax.model.Network.apply_describe_turned`. It shares
    the encoder passes of ``verify_turns`` (the larger of the two is run).
    ``union_turns`` (``cf``; 1: off, the paper): every scan also keeps the descriptor summed over
    that many turned views, and the query verifies the top ``k`` of both descriptors (the
    second list without the scans already in the first), so up to ``2 k`` pairs. ``candidates``,
    ``distances`` and ``taus`` of a result stay those of the first descriptor.
    ``select_turns`` (default 4; 1: the paper): the query is described as it is and turned by
    180 degrees (2) or by every quarter turn (4), and a database scan's distance is the smallest
    over those views, ``turn_penalty`` added for a turned one
    (:func:`~c2f_jax.retrieval.turned_distance`): crossings and reverse revisits are found by a
    turned view. The database is unchanged and the views are those ``verify_turns`` encodes, so
    it costs only the views' descriptors. It compares per-view descriptors, so it needs
    ``describe_turns = 1`` and a descriptor config that pools no turns (else pass 1).
    ``verify_penalty`` (default 0: off): subtracted from the tau of every verified view turned
    across the query's road (by 90 or 270 degrees, the oblique views; not the 180 degree turn
    of reverse revisits nor the shifted views) before each candidate keeps its best, so such a
    view wins only by that margin.
    ``shifts`` (metres, default ``(-4, 4)``; ``()``: the paper): the query is also voxelized as
    seen from its sensor moved that far along its own x axis (back, forward), heading
    unchanged. Those views' descriptors join the selection (no penalty) and the overlap head
    verifies them too (each candidate keeps its best tau over all the query's views), so a
    database scan a few metres behind or ahead on the same road, which the descriptor and the
    head place far apart, is compared from nearly its own viewpoint. Each shift costs one
    voxelization, encoder pass and descriptor and ``k`` more pair verifications; it needs
    ``describe_turns = 1`` and a descriptor config that pools no turns (else pass ``()``).
    ``verify_shifts`` (metres, default ``()``: none, as the paper; e.g. ``(8,)``): more views
    from the query's sensor moved along its x axis that the overlap head verifies but the
    selection does not use, so a database scan 6-10 m behind or ahead on the same road is
    verified from nearly its own viewpoint without taking a candidate slot (``(8,)``: 07 +3
    queries, both held-out worlds unchanged; ``(-8, 8)``: the held-out world -2, the view
    behind lifting the drive's own scans just outside the window; so not a default). Each
    costs one voxelization, encoder pass and ``k`` pair verifications.
    ``oblique`` (degrees, default ``(45, 135, 225, 315)``; ``()``: the paper): the query is
    also voxelized turned by each of these angles (its points rotated about the sensor, not the
    grid), and the overlap head verifies those views too (not the selection): crossings of
    roads that meet at angles between the quarter turns. Each costs one voxelization, encoder pass and ``k`` pair verifications.
    ``select_oblique`` (default True since the thirteenth session; False: the twelfth's): the
    oblique views' descriptors also join the selection, ``turn_penalty`` added, as the turned
    ones do (four more descriptors per query); it needs ``describe_turns = 1`` and a
    descriptor config that pools no turns.
    ``tie_margin`` (``cf``; default 0.1; 0: off, the paper) and ``tie_radius`` (metres, default
    10): among the candidates whose tau is within ``tie_margin`` of the best, those whose
    structure a phase correlation aligns with the query's within ``tie_radius`` come first
    (:mod:`~c2f_jax.alignment`): tau is nearly flat along a road. ``tie_peak_weight`` (default
    5; 0: by tau): those aligned ties are ordered by ``tau + tie_peak_weight * peak``, the
    correlation's peak (sharp for a place seen again, weaker for a look-alike street).
    ``align_yaws`` (degrees, default :data:`ALIGN_YAWS`, every 15 degrees that is not a
    multiple of 45, since the twenty-ninth session; ``()``: the twenty-seventh's): more query
    views for the tie-break alone, the query voxelized turned by each angle (beside its quarter
    turns and oblique views), so the peak of a place seen at a heading between those is
    measured near its own; each costs one voxelization and, per near tie, one inverse FFT.
    ``ranking_scores`` stay the scores (taus, or fused as below), so they need not decrease along
    the ranking. Each database scan keeps a 2 KB structure image; a query costs a few
    milliseconds per near tie (at most eight).
    ``context_weight`` (``cf``; default 0.7 since the thirtieth session; 0: off, the paper):
    each verified candidate's tau minus this weight times its Scan Context distance to the
    query (:func:`~c2f_jax.baselines.scan_context.column_shift_distance`, in [0, 1], rotation
    invariant) is the score that ranks, is tie-broken and is accepted: hand-made evidence from
    the scans' raw points beside the learned overlap. Each scan keeps a 4.8 KB Scan Context (of
    its points, not the BEV); a query costs one describe of it and ``k`` distances.
    ``verify_views`` (``cf``; 0: every view, the default): verify each candidate against only
    that many of the query's views, those whose :attr:`PlaceRecognizer.view_headings` are
    nearest the candidate's Scan Context heading (its best column shift), so verification costs
    ``verify_views / T`` of the ``T`` views' pairs; each scan then keeps its Scan Context even
    with ``context_weight = 0``.
    ``select_context_extra`` (``cf``; default 10 since the thirty-third session; 0: off, the
    paper) and ``select_context_weight`` (default 2): the descriptor's first ``k`` candidates and
    the next ``select_context_extra`` are ordered by their descriptor distance plus this weight
    times their Scan Context distance, and the first ``k`` of that order are verified (a place
    whose scans the descriptor ranks just beyond ``k`` but Scan Context finds close gets in).
    ``candidates`` and ``distances`` stay the descriptor's ranking (``ad`` figures unchanged);
    ``taus`` is set where a candidate was verified. Costs ``select_context_extra`` more Scan
    Context distances per query.
    ``pose_yaws`` (``cf`` with the tie-break; degrees, default :data:`POSE_YAWS`, -9 to 9 in
    steps of 1.5; ``()``: off): the relative pose of the match, an initial guess for
    registration. The query is voxelized turned by each of these angles about two headings, the
    estimated one and that of its structure view (every 15 degrees) aligning best with the
    match, and the view whose structure's phase correlation with the match's peaks highest gives
    the heading (``headings[0]``, :attr:`LoopClosure.heading`) and the translation
    (:attr:`QueryResult.translation`). Off, the translation is that best structure view's and the
    heading stays the verified view's, refined by Scan Context. Costs one voxelization per angle
    and their FFTs, once per query; the ranking is unchanged.
    ``nearest_scans`` (only with the pose search above; default 5 since the thirty-sixth
    session; 0: off) and ``nearest_beyond`` (metres, default 7.5): when the match's translation
    is longer than ``nearest_beyond``, the database scans up to ``nearest_scans`` indices
    before and after it (the same drive past the same place) are aligned with the query's pose
    views too, and of those whose correlation peaks at least ``NEAREST_PEAK`` times as high as
    the match's, the one whose translation is shortest, by at least ``NEAREST_MARGIN`` metres,
    becomes the match (its place's score kept): the scan of the matched place nearest the
    query. ``nearest_steps`` (default 12 since the thirty-seventh session; 1: the thirty-sixth
    session's single step) repeats that from the new match while its translation is still
    longer than ``nearest_beyond``: a walk along the database's drive towards the query. Costs,
    for those queries only, the FFTs of ``2 nearest_scans`` more structure images against the
    pose views per step.
    ``aligned_weight`` (``cf``; default 0.5 since the forty-sixth session; 0: off, the paper):
    each verified candidate's tau becomes ``(1 - w) tau + w tau_aligned``, where
    ``tau_aligned`` is the overlap head's tau of the query voxelized from that candidate's
    sensor, as the phase correlation of their structure images places it (the heading of the
    structure view peaking highest of the ``ALIGNED_VIEWS`` (5) nearest the candidate's
    verified heading, refined to Scan Context's within 7.5 degrees when the config keeps Scan
    Contexts; the translation of the correlation peak of the query turned by that heading): a
    place seen again a few metres off scores as from its own viewpoint, a look-alike street,
    whose alignment is wrong, gains little or loses. Ignored outside ``cf``. The blend then
    ranks, is fused with Scan Context, tie-broken and accepted as tau is, and is the result's
    ``taus``. ``aligned_top`` (default 0: every verified candidate): only that many
    candidates, the first by the score that ranks them (tau, minus ``context_weight`` x Scan
    Context distance when fused), are re-verified; the others keep their tau. It keeps the
    structure images (as the tie-break does) and costs, per query, one voxelization, encoder
    pass and pair verification per re-verified candidate.
    """

    mode: str = "cf"
    k: int = 25
    num_ranked: int = 25
    exclude: int = 50
    threshold: float = 0.5
    initial_capacity: int = 256
    chunk: int = 32
    storage: str = "float32"
    verify_turns: int = 4
    describe_turns: int = 1
    union_turns: int = 1
    select_turns: int = 4
    turn_penalty: float = 0.05
    verify_penalty: float = 0.0
    shifts: tuple[float, ...] = (-4.0, 4.0)
    verify_shifts: tuple[float, ...] = ()
    oblique: tuple[float, ...] = (45.0, 135.0, 225.0, 315.0)
    select_oblique: bool = True
    tie_margin: float = 0.1
    tie_radius: float = 10.0
    tie_peak_weight: float = 5.0
    align_yaws: tuple[float, ...] = ALIGN_YAWS
    context_weight: float = 0.7
    verify_views: int = 0
    select_context_extra: int = 10
    select_context_weight: float = 2.0
    pose_yaws: tuple[float, ...] = POSE_YAWS
    nearest_scans: int = 5
    nearest_beyond: float = 7.5
    nearest_steps: int = 12
    aligned_weight: float = 0.5
    aligned_top: int = 0

    def __post_init__(self):
        for name, unit in NUMBER_LISTS:
            given = getattr(self, name)
            values = tuple(float(v) for v in np.atleast_1d(np.asarray(given, np.float64)))
            if not all(np.isfinite(values)):
                raise ValueError(f"{name} must be finite {unit}, got {given}")
            object.__setattr__(self, name, values)
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.k < 1 or self.num_ranked < 1 or self.exclude < 0 or self.chunk < 1:
            raise ValueError(f"k, num_ranked, chunk must be >= 1 and exclude >= 0: {self}")
        if self.initial_capacity < 1:
            raise ValueError(f"initial_capacity must be >= 1, got {self.initial_capacity}")
        for name in ("verify_turns", "describe_turns", "union_turns", "select_turns"):
            if getattr(self, name) not in TURNS:
                raise ValueError(f"{name} must be one of {TURNS}, got {getattr(self, name)}")
        if self.select_turns > 1 and self.describe_turns > 1:
            raise ValueError(
                f"select_turns={self.select_turns} compares the descriptors of single views: "
                f"describe_turns={self.describe_turns} needs select_turns=1"
            )
        if self.shifts and self.describe_turns > 1:
            raise ValueError(
                f"shifts={self.shifts} compares the descriptors of single views: "
                f"describe_turns={self.describe_turns} needs shifts=()"
            )
        if self.selects_oblique and self.describe_turns > 1:
            raise ValueError(
                f"select_oblique compares the descriptors of single views: "
                f"describe_turns={self.describe_turns} needs select_oblique=False"
            )
        if self.select_context_extra < 0:
            raise ValueError(f"select_context_extra must be >= 0, got {self.select_context_extra}")
        for name in ("turn_penalty", "verify_penalty", "context_weight", "select_context_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not (self.tie_margin >= 0 and self.tie_radius > 0 and self.tie_peak_weight >= 0):
            raise ValueError(
                f"tie_margin and tie_peak_weight must be >= 0 and tie_radius > 0, got "
                f"{self.tie_margin}, {self.tie_peak_weight}, {self.tie_radius}"
            )
        if self.verify_views < 0 or (self.verify_views and self.mode != "cf"):
            raise ValueError(
                f"verify_views must be >= 0 and needs mode 'cf', got {self.verify_views} "
                f"in mode {self.mode!r}"
            )
        if self.nearest_scans < 0 or not self.nearest_beyond >= 0 or self.nearest_steps < 1:
            raise ValueError(
                f"nearest_scans and nearest_beyond must be >= 0 and nearest_steps >= 1, got "
                f"{self.nearest_scans}, {self.nearest_beyond}, {self.nearest_steps}"
            )
        if not 0 <= self.aligned_weight <= 1:
            raise ValueError(f"aligned_weight must be in [0, 1], got {self.aligned_weight}")
        if self.aligned_top < 0:
            raise ValueError(f"aligned_top must be >= 0 (0: all), got {self.aligned_top}")
        if self.storage not in STORAGE_FORMATS:
            raise ValueError(f"storage must be one of {STORAGE_FORMATS}, got {self.storage!r}")

    @classmethod
    def paper(cls, **changes) -> RecognizerConfig:
        """The paper's recognizer (:data:`PAPER`: one view of the query, selected by its
        descriptor alone and verified by tau alone), with ``changes`` on top."""
        return cls(**{**PAPER, **changes})

    @property
    def selects_oblique(self) -> bool:
        """Whether oblique views join the selection (``select_oblique`` and any ``oblique``)."""
        return self.select_oblique and bool(self.oblique)

    @property
    def aligns(self) -> bool:
        """Whether scans keep structure images and closures get a pose: to break near ties
        (:attr:`breaks_ties`) or to re-verify the candidates aligned (``aligned_weight > 0``)."""
        return self.breaks_ties or self.reverifies_aligned

    @property
    def reverifies_aligned(self) -> bool:
        """Whether verified candidates are re-verified aligned (``cf`` with ``aligned_weight``)."""
        return self.mode == "cf" and self.aligned_weight > 0

    @property
    def breaks_ties(self) -> bool:
        """Whether near ties are broken by structure alignment (``cf`` with ``tie_margin > 0``)."""
        return self.mode == "cf" and self.tie_margin > 0

    @property
    def fuses_context(self) -> bool:
        """Whether verified taus are fused with Scan Context (``cf`` with ``context_weight``)."""
        return self.mode == "cf" and self.context_weight > 0

    @property
    def reranks_context(self) -> bool:
        """Whether the candidates are re-ranked with Scan Context before verification (``cf``
        with ``select_context_extra``)."""
        return self.mode == "cf" and self.select_context_extra > 0

    @property
    def uses_context(self) -> bool:
        """Whether scans keep their Scan Context (to fuse it, to re-rank the candidates or to
        choose the verified views)."""
        return (
            self.fuses_context
            or self.reranks_context
            or (self.mode == "cf" and self.verify_views > 0)
        )

    @property
    def depth(self) -> int:
        """Descriptor candidates retrieved per query: enough for Recall@N, for ``k`` and for the
        ``select_context_extra`` beyond it."""
        reach = self.k + self.select_context_extra if self.reranks_context else self.k
        return max(self.num_ranked, reach)
