"""A long evaluation pass that survives being stopped: the journal of one run.

    journal = RunJournal(folder, key)           # key: what the run depends on (run_key)
    record = run_sequence(recognizer, sequence, journal=journal)   # resumes if it can

Every ``every_s`` seconds of the pass the journal saves what it has produced since the last
save: the database rows added since (one part of a map, :mod:`c2f_jax.maps`) and, after
them, the per-scan outputs so far (``state.pkl``, written beside and renamed over the old one,
so a process killed at any moment leaves the last complete save whole). A pass started again
with the same key reloads the parts, the outputs and the observers' state and goes on from the
next scan; a journal of another key is refused, naming its folder. The key does not cover the
code: after changing it, delete the journal. ``state.pkl`` is a pickle, a cache of this
machine's own runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import pickle
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from c2f_jax import maps
from c2f_jax.datasets.io import atomic_write_bytes

FORMAT = "c2f-jax-run-journal/1"
STATE = "state.pkl"


class JournalError(ValueError):
    """A journal that cannot be resumed by this run (the message names its folder)."""


def run_key(*parts: Any) -> str:
    """16 hex digits naming a run by what it depends on (JSON-able ``parts``: configs, the
    sequence's name and length, the weights' fingerprint)."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclasses.dataclass
class Progress:
    """What a pass has produced before scan ``next``: its ``results`` (a list),
    ``load_seconds`` ``[N]`` and ``seconds``, its wall time so far."""

    next: int
    results: list
    load_seconds: np.ndarray
    seconds: float = 0.0


class RunJournal:
    """The journal of one pass in ``folder`` (created on the first save)."""

    def __init__(self, folder: str | os.PathLike, key: str, every_s: float = 600.0):
        self.folder = Path(folder)
        self.key = key
        self.every_s = every_s
        self._parts: list[str] = []
        self._rows = 0  # database rows in the parts
        self._last = time.monotonic()

    def due(self) -> bool:
        """Whether ``every_s`` seconds have passed since the last save or restore."""
        return time.monotonic() - self._last >= self.every_s

    def restore(self, recognizer, observers: tuple = ()) -> Progress | None:
        """Fill the empty ``recognizer`` and ``observers`` from the last save; ``None`` (and
        nothing changed) without one. Starts the clock of :meth:`due`."""
        path = self.folder / STATE
        self._last = time.monotonic()
        if not path.is_file():
            return None
        for leftover in self.folder.glob(".*.tmp"):  # from a save killed midway
            leftover.unlink()
        try:
            with path.open("rb") as f:
                state = pickle.load(f)
        except (OSError, ValueError, pickle.UnpicklingError, EOFError, AttributeError) as err:
            raise JournalError(f"{path}: not a readable run journal ({err}); delete it") from err
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            raise JournalError(f"{path}: not a run journal of format {FORMAT!r}; delete it")
        if state["key"] != self.key:
            raise JournalError(
                f"{path}: the journal of another run (key {state['key']}, this run {self.key}); "
                f"delete {self.folder} or run with the settings it was made with"
            )
        if len(state["observers"]) != len(observers):
            raise JournalError(
                f"{path}: saved the state of {len(state['observers'])} observers, this run has "
                f"{len(observers)}"
            )
        self._parts, self._rows = list(state["parts"]), state["rows"]
        if self._parts:
            maps.fill_map(recognizer, [self.folder / name for name in self._parts])
        for observer, saved in zip(observers, state["observers"], strict=True):
            observer.restore_journal_state(saved)
        self._last = time.monotonic()
        progress = state["progress"]
        if len(recognizer) != progress.next:
            raise JournalError(
                f"{path}: its map parts hold {len(recognizer)} scans, its outputs {progress.next}"
            )
        return progress

    def save(self, recognizer, progress: Progress, observers: tuple = ()) -> None:
        """Save the rows added since the last save, then ``progress``."""
        self.folder.mkdir(parents=True, exist_ok=True)
        rows = len(recognizer)
        if rows > self._rows:
            name = f"rows-{self._rows:07d}-{rows:07d}.npz"
            maps.save_map(recognizer, self.folder / name, start=self._rows)
            self._parts.append(name)
            self._rows = rows
        state = {
            "format": FORMAT,
            "key": self.key,
            "parts": list(self._parts),
            "rows": self._rows,
            "progress": progress,
            "observers": [observer.journal_state() for observer in observers],
        }
        atomic_write_bytes(self.folder / STATE, pickle.dumps(state, pickle.HIGHEST_PROTOCOL))
        for stale in self.folder.glob("rows-*.npz"):
            if stale.name not in self._parts:
                stale.unlink()
        self._last = time.monotonic()

    def clear(self) -> None:
        """Delete the journal (the run's results are written), and its parent folder if that is
        left empty."""
        shutil.rmtree(self.folder, ignore_errors=True)
        with contextlib.suppress(OSError):
            self.folder.parent.rmdir()
        self._parts, self._rows = [], 0
