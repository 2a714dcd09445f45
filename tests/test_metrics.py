"""The paper's protocol on hand-checked toy cases and on the real KITTI 00 trajectory."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from c2f_jax import metrics

KITTI_00 = Path("/work/shared/kitti/poses/00.txt")


def three_revisits():
    """60 scans along x every 5 m, then three returns: 60 near scan 0, 61 near 5, 62 near 10."""
    pos = np.zeros((63, 2))
    pos[:60, 0] = 5.0 * np.arange(60)
    pos[60:, 0] = [1.0, 25.0, 50.0]
    pos[60:, 1] = 0.5
    return pos


def test_revisits_three_loops():
    has = metrics.revisits(three_revisits())
    assert np.flatnonzero(has).tolist() == [60, 61, 62]


def test_revisits_respects_exclusion_window():
    pos = np.zeros((60, 2))  # standing still: every scan is within 0 m of every other
    has = metrics.revisits(pos, exclude=50)
    assert not has[:51].any()  # query 50's database [0, 0) is empty
    assert has[51:].all()


@settings(max_examples=20, deadline=None)
@given(
    st.integers(0, 10_000),
    st.integers(1, 80),
    st.integers(0, 20),
    st.floats(0.5, 20.0),
    st.sampled_from([7, 64, 4096]),
)
def test_revisits_matches_brute_force(seed, n, exclude, radius, chunk):
    pos = np.random.default_rng(seed).uniform(0, 40, (n, 2))
    expect = [
        any(np.linalg.norm(pos[i] - pos[j]) <= radius for j in range(max(0, i - exclude)))
        for i in range(n)
    ]
    assert metrics.revisits(pos, exclude, radius, chunk=chunk).tolist() == expect


@pytest.mark.skipif(not KITTI_00.exists(), reason="shared KITTI poses not mounted")
def test_kitti_00_has_944_revisits():
    poses = np.loadtxt(KITTI_00)
    assert metrics.revisits(poses[:, [3, 11]]).sum() == 944


def test_recall_at_one_is_two_thirds():
    pos = three_revisits()
    queries = np.arange(51, 63)
    cand = np.full((len(queries), 3), -1)
    cand[queries == 60] = [1, 8, 9]  # correct top-1 (scan 1 is 4 m away)
    cand[queries == 61] = [9, 5, 0]  # wrong (20 m), then correct
    cand[queries == 62] = [10, -1, -1]  # correct
    correct = metrics.match_correct(pos, queries, cand)
    counted = metrics.revisits(pos)[queries]
    np.testing.assert_allclose(
        metrics.recall_at_n(correct, counted, [1, 2, 3, 30]), [2 / 3, 1, 1, 1]
    )
    out = metrics.place_recognition_metrics(pos, queries, cand, ns=[1, 2])
    assert out["num_revisits"] == 3
    assert out["recall_at_1"] == pytest.approx(2 / 3)
    assert out["recall_at_n"] == {1: pytest.approx(2 / 3), 2: 1.0}
    assert out["one_percent_n"] == 1
    assert out["recall_at_1pct"] == pytest.approx(2 / 3)


def test_match_correct_radius_and_padding():
    pos = np.array([[0.0, 0.0], [6.0, 8.0], [6.0, 8.1]])
    correct = metrics.match_correct(pos, np.array([0]), np.array([[1, 2, -1]]))
    assert correct.tolist() == [[True, False, False]]  # exactly 10 m counts, 10.08 m does not


def test_one_percent():
    assert metrics.one_percent(4541) == 45
    assert metrics.one_percent(1101) == 11
    assert metrics.one_percent(30) == 1


def test_rerank_orders_only_the_first_k():
    cand = np.array([[5, 6, 7, 8]])
    taus = np.array([[0.1, 0.9, 0.5, 0.99]])
    assert metrics.rerank(cand, taus, 3).tolist() == [[6, 7, 5, 8]]
    assert metrics.rerank(cand, taus, 1).tolist() == [[5, 6, 7, 8]]
    padded = metrics.rerank(np.array([[5, -1]]), np.array([[0.2, np.nan]]), 2)
    assert padded.tolist() == [[5, -1]]


def test_k_ablation_from_one_pass():
    pos = three_revisits()
    queries = np.array([60, 61, 62])
    cand = np.array([[8, 9, 1], [5, 9, 0], [0, 10, 1]])  # correct at rank 3, 1, 2
    taus = np.array([[0.2, 0.1, 0.9], [0.5, 0.6, 0.1], [0.1, 0.8, 0.3]])
    out = metrics.k_ablation(pos, queries, cand, taus, ks=(1, 2, 3, 4))
    assert out["1"] == pytest.approx(1 / 3)  # K=1 is descriptor-only
    assert out["2"] == pytest.approx(1 / 3)  # query 61 now prefers scan 9 (tau 0.6)
    assert out["3"] == pytest.approx(2 / 3)
    assert np.isnan(out["4"])  # not verified that deep
    shallow = np.where(np.arange(3) < 2, taus, np.nan)  # column 3 never verified
    assert np.isnan(metrics.k_ablation(pos, queries, cand, shallow, ks=(2, 3))["3"])
    assert out["1%"] == out["1"]


def test_precision_recall_hand_checked():
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    correct = np.array([True, False, True, False])
    has_revisit = np.array([True, True, True, False])
    pr = metrics.precision_recall(scores, correct, has_revisit)
    np.testing.assert_allclose(pr.precision, [1, 1 / 2, 2 / 3, 1 / 2])
    np.testing.assert_allclose(pr.recall, [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert pr.f1_max == pytest.approx(2 / 3)
    assert pr.f1_threshold == pytest.approx(0.7)
    assert pr.recall_at_full_precision == pytest.approx(1 / 3)


def test_precision_recall_ties_and_no_positives():
    pr = metrics.precision_recall(
        np.array([0.5, 0.5]), np.array([True, False]), np.array([True, True])
    )
    assert pr.thresholds.tolist() == [0.5]  # a threshold accepts both tied queries or neither
    assert pr.precision.tolist() == [0.5]
    assert pr.recall_at_full_precision == 0.0
    none = metrics.precision_recall(np.array([0.3]), np.array([False]), np.array([False]))
    assert none.f1_max == 0.0 and none.recall.tolist() == [0.0]


def test_bad_positions_shape():
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        metrics.revisits(np.zeros((5, 3)))


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_degrees_is_in_the_half_open_circle_and_congruent(degrees):
    wrapped = float(metrics.wrap_degrees(degrees))
    assert -180.0 < wrapped <= 180.0
    assert np.cos(np.radians(wrapped - degrees)) == pytest.approx(1.0, abs=1e-9)


def _yawed(yaw_deg: float, world: np.ndarray, xyz=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = np.radians(yaw_deg)
    pose = np.eye(4)
    pose[:3, :3] = world @ np.array(
        [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    )
    pose[:3, 3] = xyz
    return pose


@settings(max_examples=30, deadline=None)
@given(
    st.floats(-180, 180), st.floats(-180, 180), st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi)
)
def test_relative_heading_is_the_yaw_difference_in_any_world_frame(yaw_q, yaw_m, tilt, roll):
    """Sensor poses yawed by ``yaw_q`` / ``yaw_m`` about their own z, in a world frame rotated
    arbitrarily (as KITTI's camera world, y down): the query's heading relative to the match
    is ``yaw_q - yaw_m``."""
    ct, st_, cr, sr = np.cos(tilt), np.sin(tilt), np.cos(roll), np.sin(roll)
    world = np.array([[1, 0, 0], [0, ct, -st_], [0, st_, ct]]) @ np.array(
        [[cr, 0, sr], [0, 1, 0], [-sr, 0, cr]]
    )
    poses = np.stack([_yawed(yaw_q, world, (3, 1, 2)), _yawed(yaw_m, world)])
    got = metrics.relative_heading(poses, [0], [1])[0]
    assert abs(metrics.wrap_degrees(got - (yaw_q - yaw_m))) < 1e-6


def test_heading_errors_count_only_the_correct_matches_with_a_heading():
    poses = np.stack([_yawed(y, np.eye(3)) for y in (0.0, 30.0, 90.0, -170.0)])
    queries, matches = np.array([1, 2, 3, 3]), np.array([0, 0, 0, 2])
    headings = np.array([28.0, 90.0, 171.0, np.nan])  # true: 30, 90, -170 (19 deg across 180), 100
    out = metrics.heading_errors(poses, queries, matches, headings, np.array([1, 1, 1, 1], bool))
    assert out["count"] == 3 and out["median_deg"] == pytest.approx(2.0)
    assert out["within_10_deg"] == pytest.approx(2 / 3)
    wrong = metrics.heading_errors(poses, queries, matches, headings, np.array([0, 0, 0, 1], bool))
    assert wrong["count"] == 0 and np.isnan(wrong["median_deg"])


@settings(max_examples=30, deadline=None)
@given(
    st.floats(-180, 180),
    st.floats(-20, 20),
    st.floats(-20, 20),
    st.floats(-np.pi, np.pi),
    st.floats(-100, 100),
)
def test_relative_translation_is_the_query_in_the_matchs_frame(yaw_m, dx, dy, tilt, far):
    """A query placed at ``(dx, dy)`` in the match's own frame (x ahead, y left), in a world
    frame tilted arbitrarily and moved ``far`` away: its relative translation is ``(dx, dy)``."""
    ct, st_ = np.cos(tilt), np.sin(tilt)
    world = np.array([[1, 0, 0], [0, ct, -st_], [0, st_, ct]])
    match = _yawed(yaw_m, world, (far, 2.0, -far))
    query = _yawed(yaw_m + 40.0, world)
    query[:3, 3] = match[:3, 3] + match[:3, :3] @ np.array([dx, dy, 0.0])
    got = metrics.relative_translation(np.stack([query, match]), [0], [1])[0]
    np.testing.assert_allclose(got, [dx, dy], atol=1e-6)


def test_translation_errors_count_only_the_correct_matches_with_a_translation():
    poses = np.stack([_yawed(0.0, np.eye(3), xyz) for xyz in ((0, 0, 0), (3, 4, 0), (0, -6, 0))])
    queries, matches = np.array([1, 2, 2]), np.array([0, 0, 1])
    estimates = np.array([[3.0, 5.0], [0.5, -6.0], [np.nan, np.nan]])  # errors 1, 0.5, unknown
    out = metrics.translation_errors(poses, queries, matches, estimates, np.ones(3, bool))
    assert out["count"] == 2 and out["median_m"] == pytest.approx(0.75)
    assert out["within_2_m"] == 1.0
    wrong = metrics.translation_errors(poses, queries, matches, estimates, np.zeros(3, bool))
    assert wrong["count"] == 0 and np.isnan(wrong["median_m"])
