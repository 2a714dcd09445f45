"""All checkpoint I/O: orbax managers for training runs, npz export/import of shipped weights.

Training state is a plain pytree (``{"step", "params", "opt_state", "rng"}``); orbax writes each
step to a temporary folder and renames it when complete, so a process killed mid-save leaves the
previous steps intact and the half-written one is ignored (and cleaned) on restart.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from c2f_jax.config import ModelConfig

PRETRAINED_ROOT = Path(__file__).resolve().parent.parent / "pretrained"
PARAMS_FILE = "params.npz"
CONFIG_FILE = "model_config.json"


class CheckpointMismatchError(ValueError):
    """A checkpoint does not fit the configuration it is restored under."""


class Checkpointer:
    """Periodic saves (``<dir>/latest``) plus the best-by-validation one (``<dir>/best``).

    Use as a context manager; ``close()`` waits for pending asynchronous saves.
    """

    def __init__(self, directory: str | Path, max_to_keep: int = 2, best_mode: str = "max"):
        self.directory = Path(directory).resolve()
        if best_mode not in ("max", "min"):
            raise ValueError(f"best_mode must be 'max' or 'min', got {best_mode!r}")
        self.best_mode = best_mode
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=True, cleanup_tmp_directories=True
        )
        self._latest = ocp.CheckpointManager(self.directory / "latest", options=opts)
        best_opts = ocp.CheckpointManagerOptions(
            max_to_keep=1, create=True, cleanup_tmp_directories=True
        )
        self._best = ocp.CheckpointManager(self.directory / "best", options=best_opts)
        self._best_record = self.directory / "best.json"

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def latest_step(self) -> int | None:
        return self._latest.latest_step()

    def best(self) -> tuple[int | None, float | None]:
        """``(step, value)`` of the best checkpoint so far, ``(None, None)`` if none."""
        if not self._best_record.exists() or self._best.latest_step() is None:
            return None, None
        record = json.loads(self._best_record.read_text())
        return int(record["step"]), float(record["value"])

    def is_better(self, value: float) -> bool:
        if not np.isfinite(value):
            return False
        _, best = self.best()
        if best is None:
            return True
        return value > best if self.best_mode == "max" else value < best

    def save(self, step: int, state: Any, force: bool = False) -> bool:
        """Periodic save of ``state`` at ``step`` (asynchronous)."""
        return self._latest.save(step, args=ocp.args.StandardSave(state), force=force)

    def save_best(self, step: int, state: Any, value: float) -> bool:
        """Save ``state`` as the best one if ``value`` beats the record; returns whether it did."""
        if not self.is_better(value):
            return False
        self._best.save(step, args=ocp.args.StandardSave(state), force=True)
        self._best.wait_until_finished()
        tmp = self._best_record.with_suffix(".tmp")
        tmp.write_text(json.dumps({"step": int(step), "value": float(value)}))
        tmp.replace(self._best_record)
        return True

    def restore(self, abstract_state: Any, step: int | None = None, which: str = "latest") -> Any:
        """Restore into the structure of ``abstract_state`` (e.g. from ``jax.eval_shape``)."""
        mgr = self._latest if which == "latest" else self._best
        step = mgr.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"{mgr.directory}: no complete checkpoint to restore")
        try:
            return mgr.restore(step, args=ocp.args.StandardRestore(abstract_state))
        except (ValueError, KeyError, TypeError) as err:
            raise CheckpointMismatchError(
                f"{mgr.directory}/{step}: checkpoint does not match the configured model/optimizer "
                f"({type(err).__name__}: {err})"
            ) from err

    def wait(self) -> None:
        self._latest.wait_until_finished()
        self._best.wait_until_finished()

    def close(self) -> None:
        self._latest.close()
        self._best.close()


def _tupleize(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tupleize(v) for v in value)
    return value


def dataclass_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a (nested) frozen config dataclass from its ``dataclasses.asdict`` form."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            kwargs[name] = dataclass_from_dict(hint, value)
        else:
            kwargs[name] = _tupleize(value)
    return cls(**kwargs)


def model_config_to_dict(config: ModelConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def model_config_from_dict(data: dict[str, Any]) -> ModelConfig:
    return dataclass_from_dict(ModelConfig, data)


def _leaf_key(path) -> str:
    return jax.tree_util.keystr(path, simple=True, separator="/")


def save_params_npz(params: Any, path: str | Path, dtype: str | None = None) -> None:
    """Write a params pytree to one ``.npz`` keyed by the ``/``-joined tree path.

    ``dtype`` (e.g. ``"float16"``) stores floating arrays narrower; loading casts them back.
    """
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    arrays = {_leaf_key(p): np.asarray(v) for p, v in leaves}
    if dtype is not None:
        arrays = {
            k: v.astype(dtype) if np.issubdtype(v.dtype, np.floating) else v
            for k, v in arrays.items()
        }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def load_params_npz(path: str | Path, abstract_params: Any) -> Any:
    """Fill the structure of ``abstract_params`` with the arrays stored in ``path``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such parameter file")
    with np.load(path) as data:
        stored = {k: data[k] for k in data.files}
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract_params)
    expected = {_leaf_key(p) for p, _ in leaves}
    if expected != set(stored):
        missing, extra = sorted(expected - set(stored)), sorted(set(stored) - expected)
        raise CheckpointMismatchError(
            f"{path}: parameters do not match the model (missing {missing[:5]}, unexpected {extra[:5]})"
        )
    out = []
    for p, leaf in leaves:
        array = stored[_leaf_key(p)]
        if tuple(array.shape) != tuple(leaf.shape):
            raise CheckpointMismatchError(
                f"{path}: {_leaf_key(p)} has shape {array.shape}, the model expects {leaf.shape}"
            )
        out.append(jax.numpy.asarray(array, dtype=leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, [v for v in out])


def export_pretrained(
    directory: str | Path,
    config: ModelConfig,
    params: Any,
    meta: dict[str, Any] | None = None,
    dtype: str | None = None,
) -> Path:
    """Write ``params.npz`` + ``model_config.json`` (+ ``meta`` under ``"training"``) to ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_params_npz(params, directory / PARAMS_FILE, dtype)
    record = {"model": model_config_to_dict(config), "training": meta or {}}
    (directory / CONFIG_FILE).write_text(json.dumps(record, indent=2, default=str))
    return directory


def pretrained_dir(name: str | Path, root: str | Path | None = None) -> Path:
    """The folder of the weights called ``name``: ``name`` itself if it is a folder, else
    ``<root>/<name>`` (default root: the shipped ``c2f_jax/pretrained/``)."""
    return Path(name) if Path(name).is_dir() else Path(root or PRETRAINED_ROOT) / name


def load_pretrained(name: str = "small", root: str | Path | None = None) -> tuple[ModelConfig, Any]:
    """The shipped weights called ``name``: ``(ModelConfig, params)``.

    Reads ``c2f_jax/pretrained/<name>/`` (or ``<root>/<name>``; ``name`` may also be a folder path).
    """
    from c2f_jax.model import Network

    directory = pretrained_dir(name, root)
    config_path = directory / CONFIG_FILE
    if not config_path.exists():
        available = sorted(p.name for p in Path(root or PRETRAINED_ROOT).glob("*") if p.is_dir())
        raise FileNotFoundError(
            f"{config_path}: no pretrained weights called {name!r} (available: {available})"
        )
    try:
        record = json.loads(config_path.read_text())
        config = model_config_from_dict(record["model"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{config_path}: malformed model config ({err})") from err
    abstract = jax.eval_shape(Network(config).init, jax.random.key(0))
    params = load_params_npz(directory / PARAMS_FILE, abstract)
    return config, params
