"""A recognizer's database in one file: build a map on one drive, recognise places on the next.

    recognizer.save("town.npz")                                  # every scan added so far
    recognizer = PlaceRecognizer.load("town.npz", net, params)   # its config, or pass one
    result = recognizer.query(scan, exclude=0)                   # localise against the map

The file (``.npz``) holds each scan's database keys as the recognizer keeps them (descriptor
``[D]``, verify-ready overlap entry, and, as the config needs them, structure image, Scan
Context, summed-turn descriptor), the recognizer config and a fingerprint of the weights.
Loading refuses, naming the file, a map built with other weights or another model config, and
a config that needs keys the map does not hold; keys it does not need are dropped. Saving
writes a temporary file beside the target and renames it, so a process killed mid-save leaves
the previous map whole. After loading, ``process`` appends the new scans after the map's rows
(their indices continue from ``len(map)``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig

FORMAT = "c2f-jax-map/1"
_META_KEYS = ("size", "model", "params", "recognizer", "dtypes")
# recognizer config fields added since the format's first version, with the value that gives
# back the recognizer of a map saved before them; the others take their defaults: those acting
# after the ranking (pose_yaws, nearest_scans, nearest_steps) give an old map the closures'
# relative pose and the nearest scan of the matched place too
_ADDED_FIELDS = {"select_context_extra": 0}


class MapError(ValueError):
    """A map file that cannot be used with the given weights or config (the message names it)."""


def params_fingerprint(params: Any) -> str:
    """16 hex digits identifying a parameter pytree (its paths, shapes, dtypes and values)."""
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        array = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{jax.tree_util.keystr(path)}:{array.shape}:{array.dtype}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()[:16]


def _leaf_names(key: str, count: int) -> list[str]:
    return [f"db/{key}/{i}" for i in range(count)]


def _to_file(array: np.ndarray) -> np.ndarray:
    """Arrays numpy cannot name (bfloat16) are stored as their unsigned-integer bits."""
    if array.dtype.kind == "V":
        return array.view(np.dtype(f"uint{8 * array.dtype.itemsize}"))
    return array


def save_map(recognizer: PlaceRecognizer, path: str | os.PathLike) -> Path:
    """Write the database of ``recognizer`` (all ``len(recognizer)`` scans) to ``path``."""
    path = Path(path)
    store = recognizer._store
    if store.data is None:
        raise MapError(f"{path}: the recognizer holds no scans; add some before saving a map")
    arrays, dtypes = {}, {}
    for key, rows in store.data.items():
        leaves = jax.tree.leaves(rows)
        for name, leaf in zip(_leaf_names(key, len(leaves)), leaves, strict=True):
            array = np.asarray(leaf[: store.size])
            dtypes[name] = str(array.dtype)
            arrays[name] = _to_file(array)
    meta = {
        "format": FORMAT,
        "size": store.size,
        "model": recognizer.model_config.name,
        "params": params_fingerprint(recognizer.params),
        "recognizer": dataclasses.asdict(recognizer.config),
        "dtypes": dtypes,
    }
    arrays["meta"] = np.asarray(json.dumps(meta))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _read(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such map file")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        meta = json.loads(str(arrays.pop("meta")))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as err:
        raise MapError(f"{path}: not a readable c2f-jax map ({type(err).__name__}: {err})") from err
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise MapError(f"{path}: map format {found!r}, this version reads {FORMAT!r}")
    lacking = [key for key in _META_KEYS if key not in meta]
    if lacking or any(not name.startswith("db/") for name in arrays):
        raise MapError(
            f"{path}: a damaged map (its record lacks {lacking} or it holds other arrays)"
        )
    return meta, arrays


def _config(path: Path, saved: dict[str, Any]) -> RecognizerConfig:
    from c2f_jax.pipeline import RecognizerConfig

    known = {f.name for f in dataclasses.fields(RecognizerConfig)}
    unknown = sorted(set(saved) - known)
    if unknown:
        raise MapError(f"{path}: recognizer config fields this version does not know: {unknown}")
    try:
        return RecognizerConfig(**{**_ADDED_FIELDS, **saved})
    except (TypeError, ValueError) as err:
        raise MapError(f"{path}: its recognizer config is not valid: {err}") from err


def _template(recognizer: PlaceRecognizer) -> dict[str, Any]:
    """The database keys an empty ``recognizer`` stores per scan, as its buffers after a dummy
    scan is added (the caller's ``restore`` then replaces them)."""
    recognizer.add(np.zeros((1, 3), np.float32))
    return recognizer._store.data


def load_map(
    path: str | os.PathLike, network, params, config: RecognizerConfig | None = None
) -> PlaceRecognizer:
    """A :class:`~c2f_jax.pipeline.PlaceRecognizer` of ``network`` / ``params`` holding the map
    at ``path``; ``config``: the saved recognizer config if ``None``."""
    from c2f_jax.pipeline import PlaceRecognizer

    path = Path(path)
    meta, arrays = _read(path)
    if meta["model"] != network.config.name:
        raise MapError(
            f"{path}: built with model config {meta['model']!r}, not {network.config.name!r}"
        )
    fingerprint = params_fingerprint(params)
    if meta["params"] != fingerprint:
        raise MapError(
            f"{path}: built with other weights (fingerprint {meta['params']}, these "
            f"{fingerprint}); rebuild the map with these weights"
        )
    config = _config(path, meta["recognizer"]) if config is None else config
    recognizer = PlaceRecognizer(network, params, config)
    templates = _template(recognizer)
    built = _differences(meta["recognizer"], config)
    saved = {name.split("/")[1] for name in arrays}
    missing = sorted(set(templates) - saved)
    if missing:
        raise MapError(
            f"{path}: the map holds no {', '.join(map(repr, missing))} per scan, which this "
            f"config needs (built with {built}); rebuild it with this config"
        )
    size, rows = int(meta["size"]), {}
    for key, template in templates.items():
        wanted = [(np.dtype(t.dtype), t.shape[1:]) for t in jax.tree.leaves(template)]
        names = _leaf_names(key, sum(n.split("/")[1] == key for n in arrays))
        stored = [
            (np.dtype(meta["dtypes"].get(n, "V")), arrays[n].shape[1:] if n in arrays else None)
            for n in names
        ]
        if stored != wanted:
            raise MapError(
                f"{path}: {key!r} is stored per scan as {_describe(stored)}, this config stores "
                f"{_describe(wanted)} (built with {built}); rebuild it with this config"
            )
        if any(arrays[n].shape[0] != size for n in names):
            raise MapError(f"{path}: {key!r} does not have the map's {size} rows")
        leaves = [jnp.asarray(arrays[n].view(d)) for n, (d, _) in zip(names, wanted, strict=True)]
        rows[key] = jax.tree.unflatten(jax.tree.structure(template), leaves)
    recognizer._store.restore(rows, size)
    return recognizer


def _describe(leaves: list[tuple[np.dtype, tuple[int, ...] | None]]) -> str:
    return ", ".join(f"{dtype}{'?' if shape is None else list(shape)}" for dtype, shape in leaves)


def _differences(saved: dict[str, Any], config: RecognizerConfig) -> str:
    now = dataclasses.asdict(config)
    changed = [f"{k}={saved[k]!r}" for k in saved if k in now and _norm(saved[k]) != _norm(now[k])]
    return ", ".join(changed) or "the same config"


def _norm(value):
    return tuple(value) if isinstance(value, list | tuple) else value
