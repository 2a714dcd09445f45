"""A tiny deterministic sequence for pipeline / evaluation tests: laps around a point world.

Not a test module (no ``test_`` prefix); imported by test_pipeline.py and test_evaluation.py.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from c2f_jax.config import get_config
from c2f_jax.datasets import Scan
from c2f_jax.model import Network


@functools.lru_cache
def tiny_network():
    """``(Network, params)`` of the tiny config, random init (shared by the test modules)."""
    net = Network(get_config("tiny"))
    return net, net.init(jax.random.key(0))


class ToySequence:
    """``laps`` laps of a circle (radius ``radius`` m, ``per_lap`` scans each) through a world of
    random point clusters; scans are the world points within ``reach`` m, in the sensor frame.

    ``with_poses=False`` drops poses / positions (the no-ground-truth case).
    """

    def __init__(
        self,
        laps: int = 2,
        per_lap: int = 30,
        radius: float = 20.0,
        reach: float = 35.0,
        seed: int = 0,
        with_poses: bool = True,
    ):
        rng = np.random.default_rng(seed)
        centers = rng.uniform(-60, 60, (40, 2))
        blobs = [c + rng.normal(0, rng.uniform(0.5, 3.0), (60, 2)) for c in centers]
        xy = np.concatenate(blobs)
        z = rng.uniform(-1.5, 2.5, (len(xy), 1))
        self.world = np.concatenate([xy, z], axis=1).astype(np.float32)
        step = np.arange(laps * per_lap)
        angle = 2 * np.pi * (step + 0.4 * (step // per_lap)) / per_lap  # later laps shifted ~1.7 m
        pos = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
        self.reach = reach
        self._pos = pos
        poses = np.tile(np.eye(4), (len(pos), 1, 1))
        poses[:, :2, 3] = pos
        self.poses = poses if with_poses else None
        self.positions_2d = pos.copy() if with_poses else None
        self.timestamps = np.arange(len(pos)) / 10.0
        self.name = f"toy-{laps}x{per_lap}"

    def __len__(self) -> int:
        return len(self._pos)

    def __getitem__(self, i: int) -> Scan:
        local = self.world - np.r_[self._pos[i], 0.0].astype(np.float32)
        points = local[np.linalg.norm(local[:, :2], axis=1) < self.reach]
        pose = None if self.poses is None else self.poses[i]
        return Scan(points, None, float(self.timestamps[i]), pose, i, f"{self.name}[{i}]")


def toy_eval_config(out, **changes):
    """An ``EvalConfig`` of random tiny weights for toy runs, writing to ``out``."""
    from c2f_jax.evaluation import EvalConfig

    base = dict(checkpoint="random", model="tiny", exclude=10, k=4, out=str(out), progress=False)
    return EvalConfig(**{**base, **changes})


class WatchedSequence:
    """``base`` (a sequence), keeping the indices of the scans loaded in ``loaded``, as if the
    process were stopped (Ctrl-C) when loading scan ``stop_at``."""

    def __init__(self, base, stop_at: int | None = None):
        self.base, self.stop_at, self.loaded = base, stop_at, []

    def __len__(self) -> int:
        return len(self.base)

    def __getattr__(self, name):
        return getattr(self.base, name)

    def __getitem__(self, i: int):
        if i == self.stop_at:
            raise KeyboardInterrupt
        self.loaded.append(i)
        return self.base[i]
