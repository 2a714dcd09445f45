"""A cheap numpy scan source for tests: a random world of walls and poles, driven there and back.

It follows the sequence interface of :mod:`c2f_jax.datasets` (``__len__``, ``__getitem__``,
``poses``, ``timestamps``, ``positions_2d``, ``name``). The route runs along x and returns
offset by one lane in the opposite direction, so the second half revisits the first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SyntheticScan:
    points: np.ndarray  # [N, 3] float32, sensor frame
    intensity: None
    timestamp: float
    pose: np.ndarray  # [4, 4] float64, LiDAR -> world
    index: int
    source: str


def _world(rng: np.random.Generator, length: float, density: int) -> np.ndarray:
    """World points ``[M, 3]`` (z up, ground at z = 0): wall segments and poles beside a road."""
    parts = []
    for _ in range(max(1, int(length / 12))):
        x0 = rng.uniform(-40, length + 40)
        side = rng.choice([-1.0, 1.0])
        y0 = side * rng.uniform(6, 30)
        ang = rng.uniform(0, np.pi)
        seg = rng.uniform(4, 15)
        t = rng.uniform(0, seg, density)
        z = rng.uniform(0, rng.uniform(2, 6), density)
        parts.append(np.stack([x0 + t * np.cos(ang), y0 + t * np.sin(ang), z], 1))
    for _ in range(max(1, int(length / 6))):
        x0, y0 = rng.uniform(-40, length + 40), rng.choice([-1.0, 1.0]) * rng.uniform(4, 40)
        z = rng.uniform(0, 4, density // 4)
        parts.append(np.stack([np.full_like(z, x0), np.full_like(z, y0), z], 1))
    return np.concatenate(parts).astype(np.float32)


class SyntheticSequence:
    """``num_scans`` scans, ``spacing`` metres apart, out along +x and back along -x 3.5 m over."""

    def __init__(
        self, num_scans: int = 40, seed: int = 0, spacing: float = 2.0, density: int = 200
    ):
        if num_scans < 2:
            raise ValueError(f"SyntheticSequence: need at least 2 scans, got {num_scans}")
        rng = np.random.default_rng(seed)
        half = num_scans // 2
        length = spacing * max(half - 1, 1)
        self.world = _world(rng, length, density)
        out = np.arange(half) * spacing
        back = length - np.arange(num_scans - half) * spacing
        xs = np.concatenate([out, back])
        ys = np.concatenate([np.zeros(half), np.full(num_scans - half, 3.5)])
        yaws = np.concatenate([np.zeros(half), np.full(num_scans - half, np.pi)])
        self.poses = np.stack([_pose(x, y, yaw) for x, y, yaw in zip(xs, ys, yaws)])
        self.timestamps = np.arange(num_scans) * 0.1
        self.positions_2d = np.ascontiguousarray(self.poses[:, :2, 3])
        self.name = f"synthetic-{seed}"

    def __len__(self) -> int:
        return len(self.poses)

    def __getitem__(self, index: int) -> SyntheticScan:
        if not 0 <= index < len(self):
            raise IndexError(f"{self.name}: scan {index} out of range (0..{len(self) - 1})")
        pose = self.poses[index]
        local = (self.world - pose[:3, 3]) @ pose[:3, :3]
        local = local[np.linalg.norm(local[:, :2], axis=1) < 50.0]
        local = local + np.random.default_rng(index).normal(0, 0.03, local.shape)
        return SyntheticScan(
            local.astype(np.float32), None, float(self.timestamps[index]), pose, index, self.name
        )


def _pose(x: float, y: float, yaw: float, height: float = 1.73) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = [x, y, height]
    return pose
