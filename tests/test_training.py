"""Unit tests of the training pieces: ground truth, losses, sampling, weight export."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from c2f_jax.config import get_config
from c2f_jax.model import Network
from c2f_jax.training import checkpointing
from c2f_jax.training.cache import augment_bev, build_caches, load_scan_set
from c2f_jax.training.data import AugmentConfig, PairSampler, PlaceSampler, TripletSampler
from c2f_jax.training.losses import (
    in_batch_lazy_triplet,
    lazy_triplet,
    turned_lazy_triplet,
    weighted_bce,
)
from c2f_jax.training.supervision import (
    feature_occupancy,
    overlap_ground_truth,
    planar_relative_pose,
    yaw_matrix,
)
from c2f_jax.training.synthetic import SyntheticSequence
from c2f_jax.voxelize import voxelize_numpy

TINY = get_config("tiny")
SMALL = get_config("small")


def _pools(config):
    return sum(1 for p, _, _ in config.encoder.blocks if p)


def _bev(points, config=SMALL):
    return voxelize_numpy(points, config.voxel)


@pytest.fixture(scope="module")
def seq():
    return SyntheticSequence(num_scans=60, seed=3, spacing=4.0, density=400)


@pytest.fixture(scope="module")
def scans(tmp_path_factory, seq):
    root = tmp_path_factory.mktemp("cache")
    return load_scan_set(["synthetic:3:60", "synthetic:4:30"], SMALL.voxel, root=root)


def test_caches_built_in_processes_equal_those_built_alone(tmp_path):
    specs = ["synthetic:5:12", "synthetic:6:10", "synthetic:5:12"]
    build_caches([(s, 2, 0) for s in specs], TINY.voxel, root=tmp_path / "pool", workers=2)
    assert len(list((tmp_path / "pool").glob("*.npz"))) == 2  # built there, not by the load
    pooled = load_scan_set(specs[:2], TINY.voxel, stride=2, root=tmp_path / "pool")
    alone = load_scan_set(specs[:2], TINY.voxel, stride=2, root=tmp_path / "alone")
    assert len(pooled) == 11
    for field in ("bits", "poses", "positions", "frames", "seq"):
        np.testing.assert_array_equal(getattr(pooled, field), getattr(alone, field))


def test_a_bad_source_in_a_process_names_itself(tmp_path):
    jobs = [("synthetic:5:12", 1, 0), ("sim:no_such_route", 1, 0)]
    with pytest.raises(RuntimeError, match="(?s)'sim:no_such_route' failed.*expected sim:"):
        build_caches(jobs, TINY.voxel, root=tmp_path, workers=2)


def test_feature_occupancy_matches_network_mask():
    net = Network(TINY)
    rng = np.random.default_rng(0)
    bev = (rng.random((2, *TINY.voxel.shape)) < 0.01).astype(np.uint8)
    ours = feature_occupancy(bev, _pools(TINY))
    theirs = np.asarray(net.feature_mask(bev))
    np.testing.assert_array_equal(ours, theirs)


def test_gt_of_scan_with_itself_is_all_positive(seq):
    occ = feature_occupancy(_bev(seq[5].points), _pools(SMALL))
    rel = planar_relative_pose(seq.poses[5], seq.poses[5])
    np.testing.assert_allclose(rel, np.eye(3), atol=1e-9)
    gt_p, gt_q = overlap_ground_truth(occ, occ, rel, SMALL.voxel)
    assert occ.sum() > 20
    np.testing.assert_array_equal(gt_p, occ)
    np.testing.assert_array_equal(gt_q, occ)


def test_gt_of_far_apart_scans_is_all_negative(seq):
    i, j = 0, 29
    assert np.linalg.norm(seq.positions_2d[i] - seq.positions_2d[j]) > 110
    pools = _pools(SMALL)
    occ_p, occ_q = (feature_occupancy(_bev(seq[k].points), pools) for k in (i, j))
    gt_p, gt_q = overlap_ground_truth(
        occ_p, occ_q, planar_relative_pose(seq.poses[i], seq.poses[j]), SMALL.voxel
    )
    assert occ_p.any() and occ_q.any()
    assert not gt_p.any() and not gt_q.any()


def test_gt_partial_overlap_follows_the_pose(seq):
    """Scans 40 m apart: cells ahead of P overlap Q, cells behind do not; symmetric counts are sane."""
    pools = _pools(SMALL)
    i, j = 10, 20
    occ_p, occ_q = (feature_occupancy(_bev(seq[k].points), pools) for k in (i, j))
    gt_p, gt_q = overlap_ground_truth(
        occ_p, occ_q, planar_relative_pose(seq.poses[i], seq.poses[j]), SMALL.voxel
    )
    h = occ_p.shape[0]
    assert 0 < gt_p.sum() < occ_p.sum()
    # Q is 40 m ahead of P (along +x): P's rearmost rows cannot see Q's crop.
    assert not gt_p[: h // 10].any()
    assert not gt_q[-h // 10 :].any()


def test_gt_rotated_copy_is_positive_under_the_rotation(seq):
    """A scan and its yaw-rotated copy overlap wherever both are occupied near the same place."""
    bev = _bev(seq[8].points)
    rng = np.random.default_rng(1)
    yaw = 1.1
    rotated = augment_bev(bev, SMALL.voxel, rng, yaw, samples_per_voxel=3)
    pools = _pools(SMALL)
    occ_p, occ_q = feature_occupancy(bev, pools), feature_occupancy(rotated, pools)
    gt_p, _ = overlap_ground_truth(occ_p, occ_q, yaw_matrix(yaw), SMALL.voxel)
    wrong, _ = overlap_ground_truth(occ_p, occ_q, yaw_matrix(yaw + np.pi / 2), SMALL.voxel)
    assert gt_p.sum() > 0.8 * occ_p.sum()
    assert wrong.sum() < gt_p.sum()


def test_weighted_bce_weights_and_mask():
    labels = jnp.array([[1.0, 0.0, 0.0, 0.0]])
    mask = jnp.array([[True, True, True, False]])
    logits = jnp.zeros((1, 4))
    p = 1 / 3
    expected = (max(1 - p, 0.1) + 2 * max(p, 0.1)) * np.log(2) / 3
    np.testing.assert_allclose(weighted_bce(logits, labels, mask), expected, rtol=1e-5)
    # the masked-out cell cannot change the loss
    moved = logits.at[0, 3].set(50.0)
    np.testing.assert_allclose(weighted_bce(moved, labels, mask), expected, rtol=1e-5)
    # confident and right is cheaper than unsure
    right = jnp.array([[8.0, -8.0, -8.0, 0.0]])
    assert weighted_bce(right, labels, mask) < 0.01


def test_lazy_triplet_values():
    q = jnp.array([[1.0, 0.0]])
    pos = jnp.array([[[1.0, 0.0], [0.0, 1.0]]])  # squared distances 0 and 2
    neg = jnp.array([[[-1.0, 0.0], [0.0, 1.0]]])  # squared distances 4 and 2
    # hardest positive d=2: hinges [0.3+2-4]+=0, [0.3+2-2]+=0.3
    np.testing.assert_allclose(lazy_triplet(q, pos, neg, 0.3), 0.3, rtol=1e-6)
    np.testing.assert_allclose(
        lazy_triplet(q, pos, neg, 0.3, reduce_negatives="sum"), 0.3, rtol=1e-6
    )
    # best positive d=0: hinges 0 and 0
    np.testing.assert_allclose(lazy_triplet(q, pos, neg, 0.3, positive="best"), 0.0, atol=1e-7)
    neg2 = jnp.array([[[0.0, 1.0], [0.0, 1.0]]])
    np.testing.assert_allclose(
        lazy_triplet(q, pos, neg2, 0.3, reduce_negatives="sum"), 0.6, rtol=1e-6
    )
    with pytest.raises(ValueError, match="reduce_negatives"):
        lazy_triplet(q, pos, neg, reduce_negatives="mean")


def test_turned_lazy_triplet_is_the_lazy_triplet_of_the_nearest_view():
    """One view: the lazy triplet. A turned view equal to the positive makes its distance the
    penalty; a negative near any view is a hard one."""
    rng = np.random.default_rng(4)
    q = rng.normal(size=(3, 1, 5)).astype(np.float32)
    pos, neg = rng.normal(size=(3, 2, 5)), rng.normal(size=(3, 4, 5))
    for reduce in ("max", "sum"):
        np.testing.assert_allclose(
            turned_lazy_triplet(q, pos, neg, 0.7, 0.3, reduce),
            lazy_triplet(q[:, 0], pos, neg, 0.3, reduce),
            rtol=1e-5,
        )
    far = jnp.array([[[1.0, 0.0], [0.0, 1.0]]])  # the query as it is, turned a quarter
    pos = jnp.array([[[0.0, 1.0]]])  # = the turned view
    neg = jnp.array([[[-1.0, 0.0]]])  # 2 from view 0, sqrt(2) from view 1
    penalty = 0.1
    d_neg = min(2.0, np.sqrt(2.0) + penalty) ** 2
    want = max(0.0, 0.3 + penalty**2 - d_neg)
    np.testing.assert_allclose(turned_lazy_triplet(far, pos, neg, penalty, 0.3), want, atol=1e-5)
    close = jnp.array([[[0.1, 0.99]]])
    want = 0.3 + penalty**2 - (np.linalg.norm(np.array([0.1, 0.99]) - [0.0, 1.0]) + penalty) ** 2
    np.testing.assert_allclose(turned_lazy_triplet(far, pos, close, penalty, 0.3), want, atol=1e-5)


def test_in_batch_lazy_triplet_matches_explicit_triplets():
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(4, 3, 6)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=-1, keepdims=True)
    negative = np.array(
        [[0, 1, 1, 0], [1, 0, 1, 1], [1, 1, 0, 1], [0, 1, 1, 0]], bool
    )  # place 0 and 3 are close: not negatives of each other
    for reduce in ("max", "sum"):
        got = in_batch_lazy_triplet(jnp.asarray(desc), jnp.asarray(negative), 4, 0.3, reduce)
        per_query = []
        for b in range(4):
            pool = desc[negative[b]].reshape(-1, 6)
            d = np.sum((pool - desc[b, 0]) ** 2, axis=1)
            hardest = pool[np.argsort(d)[:4]]
            per_query.append(
                lazy_triplet(desc[b : b + 1, 0], desc[b : b + 1, 1:], hardest[None], 0.3, reduce)
            )
        np.testing.assert_allclose(got, np.mean(per_query), rtol=1e-5)


def test_in_batch_lazy_triplet_ignores_missing_negatives():
    desc = jnp.ones((2, 3, 4)) / 2.0
    none = jnp.zeros((2, 2), bool)
    np.testing.assert_allclose(in_batch_lazy_triplet(desc, none, 10), 0.0)


def test_place_batches_hold_positives_and_valid_negative_masks(scans):
    sampler = PlaceSampler(scans, revisit_gap=10)
    rows, negative = sampler.batch(0, 0, 8)
    assert rows.shape == (8, 3) and negative.shape == (8, 8)
    pos = scans.positions
    for b, row in enumerate(rows):
        assert np.all(np.linalg.norm(pos[row[1:]] - pos[row[0]], axis=1) < 10.0)
        for c in np.flatnonzero(negative[b]):
            q, other = row[0], rows[c, 0]
            assert scans.seq[q] != scans.seq[other] or np.linalg.norm(pos[q] - pos[other]) > 50
    assert not negative.diagonal().any()
    again = sampler.batch(0, 0, 8)
    np.testing.assert_array_equal(rows, again[0])


def test_place_sampler_mines_hard_places(scans):
    sampler = PlaceSampler(scans, mine_pool=2)
    desc = np.random.default_rng(1).normal(size=(len(scans), 8)).astype(np.float32)
    sampler.set_descriptors(desc)
    rows, _ = sampler.batch(3, 0, 6)
    for first, second in zip(rows[0::2, 0], rows[1::2, 0]):
        candidates = np.flatnonzero(sampler._is_negative(first))
        candidates = candidates[np.isin(candidates, sampler.queries)]
        d = np.sum((desc[candidates] - desc[first]) ** 2, axis=1)
        assert second in set(candidates[np.argsort(d)[:2]])


def test_pair_batches_are_deterministic_and_consistent(scans):
    sampler = PairSampler(scans, SMALL.voxel, _pools(SMALL), augment=AugmentConfig())
    a, b = sampler.batch(7, 3, 3), sampler.batch(7, 3, 3)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["bev_p"].shape == (3, *SMALL.voxel.shape)
    assert a["gt_p"].shape == (3, *SMALL.feature_shape[:2])
    assert not (a["gt_p"] & ~a["mask_p"]).any()
    c = sampler.batch(7, 4, 3)
    assert any(not np.array_equal(a[k], c[k]) for k in a)


def test_pair_sampler_respects_distance(scans):
    sampler = PairSampler(scans, SMALL.voxel, _pools(SMALL), max_distance=60.0, far_fraction=0.0)
    pairs = sampler.draw_indices(np.random.default_rng(0), 200)
    for i, j in pairs:
        assert scans.seq[i] == scans.seq[j]
        assert np.linalg.norm(scans.positions[i] - scans.positions[j]) < 60.0


def test_triplets_have_true_revisits_and_far_negatives(scans):
    sampler = TripletSampler(scans, revisit_gap=10, revisit_query_fraction=1.0)
    batch = sampler.batch(0, 0, 16)
    assert batch.shape == (16, 13)
    pos, frames = scans.positions, scans.frames
    for row in batch:
        q, p, n = row[0], row[1:3], row[3:]
        assert np.all(scans.seq[p] == scans.seq[q])
        assert np.all(np.linalg.norm(pos[p] - pos[q], axis=1) < 10.0)
        assert np.any(np.abs(frames[p] - frames[q]) > 10), "no revisit positive"
        far = np.linalg.norm(pos[n] - pos[q], axis=1) > 50.0
        assert np.all(far | (scans.seq[n] != scans.seq[q]))


def test_hard_negative_mining_picks_close_descriptors(scans):
    sampler = TripletSampler(scans, hard_fraction=1.0, mine_pool=3)
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(len(scans), 8)).astype(np.float32)
    sampler.set_descriptors(desc)
    row = sampler.batch(1, 0, 1)[0]
    q, negs = row[0], row[3:]
    candidates = np.flatnonzero(sampler._is_negative(q))
    d = np.sum((desc[candidates] - desc[q]) ** 2, axis=1)
    closest = set(candidates[np.argsort(d)[:3]])
    assert set(negs) <= closest


def test_hard_positives_come_from_the_farther_half_in_descriptor_space(scans):
    sampler = TripletSampler(scans, revisit_gap=10, revisit_query_fraction=1.0, hard_positives=True)
    desc = np.random.default_rng(2).normal(size=(len(scans), 8)).astype(np.float32)
    uniform = sampler.batch(4, 0, 32)
    sampler.set_descriptors(desc)
    batch = sampler.batch(4, 0, 32)
    for row in batch:
        q, revisit, other = row[0], row[1], row[2]
        for p, pool in ((revisit, sampler.revisit[q]), (other, sampler.pos[q])):
            d = np.sum((desc[pool] - desc[q]) ** 2, axis=1)
            half = max(1, (len(pool) + 1) // 2)
            assert p in set(pool[np.argsort(-d, kind="stable")[:half]])
    assert not np.array_equal(uniform[:, 1:3], batch[:, 1:3])
    np.testing.assert_array_equal(batch, sampler.batch(4, 0, 32))


@pytest.mark.parametrize("mine_pool", [1, 3, 10_000])
def test_mining_pool_is_the_nearest_candidates_nearest_first(scans, mine_pool):
    sampler = TripletSampler(scans, mine_pool=mine_pool)
    desc = np.random.default_rng(mine_pool).normal(size=(len(scans), 8)).astype(np.float32)
    sampler.set_descriptors(desc)
    for q in (0, len(scans) // 2):
        candidates = np.flatnonzero(sampler._is_negative(q))
        d = np.sum((desc[candidates] - desc[q]) ** 2, axis=1)
        expected = candidates[np.argsort(d, kind="stable")[:mine_pool]]
        np.testing.assert_array_equal(sampler._mining_pool(q, candidates), expected)


def test_pretrained_export_round_trip(tmp_path):
    net = Network(TINY)
    params = net.init(jax.random.key(1))
    checkpointing.export_pretrained(tmp_path / "tiny", TINY, params, {"note": "test"})
    config, loaded = checkpointing.load_pretrained(str(tmp_path / "tiny"))
    assert config == TINY
    jax.tree.map(np.testing.assert_array_equal, params, loaded)
    with pytest.raises(FileNotFoundError, match="no pretrained weights"):
        checkpointing.load_pretrained("nope", root=tmp_path)


def test_pretrained_mismatch_is_a_clear_error(tmp_path):
    params = Network(TINY).init(jax.random.key(1))
    checkpointing.export_pretrained(tmp_path / "w", SMALL, params)
    with pytest.raises(checkpointing.CheckpointMismatchError, match="params.npz"):
        checkpointing.load_pretrained(str(tmp_path / "w"))


def test_pair_score_bce_prefers_scores_that_match_the_true_overlap():
    from c2f_jax.training.losses import pair_score_bce

    mask = np.ones((2, 4, 4), bool)
    gt_p = np.zeros((2, 4, 4), bool)
    gt_p[0] = True  # pair 0 overlaps fully, pair 1 not at all
    right = pair_score_bce(jnp.array([0.9, 0.1]), gt_p, gt_p, mask, mask)
    wrong = pair_score_bce(jnp.array([0.1, 0.9]), gt_p, gt_p, mask, mask)
    assert float(right) < float(wrong)
    np.testing.assert_allclose(float(right), -np.log(0.9), rtol=1e-5)


def test_recall_at_1_with_turned_query_views():
    """A place driven back to at a right angle: the plain descriptors miss it; a turned view of
    the query that equals the revisited scan's descriptor finds it, unless its penalty is too
    high."""
    from c2f_jax.training.cache import ScanSet
    from c2f_jax.training.evaluate import recall_at_1

    n = 80
    positions = np.stack([3.0 * np.arange(n), np.zeros(n)], axis=1)
    positions[-1] = (1.0, 1.0)  # the last scan, the only revisit, comes back to the first
    scans = ScanSet(
        np.zeros((n, 1), np.uint8),
        (8, 8, 1),
        np.tile(np.eye(4), (n, 1, 1)),
        positions,
        np.arange(n, dtype=np.float64),
        np.arange(n),
        np.zeros(n, np.int64),
        ["loop"],
    )
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(n, 2, 16))
    desc /= np.linalg.norm(desc, axis=-1, keepdims=True)
    desc[-1, 1] = desc[0, 0]
    desc[-1, 0] = -desc[0, 0]  # as it is, the query looks unlike its place
    assert recall_at_1(desc[:, 0], scans) == 0.0
    np.testing.assert_equal(recall_at_1(desc[:, :1], scans), recall_at_1(desc[:, 0], scans))
    assert recall_at_1(desc, scans, turn_penalty=0.1) == 1.0
    assert recall_at_1(desc, scans, turn_penalty=5.0) == 0.0
