"""Dataset loaders behind one explicit registry.

>>> seq = load("kitti", root="/data/kitti", sequence="00")   # doctest: +SKIP
>>> scan = seq[0]; scan.points.shape, seq.poses.shape        # doctest: +SKIP

Every loader returns a sequence (see :class:`SequenceLike`) of :class:`Scan` records.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from c2f_jax.datasets.base import Scan, ScanSequence, SequenceLike
from c2f_jax.datasets.errors import DatasetError, DatasetNotFoundError, DatasetWarning

REGISTRY: dict[str, str] = {
    "kitti": "c2f_jax.datasets.kitti:KittiOdometry",
    "kitti360": "c2f_jax.datasets.kitti360:Kitti360",
    "folder": "c2f_jax.datasets.folder:FolderSequence",
    "sim": "c2f_jax.sim.source:SimSequence",
}


class DatasetUnavailableError(ImportError):
    """A registered dataset whose implementing module or class cannot be imported."""


def available() -> list[str]:
    """Registered dataset names."""
    return sorted(REGISTRY)


def resolve(name: str) -> Callable[..., SequenceLike]:
    """The factory registered under ``name`` (imported on first use)."""
    if name not in REGISTRY:
        raise ValueError(f"unknown dataset {name!r}; available: {available()}")
    target = REGISTRY[name]
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise DatasetUnavailableError(
            f"dataset {name!r} needs {target}, but module {module_name} cannot be imported: {err}"
        ) from err
    factory = getattr(module, attr, None)
    if factory is None:
        raise DatasetUnavailableError(
            f"dataset {name!r} needs {target}, but {module_name} defines no {attr!r}"
        )
    return factory


def load(name: str, **kwargs) -> SequenceLike:
    """Build the dataset ``name`` (see :func:`available`) with the loader's keyword arguments."""
    return resolve(name)(**kwargs)


__all__ = [
    "REGISTRY",
    "DatasetError",
    "DatasetNotFoundError",
    "DatasetUnavailableError",
    "DatasetWarning",
    "Scan",
    "ScanSequence",
    "SequenceLike",
    "available",
    "load",
    "resolve",
]
