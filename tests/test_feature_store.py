"""Feature store: round trip, readers vs writer, crash mid-append (injected and SIGKILL)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("zarr")

from c2f_jax.feature_store import FeatureStore, FeatureStoreError  # noqa: E402

SHAPE = (4, 4, 8)


def scan(i: int) -> np.ndarray:
    """The deterministic feature of scan ``i``: sparse, non-negative (like ReLU outputs)."""
    x = np.random.default_rng(i).standard_normal(SHAPE).astype(np.float32)
    return np.maximum(x, 0.0)


@pytest.mark.parametrize("dtype,tol", [("float32", 0.0), ("float16", 2e-3), ("bfloat16", 1e-2)])
def test_round_trip_and_reopen(tmp_path, dtype, tol):
    feats = np.stack([scan(i) for i in range(6)])
    with FeatureStore.create(tmp_path / "s", SHAPE, dtype=dtype) as store:
        np.testing.assert_array_equal(store.append(feats[:4]), [0, 1, 2, 3])
        np.testing.assert_array_equal(store.append(feats[4]), [4])
        store.append(feats[5])
        assert len(store) == 6
    reader = FeatureStore.open(tmp_path / "s")
    assert len(reader) == 6 and reader.feature_shape == SHAPE and reader.dtype == dtype
    ids = np.array([5, 0, 3, 3])
    got = reader.read(ids)
    assert got.dtype == np.float32 and got.shape == (4, *SHAPE)
    np.testing.assert_allclose(got, feats[ids], rtol=tol, atol=tol)
    np.testing.assert_allclose(reader[2], feats[2], rtol=tol, atol=tol)
    assert 0 < reader.nbytes_on_disk() < feats.nbytes * (1.5 if dtype == "float32" else 1.0)


def test_reader_sees_only_commits_and_single_writer(tmp_path):
    writer = FeatureStore.create(tmp_path / "s", SHAPE)
    writer.append(scan(0))
    reader = FeatureStore.open(tmp_path / "s")
    writer.append(scan(1))
    assert len(reader) == 1
    with pytest.raises(IndexError, match="not committed"):
        reader.read([1])
    assert reader.refresh() == 2
    with pytest.raises(FeatureStoreError, match="another process"):
        FeatureStore.open(tmp_path / "s", mode="a")
    with pytest.raises(FeatureStoreError, match="read-only"):
        reader.append(scan(2))
    writer.close()
    FeatureStore.open(tmp_path / "s", mode="a").close()


def test_bad_input_and_missing_store(tmp_path):
    with pytest.raises(FileNotFoundError, match="no feature store"):
        FeatureStore.open(tmp_path / "nothing")
    store = FeatureStore.create(tmp_path / "s", SHAPE)
    with pytest.raises(ValueError, match="features must be"):
        store.append(np.zeros((2, 4, 4, 7)))
    with pytest.raises(ValueError, match="NaN"):
        store.append(np.full(SHAPE, np.nan))
    with pytest.raises(FileExistsError):
        FeatureStore.create(tmp_path / "s", SHAPE)
    (tmp_path / "s" / "committed.json").write_text("{garbage")
    with pytest.raises(FeatureStoreError, match="committed.json"):
        FeatureStore.open(tmp_path / "s")


def test_exception_between_write_and_commit_loses_only_that_scan(tmp_path, monkeypatch):
    store = FeatureStore.create(tmp_path / "s", SHAPE, dtype="float32")
    store.append(np.stack([scan(i) for i in range(3)]))
    real_commit = FeatureStore._commit

    def crash(self, count):
        raise RuntimeError("power cut")

    monkeypatch.setattr(FeatureStore, "_commit", crash)
    with pytest.raises(RuntimeError, match="power cut"):
        store.append(np.stack([scan(3), scan(4)]))
    assert (tmp_path / "s" / "features" / "3.0.0.0").exists()
    store.close()
    monkeypatch.setattr(FeatureStore, "_commit", real_commit)

    reopened = FeatureStore.open(tmp_path / "s", mode="a")
    assert len(reopened) == 3
    assert not (tmp_path / "s" / "features" / "3.0.0.0").exists()
    np.testing.assert_array_equal(reopened.read([0, 1, 2]), np.stack([scan(i) for i in range(3)]))
    np.testing.assert_array_equal(reopened.append(scan(3)), [3])
    np.testing.assert_array_equal(reopened[3], scan(3))


WRITER = """
import sys
import numpy as np
sys.path.insert(0, {root!r})
from tests.test_feature_store import scan, SHAPE
from c2f_jax.feature_store import FeatureStore
store = FeatureStore.create({path!r}, SHAPE, dtype="float32")
i = 0
while True:
    store.append(scan(i))
    i += 1
    if i == 5:
        print("ready", flush=True)
"""


def test_sigkill_mid_append_keeps_every_committed_scan(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = str(tmp_path / "s")
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER.format(root=root, path=path)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    store = FeatureStore.open(path, mode="a")
    n = len(store)
    assert n >= 5
    np.testing.assert_array_equal(store.read(np.arange(n)), np.stack([scan(i) for i in range(n)]))
    np.testing.assert_array_equal(store.append(scan(n)), [n])
    np.testing.assert_array_equal(store[n], scan(n))
