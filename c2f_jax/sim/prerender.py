"""Render a simulated sequence's missing scans into its disk cache, in parallel processes.

``prerender("00", seed=0)`` before an evaluation fills the cache that ``datasets.load("sim",
trajectory="00", seed=0, cache=True)`` reads; child ``k`` of ``n`` (``python -m
c2f_jax.sim.prerender``) renders the missing ones of scans ``k, k + n, ...``, the same bytes the
sequence would render itself.
"""

from __future__ import annotations

import sys
from pathlib import Path

from c2f_jax.sim.source import SimSequence, scan_path
from c2f_jax.subprocesses import run_modules, worker_count


def missing_scans(seq: SimSequence) -> list[int]:
    """Indices of ``seq`` whose render is not in its disk cache yet (all, without a cache)."""
    if seq.cache_root is None:
        return list(range(len(seq)))
    root, name = seq.cache_root, seq.sequence_id
    return [i for i, frame in enumerate(seq.frames) if not scan_path(root, name, frame).is_file()]


def prerender(
    trajectory: str,
    seed: int = 0,
    sensor: str = "hdl64",
    stride: int = 1,
    limit: int | None = None,
    cache: bool | str | Path = True,
    workers: int = 0,
    min_scans: int = 100,
) -> int:
    """Render the missing scans of ``SimSequence(trajectory, seed, sensor, stride, limit,
    cache=cache)`` in ``workers`` child processes (0: one per core), at least ``min_scans``
    scans each; returns how many were rendered (0 when too few were missing for two
    processes: the sequence renders those itself when read)."""
    if worker_count(workers, 2) < 2:  # one process: nothing to gain
        return 0
    seq = SimSequence(trajectory, seed, sensor, stride, limit, cache=cache)
    if seq.cache_root is None:
        raise ValueError(f"{seq.name}: prerender needs a disk cache (cache=True or a folder)")
    missing = missing_scans(seq)
    count = worker_count(workers, len(missing) // max(1, min_scans))
    if count < 2:
        return 0
    args = [str(seq.cache_root), trajectory, str(seed), sensor, str(stride), str(limit or 0)]
    jobs = [
        (f"rendering {seq.name} part {k}", ["c2f_jax.sim.prerender", *args, str(k), str(count)])
        for k in range(count)
    ]
    run_modules(jobs, count, f"render {seq.name} ({count} processes)")
    return len(missing)


def _render_part(root, trajectory, seed, sensor, stride, limit, part, parts) -> None:
    seq = SimSequence(trajectory, int(seed), sensor, int(stride), int(limit) or None, cache=root)
    for i in range(int(part), len(seq), int(parts)):
        if not scan_path(seq.cache_root, seq.sequence_id, seq.frames[i]).is_file():
            seq[i]


if __name__ == "__main__":  # a child of prerender
    _render_part(*sys.argv[1:])
