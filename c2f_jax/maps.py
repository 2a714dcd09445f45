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
the previous map whole. A map may also be saved in parts (``save_map(..., start=n)``: the rows
from ``n`` on) and loaded from the list of them, as a resumable evaluation journals its
database (:mod:`c2f_jax.run_journal`). After loading, ``process`` appends the new scans after
the map's rows (their indices continue from ``len(map)``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Sequence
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


def save_map(recognizer: PlaceRecognizer, path: str | os.PathLike, start: int = 0) -> Path:
    """Write the database of ``recognizer`` to ``path``: its scans ``[start, len(recognizer))``
    (``start > 0``: one part of a map whose earlier rows are in other files, :func:`load_map`)."""
    path = Path(path)
    store = recognizer._store
    if store.data is None:
        raise MapError(f"{path}: the recognizer holds no scans; add some before saving a map")
    if not 0 <= start < store.size:
        raise MapError(f"{path}: no scans from row {start} (the recognizer holds {store.size})")
    arrays, dtypes = {}, {}
    for key, rows in store.data.items():
        leaves = jax.tree.leaves(rows)
        for name, leaf in zip(_leaf_names(key, len(leaves)), leaves, strict=True):
            array = np.asarray(leaf[start : store.size])
            dtypes[name] = str(array.dtype)
            arrays[name] = _to_file(array)
    meta = {
        "format": FORMAT,
        "start": start,
        "size": store.size - start,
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


def _read(path: Path, meta_only: bool = False) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The record and (unless ``meta_only``) the arrays of one map file, checked."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such map file")
    try:
        with np.load(path, allow_pickle=False) as data:
            names = ["meta"] if meta_only else data.files
            arrays = {name: data[name] for name in names}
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


def _read_parts(paths: list[Path]) -> tuple[Path, dict[str, Any], dict[str, np.ndarray]]:
    """One map from consecutive parts (each saved from the row where the previous one ends):
    the first part's path and record, and the parts' rows concatenated."""
    first, meta, arrays = paths[0], *_read(paths[0])
    if meta.get("start", 0) != 0:
        raise MapError(
            f"{first}: a map part from row {meta['start']}; load the parts before it too"
        )
    parts = [arrays]
    for path in paths[1:]:
        part_meta, part = _read(path)
        expected = meta["size"]
        if part_meta.get("start", 0) != expected:
            raise MapError(
                f"{path}: a map part from row {part_meta.get('start', 0)}, but the parts before "
                f"it end at row {expected}"
            )
        same = ("model", "params", "recognizer", "dtypes")
        if any(part_meta[key] != meta[key] for key in same) or set(part) != set(arrays):
            raise MapError(f"{path}: a part of another map than {first} (weights or config differ)")
        meta = {**meta, "size": expected + part_meta["size"]}
        parts.append(part)
    if len(parts) > 1:
        arrays = {name: np.concatenate([p[name] for p in parts]) for name in arrays}
    return first, meta, arrays


def load_map(
    path: str | os.PathLike | Sequence[str | os.PathLike],
    network,
    params,
    config: RecognizerConfig | None = None,
) -> PlaceRecognizer:
    """A :class:`~c2f_jax.pipeline.PlaceRecognizer` of ``network`` / ``params`` holding the map
    at ``path`` (or in the consecutive parts ``[path, ...]``); ``config``: the saved recognizer
    config if ``None``."""
    from c2f_jax.pipeline import PlaceRecognizer

    paths = _as_paths(path)
    if config is None:
        config = _config(paths[0], _read(paths[0], meta_only=True)[0]["recognizer"])
    return fill_map(PlaceRecognizer(network, params, config), paths)


def _as_paths(path) -> list[Path]:
    paths = [Path(path)] if isinstance(path, str | os.PathLike) else [Path(p) for p in path]
    if not paths:
        raise MapError("no map file given")
    return paths


def fill_map(
    recognizer: PlaceRecognizer, path: str | os.PathLike | Sequence[str | os.PathLike]
) -> PlaceRecognizer:
    """Fill the empty ``recognizer`` with the map at ``path`` (or its consecutive parts);
    returns it. Refuses, naming the file, a map of other weights or keys this config lacks."""
    paths = _as_paths(path)
    path, meta, arrays = _read_parts(paths)
    if len(recognizer):
        raise MapError(f"{path}: the recognizer already holds {len(recognizer)} scans")
    network_name = recognizer.model_config.name
    if meta["model"] != network_name:
        raise MapError(f"{path}: built with model config {meta['model']!r}, not {network_name!r}")
    fingerprint = params_fingerprint(recognizer.params)
    if meta["params"] != fingerprint:
        raise MapError(
            f"{path}: built with other weights (fingerprint {meta['params']}, these "
            f"{fingerprint}); rebuild the map with these weights"
        )
    config = recognizer.config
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
