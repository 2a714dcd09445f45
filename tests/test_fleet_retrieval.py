"""Retrieval backends: exact chunked scan vs brute force and FAISS, exclusion rules."""

import jax
import numpy as np
import pytest

from c2f_jax.retrieval_backends import ExactBackend, exact_search, make_backend

DIM = 32


def brute_force(queries, db, k, valid):
    """Reference: full [Q, M] distance matrix, invalid rows at inf, -1/inf padding."""
    d = np.sqrt(((queries[:, None, :] - db[None]) ** 2).sum(-1))
    d[:, ~valid] = np.inf
    d = np.pad(d, ((0, 0), (0, k)), constant_values=np.inf)
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    dist = np.take_along_axis(d, idx, axis=1)
    return np.where(np.isinf(dist), -1, idx), dist


def data(m, n_q=6, seed=0):
    rng = np.random.default_rng(seed)
    db = rng.standard_normal((m, DIM)).astype(np.float32)
    queries = rng.standard_normal((n_q, DIM)).astype(np.float32)
    valid = rng.random(m) > 0.3
    return db, queries, valid


@pytest.mark.parametrize("on_device", [False, True])
@pytest.mark.parametrize("m", [1, 5, 37, 1000, 5000])
def test_exact_matches_brute_force_across_chunks(m, on_device):
    db, queries, valid = data(m)
    ref_idx, ref_dist = brute_force(queries, db, 10, valid)
    idx, dist = exact_search(queries, jax.device_put(db) if on_device else db, 10, valid, chunk=512)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-4, atol=1e-4)


def test_exact_single_query_and_padding():
    db, queries, _ = data(50)
    valid = np.zeros(50, bool)
    valid[[3, 7, 11]] = True
    idx, dist = exact_search(queries[0], db, 5, valid)
    assert idx.shape == (5,) and dist.shape == (5,)
    assert set(idx[:3]) == {3, 7, 11}
    np.testing.assert_array_equal(idx[3:], -1)
    assert np.isinf(dist[3:]).all() and np.all(np.diff(dist[:3]) >= 0)


def test_exact_backend_incremental_equals_one_shot():
    db, queries, valid = data(3000)
    backend = ExactBackend(DIM, chunk=256)
    for part in np.array_split(db, 7):
        backend.add(part)
    assert len(backend) == 3000
    idx, _ = backend.search(queries, 8, valid)
    np.testing.assert_array_equal(idx, exact_search(queries, db, 8, valid)[0])


def test_agrees_with_select_candidates():
    retrieval = pytest.importorskip("c2f_jax.retrieval")
    db, queries, valid = data(400)
    ref_idx, ref_dist = retrieval.select_candidates(queries[0], db, 10, valid)
    idx, dist = exact_search(queries[0], db, 10, valid)
    np.testing.assert_array_equal(idx, np.asarray(ref_idx))
    np.testing.assert_allclose(dist, np.asarray(ref_dist), rtol=1e-4)


def test_bad_shapes_raise():
    db, queries, valid = data(20)
    with pytest.raises(ValueError, match="valid"):
        exact_search(queries, db, 3, valid[:5])
    with pytest.raises(ValueError, match="queries"):
        exact_search(queries[:, :5], db, 3, valid)
    with pytest.raises(ValueError, match="NaN"):
        ExactBackend(DIM).add(np.full((2, DIM), np.nan))
    with pytest.raises(ValueError, match="unknown retrieval backend"):
        make_backend("annoy", DIM)


@pytest.mark.parametrize(
    "kind,refine", [("flat", "flat"), ("hnsw", "flat"), ("ivfpq", "flat"), ("ivfpq", "sq8")]
)
def test_faiss_agrees_with_exact_and_excludes(kind, refine):
    pytest.importorskip("faiss")
    db, queries, _ = data(4000, n_q=10)
    backend = make_backend(
        f"faiss-{kind}", DIM, nlist=16, nprobe=16, pq_m=8, pq_bits=6, k_factor=8, refine=refine
    )
    backend.add(db)
    assert backend.trained and len(backend) == 4000
    np.testing.assert_array_equal(backend.search(db[:5], 3)[0][:, 0], np.arange(5))
    for valid in (np.arange(4000) < 3950, np.random.default_rng(1).random(4000) > 0.5):
        ref_idx, _ = exact_search(queries, db, 10, valid)
        idx, dist = backend.search(queries, 10, valid)
        assert valid[idx[idx >= 0]].all()
        agreement = np.mean([len(set(a) & set(r)) / 10 for a, r in zip(idx, ref_idx)])
        assert agreement >= (1.0 if kind == "flat" else 0.8)
        assert np.all(np.diff(dist, axis=1) >= -1e-5)


def test_faiss_pads_when_few_valid_and_buffers_before_training():
    pytest.importorskip("faiss")
    db, queries, _ = data(3000)
    backend = make_backend("faiss-ivfpq", DIM, nlist=16, pq_m=8, pq_bits=6, train_size=2000)
    backend.add(db[:1000])
    assert not backend.trained
    valid = np.arange(1000) < 900
    np.testing.assert_array_equal(
        backend.search(queries, 5, valid)[0], exact_search(queries, db[:1000], 5, valid)[0]
    )
    backend.add(db[1000:])
    assert backend.trained and len(backend) == 3000
    valid = np.zeros(3000, bool)
    valid[[10, 2500]] = True
    idx, dist = backend.search(queries[0], 5, valid)
    assert set(idx[:2]) == {10, 2500}
    np.testing.assert_array_equal(idx[2:], -1)
    assert np.isinf(dist[2:]).all()
    idx, _ = backend.search(queries, 5, np.zeros(3000, bool))
    np.testing.assert_array_equal(idx, -1)
