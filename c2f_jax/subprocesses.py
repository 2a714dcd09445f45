"""Run ``python -m <module> <args>`` jobs in parallel child processes (renders, caches).

Children are fresh interpreters, so a caller's script needs no ``__main__`` guard, and they run
JAX on the CPU (``JAX_PLATFORMS=cpu``): on a GPU machine they never claim its memory.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import time

from tqdm import tqdm


def worker_count(workers: int, jobs: int) -> int:
    """``workers`` (0: one per core), at most one per job."""
    return min(jobs, workers if workers > 0 else os.cpu_count() or 1)


def _start(command: list[str], log) -> subprocess.Popen:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    argv = [sys.executable, "-m", *command]
    return subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=log)


def run_modules(jobs: list[tuple[str, list[str]]], workers: int, desc: str) -> None:
    """Run each ``(label, [module, *args])`` of ``jobs`` as ``python -m module args``, up to
    ``workers`` at once, with a progress bar ``desc``. A failed child stops the others and
    raises ``RuntimeError`` naming its label, with the end of its error output."""
    todo, running = list(jobs), {}
    with tqdm(total=len(todo), desc=desc, unit="job") as bar, contextlib.ExitStack() as logs:
        try:
            while todo or running:
                while todo and len(running) < max(1, workers):
                    (label, command), log = (
                        todo.pop(0),
                        logs.enter_context(tempfile.TemporaryFile()),
                    )
                    running[_start(command, log)] = (label, log)
                time.sleep(0.2)
                for child in [c for c in running if c.poll() is not None]:
                    label, log = running.pop(child)
                    if child.returncode != 0:
                        log.seek(0)
                        tail = log.read().decode(errors="replace").strip().splitlines()[-5:]
                        message = "\n".join(tail)
                        raise RuntimeError(f"{label} failed (exit {child.returncode}):\n{message}")
                    bar.update()
        finally:
            for child in running:
                child.kill()
                child.wait()
