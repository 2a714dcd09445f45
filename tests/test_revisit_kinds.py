"""metrics.revisit_geometry and bench/revisit_kinds.py: same, reverse and crossing revisits."""

import sys
from pathlib import Path

import numpy as np
import pytest

from c2f_jax import metrics

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import revisit_kinds  # noqa: E402


def drive() -> tuple[np.ndarray, dict[str, slice]]:
    """East along y=0, back west along y=3, east again along y=-5, then north across x=50."""
    x = np.arange(0.0, 100.0)
    legs = {
        "first": np.stack([x, np.zeros_like(x)], 1),
        "reverse": np.stack([x[::-1], np.full_like(x, 3.0)], 1),
        "same_far": np.stack([x, np.full_like(x, -5.0)], 1),
        "crossing": np.stack([np.full(60, 50.0), np.arange(-30.0, 30.0)], 1),
    }
    spans, start = {}, 0
    for name, leg in legs.items():
        spans[name] = slice(start, start + len(leg))
        start += len(leg)
    return np.concatenate(list(legs.values())), spans


def test_geometry_tells_the_kinds_apart():
    pos, spans = drive()
    distance, turn = metrics.revisit_geometry(pos, exclude=20, radius=10.0)
    assert np.all(np.isinf(distance[spans["first"]]))
    middle = lambda s: slice(s.start + 10, s.stop - 10)  # noqa: E731
    np.testing.assert_allclose(distance[middle(spans["reverse"])], 3.0)
    np.testing.assert_allclose(turn[middle(spans["reverse"])], 180.0, atol=1e-6)
    same = middle(spans["same_far"])
    assert np.all(turn[same] < 1e-6) and np.all(distance[same] == 5.0)  # the first leg is nearest
    cross = spans["crossing"].start + 30  # at (50, 0): on the first leg
    assert distance[cross] == 0.0 and abs(turn[cross] - 90.0) < 1e-6
    labels = revisit_kinds.kind_labels(distance, turn, far=4.0)
    assert labels[spans["reverse"].start + 50] == "reverse near"
    assert labels[spans["same_far"].start + 50] == "same far"
    assert labels[cross] == "crossing near" and labels[0] == ""


def test_split_counts_hits_per_kind():
    pos, spans = drive()
    queries = np.arange(len(pos))
    nearest = np.array(
        [np.argmin(np.linalg.norm(pos[: max(1, q - 20)] - pos[q], axis=1)) for q in queries]
    )
    wrong = np.zeros_like(nearest)  # scan 0 at (0, 0): right only for queries near the origin
    rankings = {
        "queries": queries,
        "candidates": np.stack([wrong, nearest], 1),
        "ranking": nearest[:, None],
    }
    hits = revisit_kinds.split_hits(pos, rankings, exclude=20, radius=10.0, k=2, far=4.0)
    n_revisits = int(metrics.revisits(pos, exclude=20, radius=10.0).sum())
    assert sum(len(h["AD"]) for h in hits.values()) == n_revisits
    for h in hits.values():
        assert all(h["top-K"]) and all(h["CF"])
    assert np.mean(hits["reverse near"]["AD"]) < 0.2
    table = revisit_kinds.format_rows("toy", hits)
    assert any("| toy | crossing, near |" in row for row in table)


def test_verification_misses_measure_how_far_the_wrong_pick_is():
    pos, spans = drive()
    queries = np.arange(len(pos))
    nearest = np.array(
        [np.argmin(np.linalg.norm(pos[: max(1, q - 20)] - pos[q], axis=1)) for q in queries]
    )
    wrong = np.zeros_like(nearest)
    rankings = {"queries": queries, "candidates": np.stack([nearest, wrong], 1)}
    right = metrics.match_correct(pos, queries, nearest[:, None], 10.0)[:, 0]
    far_from_origin = ~metrics.match_correct(pos, queries, wrong[:, None], 10.0)[:, 0]
    rankings["ranking"] = rankings["candidates"][:, ::-1]  # CF put scan 0 first: wrong when far
    misses = revisit_kinds.verification_misses(pos, rankings, radius=10.0, k=2)
    expected = np.linalg.norm(pos[right & far_from_origin], axis=1)
    np.testing.assert_allclose(np.sort(misses), np.sort(expected))
    assert len(misses) > 100
    assert (
        revisit_kinds.verification_misses(
            pos, {**rankings, "ranking": nearest[:, None]}, 10.0, 2
        ).size
        == 0
    )
    assert "10-20 m" in revisit_kinds.format_misses(misses)


def test_candidate_misses_name_the_nearest_database_scan():
    pos, spans = drive()
    queries = np.arange(len(pos))
    wrong = np.zeros_like(queries)  # scan 0 at (0, 0): right only near the origin
    rankings = {"queries": queries, "candidates": wrong[:, None], "ranking": wrong[:, None]}
    misses = revisit_kinds.candidate_misses(pos, rankings, exclude=20, radius=10.0, k=1)
    distance, _ = metrics.revisit_geometry(pos, exclude=20, radius=10.0)
    near_origin = np.linalg.norm(pos, axis=1) < 10.0
    assert [m["query"] for m in misses] == list(
        np.flatnonzero(np.isfinite(distance) & ~near_origin)
    )
    reverse = next(m for m in misses if m["query"] == spans["reverse"].start + 50)
    assert reverse["nearest"] == 49 and reverse["back"] == 100 + 50 - 49
    assert reverse["metres"] == 3.0 and abs(reverse["turn"] - 180.0) < 1e-6
    assert reverse["positives"] == 19  # first-leg scans 40-58 lie within 10 m of (49, 3)
    rows = revisit_kinds.format_candidate_misses("toy", misses)
    assert len(rows) == len(misses) and "101 scans back" in rows[misses.index(reverse)]


def test_the_ceiling_counts_the_verified_candidates_where_taus_mark_them():
    """With taus stored, a right candidate counts only where it was verified (a re-ranked
    selection may verify one beyond the first ``k``); without taus, the first ``k``."""
    pos = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [0.5, 0.0]])
    rankings = {"queries": np.array([3, 3]), "candidates": np.array([[1, 2, 0], [1, 2, 0]])}
    assert not revisit_kinds.verified_right(pos, rankings, 10.0, k=2).any()
    taus = np.array([[0.9, np.nan, 0.1], [0.9, 0.2, np.nan]])
    got = revisit_kinds.verified_right(pos, {**rankings, "taus": taus}, 10.0, k=2)
    assert got.tolist() == [True, False]


def test_tools_reading_the_first_k_columns_refuse_a_re_ranked_run(tmp_path):
    revisit_kinds.first_k_verified(tmp_path, {"k": 25, "select_context_extra": 0})
    revisit_kinds.first_k_verified(tmp_path, {"k": 25, "select_context_extra": 10, "mode": "ad"})
    with pytest.raises(SystemExit, match="select_context_extra=35"):
        revisit_kinds.first_k_verified(tmp_path, {"k": 25, "select_context_extra": 35})


def test_verified_columns_are_where_the_taus_are_padded_with_minus_one():
    taus = np.array([[0.9, np.nan, 0.1, 0.3], [np.nan, np.nan, 0.2, np.nan]])
    got = revisit_kinds.verified_columns(taus, k=2)
    assert got.tolist() == [[0, 2], [2, -1]]
