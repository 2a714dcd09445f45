"""Pair batches (stage 1) and triplet index batches (stage 2) drawn from a :class:`ScanSet`.

Every batch is a pure function of ``(seed, stage, step)``, so a resumed run draws exactly the
batches the uninterrupted run would have.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax.config import VoxelConfig
from c2f_jax.training.cache import ScanSet, augment_bev
from c2f_jax.training.supervision import (
    feature_occupancy,
    overlap_ground_truth,
    planar_relative_pose,
    yaw_matrix,
)


@functools.partial(jax.jit, static_argnums=4)
def _nearest_masked(
    desc: jax.Array, sq_norms: jax.Array, i: int, mask: jax.Array, k: int
) -> jax.Array:
    """Indices ``[k]`` of the rows of ``desc`` ``[N, D]`` where ``mask`` ``[N]`` holds, nearest
    row ``i`` first (squared Euclidean distance); masked-out rows come last."""
    d = jnp.where(mask, sq_norms - 2.0 * (desc @ desc[i]), jnp.inf)
    return jax.lax.top_k(-d, k)[1]


def step_rng(seed: int, stage: int, step: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(stage), int(step)])


def neighbours(scans: ScanSet, radius: float) -> list[np.ndarray]:
    """For each scan, the indices of scans of the same sequence closer than ``radius`` metres (itself included)."""
    out: list[np.ndarray] = [np.empty(0, np.int64)] * len(scans)
    for s in np.unique(scans.seq):
        idx = np.flatnonzero(scans.seq == s)
        pos = scans.positions[idx]
        for start in range(0, len(idx), 512):
            block = pos[start : start + 512]
            d = np.linalg.norm(block[:, None, :] - pos[None, :, :], axis=-1)
            for row, i in enumerate(idx[start : start + 512]):
                out[i] = idx[d[row] < radius]
    return out


@dataclass(frozen=True)
class AugmentConfig:
    yaw_prob: float = 0.8
    sector_prob: float = 0.3
    sector_deg: tuple[float, float] = (30.0, 90.0)
    samples_per_voxel: int = 2


def random_view(
    bev: np.ndarray, voxel: VoxelConfig, rng: np.random.Generator, aug: AugmentConfig
) -> tuple[np.ndarray, float]:
    """An augmented copy of ``bev`` ``[X, Y, Z]`` and the yaw applied to it (radians)."""
    yaw = float(rng.uniform(-np.pi, np.pi)) if rng.random() < aug.yaw_prob else 0.0
    sector = None
    if rng.random() < aug.sector_prob:
        width = np.deg2rad(rng.uniform(*aug.sector_deg))
        sector = (float(rng.uniform(0, 2 * np.pi)), float(width))
    if yaw == 0.0 and sector is None:
        return bev, 0.0
    return augment_bev(bev, voxel, rng, yaw, sector, aug.samples_per_voxel), yaw


class PairSampler:
    """Stage-1 batches: pairs 0..``max_distance`` m apart (plus a ``far_fraction`` of disjoint pairs).

    A batch is ``dict(bev_p, bev_q [B, X, Y, Z] uint8, gt_p, gt_q, mask_p, mask_q [B, h, w] bool)``.
    """

    def __init__(
        self,
        scans: ScanSet,
        voxel: VoxelConfig,
        num_pools: int,
        max_distance: float = 60.0,
        far_fraction: float = 0.2,
        far_distance: float = 150.0,
        radius: int = 1,
        augment: AugmentConfig | None = None,
    ):
        self.scans, self.voxel, self.num_pools = scans, voxel, num_pools
        self.near = neighbours(scans, max_distance)
        self.far_fraction, self.far_distance, self.radius = far_fraction, far_distance, radius
        self.augment = augment

    def _far_partner(self, i: int, rng: np.random.Generator) -> int:
        for _ in range(20):
            j = int(rng.integers(len(self.scans)))
            if self.scans.seq[j] != self.scans.seq[i]:
                return j
            if (
                np.linalg.norm(self.scans.positions[j] - self.scans.positions[i])
                > self.far_distance
            ):
                return j
        return int(rng.integers(len(self.scans)))

    def pair(self, i: int, j: int, rng: np.random.Generator | None) -> dict[str, np.ndarray]:
        bev_p, bev_q = self.scans.bev(i), self.scans.bev(j)
        same = self.scans.seq[i] == self.scans.seq[j]
        p_to_q = planar_relative_pose(self.scans.poses[i], self.scans.poses[j]) if same else None
        if rng is not None and self.augment is not None:
            bev_p, yaw_p = random_view(bev_p, self.voxel, rng, self.augment)
            bev_q, yaw_q = random_view(bev_q, self.voxel, rng, self.augment)
            if p_to_q is not None:
                p_to_q = yaw_matrix(yaw_q) @ p_to_q @ yaw_matrix(-yaw_p)
        occ_p = feature_occupancy(bev_p, self.num_pools)
        occ_q = feature_occupancy(bev_q, self.num_pools)
        if p_to_q is None:
            gt_p, gt_q = np.zeros_like(occ_p), np.zeros_like(occ_q)
        else:
            gt_p, gt_q = overlap_ground_truth(occ_p, occ_q, p_to_q, self.voxel, self.radius)
        return dict(bev_p=bev_p, bev_q=bev_q, gt_p=gt_p, gt_q=gt_q, mask_p=occ_p, mask_q=occ_q)

    def draw_indices(self, rng: np.random.Generator, batch_size: int) -> list[tuple[int, int]]:
        out = []
        for _ in range(batch_size):
            i = int(rng.integers(len(self.scans)))
            if rng.random() < self.far_fraction:
                out.append((i, self._far_partner(i, rng)))
            else:
                out.append((i, int(rng.choice(self.near[i]))))
        return out

    def batch(self, seed: int, step: int, batch_size: int) -> dict[str, np.ndarray]:
        rng = step_rng(seed, 1, step)
        pairs = [self.pair(i, j, rng) for i, j in self.draw_indices(rng, batch_size)]
        return {k: np.stack([p[k] for p in pairs]) for k in pairs[0]}

    def fixed_pairs(self, seed: int, count: int) -> list[tuple[int, int]]:
        """A reproducible list of validation pairs (no augmentation)."""
        return self.draw_indices(step_rng(seed, 101, 0), count)


class TripletSampler:
    """Stage-2 index batches ``[B, 1 + P + N]`` (query, positives, negatives) over a ScanSet.

    Positives lie within ``pos_radius`` m in the same sequence; when the query has a revisit
    (a positive more than ``revisit_gap`` frames away: another pass, lane or direction), one
    positive is always a revisit. Negatives are scans farther than ``neg_radius`` m or of other
    sequences; ``hard_fraction`` of them are the query's nearest negatives in descriptor space
    among the ``mine_pool`` closest (from :meth:`set_descriptors`), the rest uniform. With
    ``hard_positives`` and a descriptor cache, each positive is drawn among the farther half
    (in descriptor space) of the query's positives of its kind (revisit or any), so the loss
    sees the views the descriptor still tells apart from the query.
    """

    def __init__(
        self,
        scans: ScanSet,
        pos_radius: float = 10.0,
        neg_radius: float = 50.0,
        positives: int = 2,
        negatives: int = 10,
        revisit_gap: int = 50,
        revisit_query_fraction: float = 0.5,
        hard_fraction: float = 0.5,
        mine_pool: int = 50,
        hard_positives: bool = False,
    ):
        self.scans = scans
        self.num_pos, self.num_neg = positives, negatives
        self.neg_radius = neg_radius
        self.hard_fraction, self.mine_pool = hard_fraction, mine_pool
        self.hard_positives = hard_positives
        self.revisit_query_fraction = revisit_query_fraction
        near = neighbours(scans, pos_radius)
        self.pos = [n[n != i] for i, n in enumerate(near)]
        self.revisit = [
            p[np.abs(scans.frames[p] - scans.frames[i]) > revisit_gap]
            for i, p in enumerate(self.pos)
        ]
        self.queries = np.flatnonzero([len(p) > 0 for p in self.pos])
        self.revisit_queries = np.flatnonzero([len(r) > 0 for r in self.revisit])
        if len(self.queries) == 0:
            raise ValueError(f"no scan has a positive within {pos_radius} m; cannot form triplets")
        self.descriptors: np.ndarray | None = None
        self._on_device: tuple[jax.Array, jax.Array] | None = None

    def set_descriptors(self, descriptors: np.ndarray | None) -> None:
        """Descriptor cache ``[N, D]`` for hard-negative mining (None: uniform negatives only)."""
        self.descriptors = None if descriptors is None else np.asarray(descriptors, np.float32)
        self._on_device = None
        if self.descriptors is not None:
            desc = jnp.asarray(self.descriptors)
            self._on_device = (desc, jnp.sum(desc**2, axis=1))

    def _mining_pool(self, i: int, candidates: np.ndarray) -> np.ndarray:
        """The ``mine_pool`` of ``candidates`` nearest scan ``i`` in descriptor space, nearest
        first (on the device, where the step runs: a numpy product here would fight the
        step's threads for the two cores)."""
        assert self._on_device is not None
        mask = np.zeros(len(self.descriptors), bool)
        mask[candidates] = True
        k = min(self.mine_pool, len(self.descriptors))
        nearest = _nearest_masked(*self._on_device, i, jnp.asarray(mask), k)
        return np.asarray(nearest)[: min(k, len(candidates))]

    def _is_negative(self, i: int) -> np.ndarray:
        far = (
            np.linalg.norm(self.scans.positions - self.scans.positions[i], axis=1) > self.neg_radius
        )
        return far | (self.scans.seq != self.scans.seq[i])

    def _negatives(self, i: int, rng: np.random.Generator) -> np.ndarray:
        candidates = np.flatnonzero(self._is_negative(i))
        if len(candidates) == 0:
            raise ValueError(f"scan {i} has no negative farther than {self.neg_radius} m")
        hard = 0 if self.descriptors is None else int(round(self.hard_fraction * self.num_neg))
        chosen = []
        if hard:
            pool = self._mining_pool(i, candidates)
            chosen.append(rng.choice(pool, size=hard, replace=len(pool) < hard))
        rest = self.num_neg - hard
        chosen.append(rng.choice(candidates, size=rest, replace=len(candidates) < rest))
        return np.concatenate(chosen)

    def _farther_half(self, i: int, candidates: np.ndarray) -> np.ndarray:
        """The farther half (at least one) of ``candidates`` from scan ``i`` in descriptor
        space, or all of them without hard positives or a descriptor cache."""
        if not self.hard_positives or self.descriptors is None:
            return candidates
        d = np.sum((self.descriptors[candidates] - self.descriptors[i]) ** 2, axis=1)
        order = np.argsort(-d, kind="stable")
        return candidates[order[: max(1, (len(candidates) + 1) // 2)]]

    def _positives(self, i: int, rng: np.random.Generator) -> np.ndarray:
        picks = []
        if len(self.revisit[i]):
            picks.append(rng.choice(self._farther_half(i, self.revisit[i]), size=1))
        rest = self.num_pos - sum(len(p) for p in picks)
        pool = self._farther_half(i, self.pos[i])
        picks.append(rng.choice(pool, size=rest, replace=len(pool) < rest))
        return np.concatenate(picks)[: self.num_pos]

    def batch(self, seed: int, step: int, batch_size: int) -> np.ndarray:
        rng = step_rng(seed, 2, step)
        rows = []
        for _ in range(batch_size):
            if len(self.revisit_queries) and rng.random() < self.revisit_query_fraction:
                i = int(rng.choice(self.revisit_queries))
            else:
                i = int(rng.choice(self.queries))
            rows.append(np.concatenate([[i], self._positives(i, rng), self._negatives(i, rng)]))
        return np.stack(rows).astype(np.int64)


class PlaceSampler(TripletSampler):
    """Stage-2 batches of places for in-batch negatives: ``[B, 1 + P]`` indices (query, positives)
    and ``[B, B]`` ``negative`` (place b' may serve as a negative of place b).

    With a descriptor cache (:meth:`set_descriptors`), every other place is drawn among the
    ``mine_pool`` nearest negatives, in descriptor space, of the place before it, so each batch
    holds hard negatives; the loss picks the hardest ``negatives`` of each query in the batch.
    """

    def batch(self, seed: int, step: int, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        rng = step_rng(seed, 2, step)
        places: list[int] = []
        while len(places) < batch_size:
            if places and self.descriptors is not None and len(places) % 2:
                candidates = np.flatnonzero(self._is_negative(places[-1]))
                pool = self._mining_pool(places[-1], candidates)
                pool = pool[np.isin(pool, self.queries)]
                if len(pool):
                    places.append(int(rng.choice(pool)))
                    continue
            if len(self.revisit_queries) and rng.random() < self.revisit_query_fraction:
                places.append(int(rng.choice(self.revisit_queries)))
            else:
                places.append(int(rng.choice(self.queries)))
        rows = np.stack([np.concatenate([[i], self._positives(i, rng)]) for i in places])
        negative = np.stack([self._is_negative(i)[places] for i in places])
        return rows.astype(np.int64), negative
