"""On-disk store of database BEV features ``[h, w, C]`` (zarr; the optional ``fleet`` extra).

Layout of a store folder::

    features/        zarr v3 array [capacity, h, w, C], one compressed chunk (file) per scan
    committed.json   {"count": n}: scans 0 .. n-1 are complete; readers trust nothing beyond

Appending scan ``n`` writes its chunk file (zarr writes a temporary file and renames it), makes
it durable, then atomically replaces ``committed.json`` with ``n + 1``. A crash at any point
loses at most the scan being appended: its chunk is either absent or beyond the committed
count and gets overwritten by the next append. The array metadata is written once, at
creation, and never rewritten. Reads are lazy: only the chunks of the requested scans are read
from disk and decompressed, so verification of K candidates touches K files.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from pathlib import Path
from typing import Literal

import ml_dtypes
import numpy as np

FORMAT = "c2f-feature-store/1"
FEATURES = "features"
COMMITTED = "committed.json"
LOCK = ".writer.lock"
DTYPES = {"float32": np.float32, "float16": np.float16, "bfloat16": ml_dtypes.bfloat16}
StoreDtype = Literal["float32", "float16", "bfloat16"]


class FeatureStoreError(ValueError):
    """A store folder that is missing parts or holds something unexpected."""


def _zarr():
    try:
        import zarr
    except ImportError as err:
        raise ImportError(
            "the feature store needs the optional extra: pip install 'c2f-jax[fleet]'"
        ) from err
    return zarr


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_count(folder: Path, count: int, durable: bool) -> None:
    tmp = folder / f".{COMMITTED}.tmp"
    with open(tmp, "w") as f:
        json.dump({"format": FORMAT, "count": count}, f)
        f.flush()
        if durable:
            os.fsync(f.fileno())
    os.replace(tmp, folder / COMMITTED)
    if durable:
        _fsync_path(folder)


def _read_count(folder: Path) -> int:
    path = folder / COMMITTED
    try:
        record = json.loads(path.read_text())
        count = int(record["count"])
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path}: no committed count; is {folder} a feature store?"
        ) from None
    except (ValueError, KeyError, TypeError) as err:
        raise FeatureStoreError(f"{path}: unreadable commit record ({err})") from None
    if record.get("format") != FORMAT or count < 0:
        raise FeatureStoreError(f"{path}: not a {FORMAT} commit record: {record}")
    return count


class FeatureStore:
    """Append-only store of ``[h, w, C]`` features; use :meth:`create` or :meth:`open`.

    ``append`` needs a store opened for writing (one writer at a time, enforced by a lock);
    any number of readers may ``open(path)`` and call :meth:`refresh` to see new commits.
    """

    def __init__(self, folder: Path, array, writable: bool, durable: bool, lock_fd: int | None):
        self.folder = folder
        self._array = array
        self._writable = writable
        self._durable = durable
        self._lock_fd = lock_fd
        attrs = dict(array.attrs)
        self.feature_shape: tuple[int, int, int] = tuple(attrs["feature_shape"])
        self.dtype: StoreDtype = attrs["dtype"]
        self.capacity: int = array.shape[0]
        self._count = _read_count(folder)

    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        feature_shape: tuple[int, int, int],
        dtype: StoreDtype = "bfloat16",
        clevel: int = 3,
        capacity: int = 2**24,
        durable: bool = True,
    ) -> FeatureStore:
        """A new, empty store at ``path`` (which must not hold one already), open for writing.

        ``dtype``: precision on disk (reads return float32); chunks are blosc-zstd compressed
        with bit-shuffle at level ``clevel``. ``durable``: fsync each scan before committing it.
        """
        zarr = _zarr()
        from zarr.codecs import BloscCodec

        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        if len(feature_shape) != 3 or min(feature_shape) < 1:
            raise ValueError(
                f"feature_shape must be (h, w, C) of positive ints, got {feature_shape}"
            )
        folder = Path(path)
        if (folder / COMMITTED).exists() or (folder / FEATURES).exists():
            raise FileExistsError(f"{folder}: a feature store already exists here")
        folder.mkdir(parents=True, exist_ok=True)
        raw = np.dtype(np.uint16) if dtype == "bfloat16" else np.dtype(DTYPES[dtype])
        zarr.create_array(
            store=str(folder / FEATURES),
            shape=(capacity, *feature_shape),
            chunks=(1, *feature_shape),
            dtype=raw,
            compressors=BloscCodec(
                cname="zstd", clevel=clevel, shuffle="bitshuffle", typesize=raw.itemsize
            ),
            fill_value=0,
            chunk_key_encoding={"name": "v2", "separator": "."},
            attributes={"format": FORMAT, "feature_shape": list(feature_shape), "dtype": dtype},
            zarr_format=3,
        )
        _write_count(folder, 0, durable)
        return cls.open(folder, mode="a", durable=durable)

    @classmethod
    def open(
        cls, path: str | os.PathLike, mode: Literal["r", "a"] = "r", durable: bool = True
    ) -> FeatureStore:
        """Open an existing store for reading (``"r"``) or appending (``"a"``)."""
        zarr = _zarr()
        folder = Path(path)
        if not (folder / FEATURES / "zarr.json").exists():
            raise FileNotFoundError(
                f"{folder}: no feature store here (missing {FEATURES}/zarr.json)"
            )
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        lock_fd = None
        if mode == "a":
            lock_fd = os.open(folder / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(lock_fd)
                raise FeatureStoreError(
                    f"{folder}: another process is appending to this store"
                ) from None
        array = zarr.open_array(str(folder / FEATURES), mode="r+" if mode == "a" else "r")
        if array.attrs.get("format") != FORMAT:
            raise FeatureStoreError(f"{folder / FEATURES}: not a {FORMAT} array")
        store = cls(folder, array, mode == "a", durable, lock_fd)
        if mode == "a":
            store._drop_uncommitted()
        return store

    def _chunk_path(self, i: int) -> Path:
        return self.folder / FEATURES / f"{i}.0.0.0"

    def _drop_uncommitted(self) -> None:
        """Remove what a crashed append may have left: the next chunk and temporary files."""
        self._chunk_path(self._count).unlink(missing_ok=True)
        for entry in os.scandir(self.folder / FEATURES):
            if entry.name.endswith(".partial"):
                os.unlink(entry.path)

    def __len__(self) -> int:
        return self._count

    def refresh(self) -> int:
        """Re-read the committed count (readers: see scans appended since opening)."""
        self._count = _read_count(self.folder)
        return self._count

    def append(self, features: np.ndarray) -> np.ndarray:
        """Append ``[h, w, C]`` or ``[B, h, w, C]`` features, committing one scan at a time.

        Returns the ids ``[B]`` given to them.
        """
        if not self._writable:
            raise FeatureStoreError(
                f"{self.folder}: opened read-only; use FeatureStore.open(path, 'a')"
            )
        feats = np.asarray(features)
        feats = feats[None] if feats.ndim == 3 else feats
        if feats.ndim != 4 or feats.shape[1:] != self.feature_shape:
            raise ValueError(
                f"features must be [B, *{self.feature_shape}], got shape {np.shape(features)}"
            )
        if not np.isfinite(feats).all():
            raise ValueError("features contain NaN or inf")
        if self._count + feats.shape[0] > self.capacity:
            raise FeatureStoreError(f"{self.folder}: capacity {self.capacity} scans exceeded")
        first = self._count
        for feat in feats:
            self._write_scan(self._count, feat)
            self._commit(self._count + 1)
        return np.arange(first, self._count)

    def _write_scan(self, i: int, feat: np.ndarray) -> None:
        cast = feat.astype(DTYPES[self.dtype])
        self._array[i] = cast.view(np.uint16) if self.dtype == "bfloat16" else cast
        if self._durable and self._chunk_path(i).exists():
            _fsync_path(self._chunk_path(i))

    def _commit(self, count: int) -> None:
        _write_count(self.folder, count, self._durable)
        self._count = count

    def read(self, ids: np.ndarray) -> np.ndarray:
        """Features ``[K, h, w, C]`` float32 of committed scans ``ids [K]``."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        bad = ids[(ids < 0) | (ids >= self._count)]
        if bad.size:
            raise IndexError(
                f"{self.folder}: scan ids {bad[:5].tolist()} not committed (have {self._count})"
            )
        raw = np.empty((ids.size, *self.feature_shape), self._array.dtype)
        for row, i in enumerate(ids.tolist()):
            raw[row] = self._array[i]
        return (raw.view(ml_dtypes.bfloat16) if self.dtype == "bfloat16" else raw).astype(
            np.float32
        )

    def __getitem__(self, i: int) -> np.ndarray:
        return self.read(np.array([i]))[0]

    def nbytes_on_disk(self) -> int:
        """Bytes of the committed scans' chunk files (absent all-zero chunks count 0)."""
        return sum(
            p.stat().st_size for i in range(self._count) if (p := self._chunk_path(i)).exists()
        )

    def close(self) -> None:
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None
        self._writable = False

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def bytes_per_scan_in_memory(feature_shape: tuple[int, int, int]) -> dict[str, int]:
    """Bytes one ``[h, w, C]`` feature takes in memory as float32 and as bfloat16."""
    cells = int(np.prod(feature_shape))
    return {"float32": 4 * cells, "bfloat16": 2 * cells}
