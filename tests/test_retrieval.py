import numpy as np
import pytest

from c2f_jax.retrieval import before, select_candidates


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
