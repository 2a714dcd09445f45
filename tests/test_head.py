"""Stage 3 pairs: the descriptor's confusions as hard pairs, and turned views of the query."""

import jax
import numpy as np
import pytest

from c2f_jax.config import get_config
from c2f_jax.model import Network
from c2f_jax.training.cache import load_scan_set
from c2f_jax.training.head import FeaturePairs, hard_partners, misalignment, tau_separation
from c2f_jax.training.supervision import (
    feature_occupancy,
    overlap_ground_truth,
    planar_relative_pose,
    yaw_matrix,
)
from c2f_jax.training.synthetic import SyntheticSequence
from c2f_jax.voxelize import voxelize_numpy

TINY, SMALL = get_config("tiny"), get_config("small")


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    return load_scan_set(["synthetic:3:60", "synthetic:4:30"], TINY.voxel, root=root)


@pytest.fixture(scope="module")
def pairs(scans):
    net = Network(TINY)
    params = net.init(jax.random.PRNGKey(0))
    return net, params, FeaturePairs(net, params, scans, hard_fraction=1.0, hard_pool=3, seed=2)


def test_hard_partners_are_the_nearest_descriptors_of_other_places(scans):
    desc = np.random.default_rng(0).normal(size=(len(scans), 8))
    hard = hard_partners(desc, scans, pool=4, min_distance=80.0)
    for i in (0, 17, 75):
        d = np.linalg.norm(scans.positions - scans.positions[i], axis=1)
        other = np.flatnonzero((d > 80.0) | (scans.seq != scans.seq[i]))
        closest = other[np.argsort(np.sum((desc[other] - desc[i]) ** 2, axis=1))[:4]]
        np.testing.assert_array_equal(hard[i], closest)
        assert i not in hard[i]


@pytest.mark.parametrize("k", [1, 2, 3])
def test_a_turned_view_overlaps_its_scan_under_the_turned_pose(k):
    """The grid turned by k quarter turns is the sensor frame turned by k * 90 degrees: paired
    with the scan itself under that pose (as sample_pairs poses a turned query), nearly every
    occupied cell overlaps; under the opposite turn far fewer do (for k = 1, 3)."""
    seq = SyntheticSequence(num_scans=60, seed=3, spacing=4.0, density=400)
    pools = sum(1 for p, _, _ in SMALL.encoder.blocks if p)
    for n in (10, 20):
        bev = voxelize_numpy(seq[n].points, SMALL.voxel)
        occ = feature_occupancy(bev, pools)
        turned = feature_occupancy(np.rot90(bev, k, (0, 1)), pools)
        right, _ = overlap_ground_truth(turned, occ, yaw_matrix(-k * np.pi / 2), SMALL.voxel)
        wrong, _ = overlap_ground_truth(turned, occ, yaw_matrix(k * np.pi / 2), SMALL.voxel)
        assert turned.sum() > 30 and right.sum() >= 0.9 * turned.sum()
        if k != 2:
            assert wrong.sum() < 0.7 * right.sum()


def test_hard_batches_pair_confusions_and_turn_half_the_queries(pairs):
    net, params, data = pairs
    i, j, gp, gq, d, turned = data.sample(np.random.default_rng(5), 40)
    assert all(j[n] in data.hard[i[n]] for n in range(len(i)))
    assert 5 < turned.sum() < 35
    batch = data.make(i, j, gp, gq, turned)
    for n in range(len(i)):
        views = (data.turned_feats, data.turned_masks) if turned[n] else (data.feats, data.masks)
        np.testing.assert_array_equal(batch["feat_p"][n], views[0][i[n]])
        np.testing.assert_array_equal(batch["mask_p"][n], views[1][i[n]])
        assert not (gp[n] & ~batch["mask_p"][n]).any()
    n = int(np.flatnonzero(turned)[0])
    bev = np.rot90(data.scans.bev(np.array([i[n]])), int(data.turns[i[n]]), (1, 2))
    np.testing.assert_allclose(
        data.turned_feats[i[n]], np.asarray(net.encode(params, bev))[0], rtol=1e-5, atol=1e-5
    )
    np.testing.assert_array_equal(data.turned_masks[i[n]], np.asarray(net.feature_mask(bev))[0])
    again = data.batch(1, 7, 8)
    jax.tree.map(np.testing.assert_array_equal, again, data.batch(1, 7, 8))


def test_validation_reports_the_auc_against_hard_pairs(pairs):
    net, params, data = pairs
    data.hard_fraction = 0.5
    try:
        fixed = data.sample(np.random.default_rng(0), 48)
    finally:
        data.hard_fraction = 1.0
    result = tau_separation(net, params, data, fixed)
    assert 0.0 <= result["auc_hard"] <= 1.0 and 0.0 <= result["auc"] <= 1.0


def test_aligned_pairs_are_positive_and_misaligned_views_negative(scans):
    """With ``align_deg``, a pair's maps are all zero exactly when the view of scan i it shows
    is turned more than ``align_deg`` from scan j's heading; near same-direction pairs are
    shown both ways (aligned as they are, misaligned through the turned view)."""
    net = Network(TINY)
    params = net.init(jax.random.PRNGKey(0))
    data = FeaturePairs(net, params, scans, align_deg=40.0, seed=2)
    assert data.hard is None and data.turns is not None
    i, j, gp, gq, d, turned = data.sample(np.random.default_rng(3), 80)
    near = np.flatnonzero(d < 10)
    assert 0 < turned[near].sum() < len(near)
    for n in np.flatnonzero(np.isfinite(d)):
        rel = planar_relative_pose(scans.poses[i[n]], scans.poses[j[n]])
        if turned[n]:
            rel = rel @ yaw_matrix(-data.turns[i[n]] * np.pi / 2)
        if misalignment(rel) > 40.0:
            assert not gp[n].any() and not gq[n].any()
        elif d[n] < 10:
            assert gp[n].any()
    plain = FeaturePairs(net, params, scans, seed=2)
    *_, d0, turned0 = plain.sample(np.random.default_rng(3), 80)
    assert plain.turns is None and not turned0.any()
