"""Where generated data (renders, caches, runs) lives: outside git."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """The project's cache folder (``$C2F_CACHE`` or ``~/.cache/c2f_jax``), created if missing."""
    path = Path(os.environ.get("C2F_CACHE", Path.home() / ".cache" / "c2f_jax")).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    return path
