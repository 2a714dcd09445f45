import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from c2f_jax.retrieval import before, select_candidates, turned_distance


def brute_force(q, db, valid, k):
    d = np.linalg.norm(db - q, axis=1)
    d[~valid] = np.inf
    order = np.argsort(d, kind="stable")[:k]
    return order, d[order]


def test_matches_brute_force_and_honours_exclusion():
    rng = np.random.default_rng(0)
    db = rng.normal(size=(200, 16)).astype(np.float32)
    q = db[150] + 0.01 * rng.normal(size=16).astype(np.float32)
    valid = before(150, 200, exclude_recent=50)
    idx, dist = select_candidates(q, db, 10, valid)
    ref_idx, ref_dist = brute_force(q, db, valid, 10)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-4, atol=1e-5)
    assert np.all(np.asarray(idx) < 100)
    everything, _ = select_candidates(q, db, 1)
    assert int(everything[0]) == 150


def test_fewer_valid_than_k_and_k_larger_than_database():
    rng = np.random.default_rng(1)
    db = rng.normal(size=(6, 4)).astype(np.float32)
    valid = np.array([True, False, True, False, False, True])
    idx, dist = select_candidates(db[0], db, 5, valid)
    idx, dist = np.asarray(idx), np.asarray(dist)
    assert (
        sorted(idx[:3].tolist()) == [0, 2, 5]
        and np.all(idx[3:] == -1)
        and np.all(np.isinf(dist[3:]))
    )
    idx, dist = select_candidates(db[0], db, 9)
    assert sorted(np.asarray(idx)[:6].tolist()) == list(range(6)) and np.all(
        np.asarray(idx)[6:] == -1
    )
    assert np.all(np.diff(np.asarray(dist)[:6]) >= 0)


def test_no_valid_rows():
    db = np.ones((4, 3), np.float32)
    idx, dist = select_candidates(db[0], db, 2, np.zeros(4, bool))
    assert np.all(np.asarray(idx) == -1) and np.all(np.isinf(np.asarray(dist)))


def test_bad_shapes_raise():
    db = np.ones((4, 3), np.float32)
    with pytest.raises(ValueError, match="database"):
        select_candidates(np.ones(5, np.float32), db, 2)
    with pytest.raises(ValueError, match="valid"):
        select_candidates(db[0], db, 2, np.ones(3, bool))
    with pytest.raises(ValueError, match="k must"):
        select_candidates(db[0], db, 0)


def test_before_window():
    np.testing.assert_array_equal(before(3, 5, exclude_recent=1), [True, True, False, False, False])
    assert not before(10, 20, exclude_recent=50).any()


@settings(max_examples=25, deadline=None)
@given(
    st.integers(1, 4),
    st.integers(1, 12),
    st.floats(0.0, 1.0),
    st.integers(0, 2**31 - 1),
)
def test_turned_distance_is_the_penalised_minimum_over_views(views, rows, penalty, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(views, 8)).astype(np.float32)
    db = rng.normal(size=(rows, 8)).astype(np.float32)
    want = np.full(rows, np.inf)
    for t in range(views):
        want = np.minimum(want, np.linalg.norm(db - q[t], axis=1) + (penalty if t else 0.0))
    np.testing.assert_allclose(turned_distance(q, db, penalty), want, rtol=1e-4, atol=1e-4)


def test_turned_views_select_what_their_nearest_view_selects():
    """One view is the plain selection; a penalty above any unit-vector distance (2) leaves
    view 0 alone; with no penalty a database row equal to a turned view comes first."""
    rng = np.random.default_rng(3)
    db = rng.normal(size=(40, 16)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    views = np.stack([db[7] * 0.9 + 0.1 * db[1], db[30], db[12], db[25]])
    plain = select_candidates(views[0], db, 5)
    for got, want in zip(select_candidates(views[:1], db, 5), plain):
        np.testing.assert_allclose(got, want, atol=1e-6)
    far = select_candidates(views, db, 5, turn_penalty=3.0)
    np.testing.assert_array_equal(far[0], plain[0])
    idx, dist = select_candidates(views, db, 5, turn_penalty=0.0)
    assert set(np.asarray(idx[:3])) == {30, 12, 25}
    np.testing.assert_allclose(dist[:3], 0.0, atol=1e-3)
    idx, dist = select_candidates(views, db, 5, before(26, 40, 0), turn_penalty=0.05)
    assert set(np.asarray(idx[:2])) == {12, 25} and np.all(np.asarray(idx) < 26)
    np.testing.assert_allclose(dist[:2], 0.05, atol=1e-3)
