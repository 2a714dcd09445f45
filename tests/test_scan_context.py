"""Scan Context baseline on toy scenes with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from c2f_jax.baselines.scan_context import (
    ScanContextConfig,
    column_shift_distance,
    evaluate_descriptors,
    heading_near,
    retrieve,
    ring_key,
    scan_context,
    shift_distances,
    shift_heading,
)

CFG = ScanContextConfig()


def toy_scene(rng: np.random.Generator, n_objects: int = 12) -> np.ndarray:
    """Points of a few vertical objects of random size around the sensor, plus ground."""
    pts = [np.c_[rng.uniform(-60, 60, (3000, 2)), np.full(3000, -1.7)]]
    for _ in range(n_objects):
        centre = rng.uniform(-70, 70, 2)
        height = rng.uniform(1, 12)
        pts.append(np.c_[centre + rng.normal(0, 1.5, (300, 2)), rng.uniform(-1.7, height, 300)])
    return np.concatenate(pts).astype(np.float32)


def rotate(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = points.copy()
    out[:, 0], out[:, 1] = c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1]
    return out


def test_descriptor_bins_max_height():
    pts = np.array([[10.0, 0.1, 1.0], [10.5, 0.2, 3.0], [-30.0, 0.1, -5.0], [90.0, 0, 9.0]])
    desc = scan_context(pts)
    assert desc.shape == (20, 60)
    ring, sector = int(10.0 / 4), int((np.arctan2(0.1, 10.0) + np.pi) / (2 * np.pi) * 60)
    assert desc[ring, sector] == pytest.approx(3.0 + CFG.lidar_height)
    assert (desc >= 0).all() and np.count_nonzero(desc) == 1  # below ground -> 0; 90 m cut


def test_rotation_is_recovered_by_the_column_shift():
    rng = np.random.default_rng(0)
    scene = toy_scene(rng)
    k = 7
    turned = rotate(scene, k * 2 * np.pi / 60 + 1e-4)
    other = toy_scene(rng)
    q = scan_context(scene)
    np.testing.assert_allclose(ring_key(scan_context(turned)), ring_key(q), rtol=0.05)
    dist, shift = column_shift_distance(q, np.stack([scan_context(turned), scan_context(other)]))
    assert shift[0] == k
    assert dist[0] < 0.02 and dist[1] > 0.2


@pytest.mark.parametrize("degrees", [30.0, -72.0, 174.0])
def test_shift_heading_is_the_querys_heading_relative_to_the_candidate(degrees):
    """The query's sensor turned by ``degrees`` from the candidate's (its points turned by
    ``-degrees``): the best column shift gives that heading, to a sector (6 degrees)."""
    scene = toy_scene(np.random.default_rng(1))
    query = scan_context(rotate(scene, -np.radians(degrees)))
    _, shift = column_shift_distance(query, scan_context(scene)[None])
    heading = shift_heading(shift, CFG.sectors)[0]
    assert -180.0 < heading <= 180.0
    assert abs((heading - degrees + 180.0) % 360.0 - 180.0) <= 6.0


def test_retrieval_finds_revisits_and_protocol_scores_them():
    rng = np.random.default_rng(1)
    n = 60
    scenes = [toy_scene(rng) for _ in range(n)]
    second = [
        rotate(s + rng.normal(0, 0.05, s.shape).astype(np.float32), rng.uniform(0, 6.28))
        for s in scenes
    ]
    descs = np.stack([scan_context(p) for p in scenes + second])
    positions = np.r_[
        np.c_[np.arange(n) * 30.0, np.zeros(n)], np.c_[np.arange(n) * 30.0, np.zeros(n)]
    ]
    ranked, dists = retrieve(descs, CFG)
    assert (ranked[: CFG.exclude + 1] == -1).all()
    np.testing.assert_array_equal(ranked[n:, 0], np.arange(n))
    assert np.all(np.diff(dists[n:], axis=1) >= 0)
    result = evaluate_descriptors(descs, positions, CFG)
    assert result["num_revisits"] == n and result["recall_at_1"] == 1.0
    shuffled = evaluate_descriptors(descs[rng.permutation(2 * n)], positions, CFG)
    assert shuffled["recall_at_1"] < 0.3


def test_bad_points_shape_raises():
    with pytest.raises(ValueError, match="points"):
        scan_context(np.zeros((5, 2)))


def test_evaluate_on_a_simulated_loop():
    from c2f_jax.baselines.scan_context import evaluate
    from c2f_jax.sim import SimSequence
    from c2f_jax.sim.trajectories import Trajectory, poses_from_path

    angle = np.arange(1200) * 0.1 * 10.0 / 60.0  # two laps of a 60 m circle at 10 m/s
    xy = np.c_[60 * np.cos(angle), 60 * np.sin(angle)]
    loop = Trajectory("sc-loop", poses_from_path(xy, angle + np.pi / 2), np.arange(1200) / 10.0)
    seq = SimSequence(loop, seed=7, sensor="tiny", stride=8)
    result = evaluate(seq, ScanContextConfig(exclude=10), progress=False)
    assert result["num_revisits"] > 40
    assert result["recall_at_1"] > 0.5


def test_baseline_ranks_as_deep_as_recall_at_one_percent():
    import types

    from c2f_jax.baselines import scan_context as sc
    from c2f_jax.evaluation import ScanContextBaseline

    rng = np.random.default_rng(0)
    n = 400  # Recall@1% needs the top 4
    baseline = ScanContextBaseline(exclude=5, candidates=2)
    baseline.descriptors = list(rng.random((n, CFG.rings, CFG.sectors)).astype(np.float32))
    baseline.seconds = [0.0] * n
    depths = []

    def spy(descs, config):
        depths.append(config.candidates)
        return sc.retrieve(descs, config)

    baseline._sc = types.SimpleNamespace(retrieve=spy)
    positions = np.stack([np.arange(n) * 3.0, np.zeros(n)], axis=1)
    baseline.metrics(positions, radius=10.0)
    assert depths == [4]


def test_heading_near_takes_the_best_shift_near_the_coarse_heading():
    """Two minima 180 degrees apart (a street alike both ways): the coarse heading picks its
    own; without one (``nan``) the best of the circle."""
    curve = np.ones((2, 60))
    curve[:, 5], curve[:, 35] = 0.3, 0.2  # 30 and 210 (= -150) degrees
    got = heading_near(curve, [40.0, np.nan])
    np.testing.assert_allclose(got, [30.0, -150.0])
    np.testing.assert_allclose(heading_near(curve, [-170.0, 10.0], window=25.0), [-150.0, 30.0])
    d, s = column_shift_distance(np.ones((20, 60)), np.ones((1, 20, 60)))
    np.testing.assert_allclose(shift_distances(np.ones((20, 60)), np.ones((1, 20, 60)))[0, s], d)
