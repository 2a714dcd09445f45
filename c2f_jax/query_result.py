"""What a query returns: :class:`QueryResult` (the candidates, their scores, the final order)
and, when accepted, its :class:`LoopClosure`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class LoopClosure:
    """``tau``: the match's score; ``heading``: the query's estimated heading relative to the
    match (degrees, counter-clockwise, ``nan`` if unknown); ``translation``: the query's sensor
    in the match's frame (metres, x ahead, y left; ``nan`` if unknown). Together: an initial
    guess of the relative pose for registration."""

    query: int
    match: int
    tau: float
    heading: float = float("nan")
    translation: tuple[float, float] = (float("nan"), float("nan"))


@dataclass
class QueryResult:
    """One query against the database ``[0, num_database)``.

    ``candidates`` ``[R]``: descriptor ranking (``-1`` padding), ``distances`` ``[R]`` their
    descriptor distances, ``taus`` ``[R]`` their overlap scores (``nan`` where not verified).
    ``ranking`` / ``ranking_scores`` ``[R]``: this mode's final order (score: tau, minus the
    weighted Scan Context distance with ``context_weight``, or ``1 - d / 2`` in ``ad``).
    ``match`` / ``score`` are its first entry (with ``nearest_scans``, possibly a database scan
    near the verified match, which then comes second; both with the match's score).
    ``context_distances`` ``[R]``: the Scan Context
    distance of each candidate (``nan`` where not verified; ``None`` without ``context_weight``)
    and ``context_shifts`` ``[R]`` its best column shift (sectors). ``view_taus`` ``[R, T]``
    (``cf``, ``exhaustive``): the tau of each verified query view (``taus`` is their maximum
    after ``verify_penalty``; :attr:`PlaceRecognizer.view_headings` the heading each view
    matches). ``headings`` ``[R]`` (``cf``, ``exhaustive``; along ``ranking``, ``nan`` where not
    verified): the query's estimated heading relative to each ranked scan (degrees,
    counter-clockwise, in (-180, 180]): the heading of its best verified view (45-degree
    steps), refined, when scans keep their Scan Context, to the best column shift within 25
    degrees of it (6-degree sectors; :func:`~c2f_jax.baselines.scan_context.heading_near`).
    ``translation`` ``[2]`` (``cf`` with the structure tie-break): where the query's sensor lies
    in the match's frame, metres (x, y), from the phase correlation of their structure images
    (cells of 100 m / 128 with the ``small`` grid), searched with the match's heading
    (``headings[0]``) over :attr:`RecognizerConfig.pose_yaws
    <c2f_jax.recognizer_config.RecognizerConfig>`.
    """

    index: int
    num_database: int
    candidates: np.ndarray
    distances: np.ndarray
    taus: np.ndarray
    ranking: np.ndarray
    ranking_scores: np.ndarray
    accepted: bool
    timings: dict[str, float] = field(default_factory=dict)
    num_verified: int = 0
    context_distances: np.ndarray | None = None
    context_shifts: np.ndarray | None = None
    view_taus: np.ndarray | None = None
    headings: np.ndarray | None = None
    translation: np.ndarray | None = None

    @property
    def match(self) -> int:
        return int(self.ranking[0]) if len(self.ranking) else -1

    @property
    def score(self) -> float:
        return float(self.ranking_scores[0]) if len(self.ranking_scores) else float("nan")

    @property
    def closure(self) -> LoopClosure | None:
        if not self.accepted:
            return None
        heading = float("nan") if self.headings is None else float(self.headings[0])
        nan = float("nan")
        x, y = (nan, nan) if self.translation is None else map(float, self.translation)
        return LoopClosure(self.index, self.match, self.score, heading, (x, y))
