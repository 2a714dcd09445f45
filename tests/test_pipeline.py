"""PlaceRecognizer: online results equal a straightforward batch reference; growth; exclusion."""

import dataclasses
import functools

import jax
import numpy as np
import pytest
from toyseq import ToySequence, tiny_network

from c2f_jax import metrics
from c2f_jax.descriptor import quarter_turns
from c2f_jax.model import Network
from c2f_jax.pipeline import GrowingStore, PlaceRecognizer
from c2f_jax.pipeline import RecognizerConfig as _RecognizerConfig
from c2f_jax.training.synthetic import SyntheticSequence
from c2f_jax.voxelize import voxelize_scan

EXCLUDE = 10


def RecognizerConfig(**settings) -> _RecognizerConfig:  # noqa: N802
    """The recognizer's config with the descriptor's first ``k`` verified (no Scan Context in
    the selection; ``tests/test_select_context.py`` tests that), no ``verify_shifts`` views
    (tested by their own test) and each verified tau kept as verified (``aligned_weight``,
    tested by its own tests), unless ``settings`` say."""
    plain = {"select_context_extra": 0, "verify_shifts": (), "aligned_weight": 0.0}
    return _RecognizerConfig(**{**plain, **settings})


@functools.lru_cache
def toy():
    seq = ToySequence()
    return seq, [seq[i] for i in range(len(seq))]


@functools.lru_cache
def online(mode: str, storage: str = "float32"):
    net, params = tiny_network()
    cfg = _RecognizerConfig.paper(
        mode=mode, k=4, num_ranked=6, exclude=EXCLUDE, threshold=0.5, chunk=8, storage=storage
    )
    rec = PlaceRecognizer(net, params, cfg)
    return rec, [rec.process(scan) for scan in toy()[1]]


@functools.lru_cache
def batch_reference():
    """All features and descriptors first, then numpy distances and net.verify of every pair."""
    net, params = tiny_network()
    scans = toy()[1]
    feats = np.concatenate(
        [net.encode(params, voxelize_scan(s.points, net.config.voxel)[None]) for s in scans]
    )
    descs = np.concatenate([net.describe(params, f[None]) for f in feats])
    dist = np.linalg.norm(descs[:, None] - descs[None], axis=-1)
    taus = np.stack([np.asarray(net.verify(params, feats[i], feats)[0]) for i in range(len(feats))])
    return descs, dist, taus


def test_empty_database_for_the_first_queries():
    _, results = online("cf")
    for r in results[: EXCLUDE + 1]:
        assert r.num_database == 0 and r.match == -1 and not r.accepted and r.closure is None
    assert results[EXCLUDE + 1].num_database == 1


def test_candidates_respect_the_exclusion_window():
    _, results = online("cf")
    for r in results:
        valid = r.candidates[r.candidates >= 0]
        assert (valid < r.index - EXCLUDE).all()
        assert len(valid) == min(6, r.num_database)
        assert len(set(valid.tolist())) == len(valid)


@pytest.mark.parametrize("mode", ["ad", "cf", "exhaustive"])
def test_online_equals_batch_reference(mode):
    descs, dist, taus = batch_reference()
    rec, results = online(mode)
    np.testing.assert_allclose(rec.descriptors, descs, atol=1e-5)
    for r in results[EXCLUDE + 1 :]:
        db = r.index - EXCLUDE
        ref_sorted = np.sort(dist[r.index, :db])[:6]
        got = r.candidates[r.candidates >= 0]
        np.testing.assert_allclose(r.distances[: len(got)], ref_sorted, atol=1e-4)
        np.testing.assert_allclose(dist[r.index, got], r.distances[: len(got)], atol=1e-4)
        if mode == "ad":
            assert np.isnan(r.taus).all() and r.match == got[0]
            continue
        verified = got[:4] if mode == "cf" else np.arange(db)
        np.testing.assert_allclose(r.ranking_scores[0], taus[r.index, verified].max(), atol=1e-5)
        np.testing.assert_allclose(
            r.taus[: len(got)][: len(verified)], taus[r.index, got][: len(verified)], atol=1e-5
        )
        assert r.accepted == (r.score >= 0.5)
        assert taus[r.index, r.match] == pytest.approx(r.score, abs=1e-5)


def test_exhaustive_ranks_every_database_scan_by_tau():
    _, _, taus = batch_reference()
    _, results = online("exhaustive")
    r = results[-1]
    expect = np.argsort(-taus[r.index, : r.index - EXCLUDE], kind="stable")[:6]
    np.testing.assert_allclose(taus[r.index, r.ranking], taus[r.index, expect], atol=1e-5)


def test_compact_storage_changes_taus_little():
    _, exact = online("cf")
    _, bf16 = online("cf", "bfloat16")
    a = np.concatenate([r.taus[:4] for r in exact[EXCLUDE + 5 :]])
    b = np.concatenate([r.taus[:4] for r in bf16[EXCLUDE + 5 :]])
    np.testing.assert_allclose(a, b, atol=2e-2)


def test_capacity_grows_geometrically_without_recompiling_each_insert():
    net, params = tiny_network()
    rec = PlaceRecognizer(
        net, params, RecognizerConfig(mode="cf", k=2, num_ranked=3, exclude=2, initial_capacity=4)
    )
    select_before = rec._kernels.select._cache_size()
    verify_before = rec._kernels.verify_at._cache_size()
    capacities = []
    for scan in toy()[1][:17]:
        rec.process(scan)
        capacities.append(rec.capacity)
    assert sorted(set(capacities)) == [4, 8, 16, 32]
    assert len(rec) == 17
    assert rec._kernels.select._cache_size() - select_before <= 4  # one per capacity bucket
    assert rec._kernels.verify_at._cache_size() - verify_before <= 4


def test_query_does_not_insert_and_add_does():
    net, params = tiny_network()
    rec = PlaceRecognizer(net, params, RecognizerConfig(mode="ad", k=1, num_ranked=3, exclude=0))
    scans = toy()[1]
    assert rec.add(scans[0]) == 0 and rec.add(scans[15]) == 1
    r = rec.query(scans[0])
    assert len(rec) == 2 and r.num_database == 2
    assert r.match == 0 and r.distances[0] == pytest.approx(0.0, abs=1e-3)
    assert rec.query(scans[0], exclude=2).num_database == 0


def test_an_ensemble_descriptor_searches_its_concatenated_heads():
    net, params = tiny_network()
    config = net.config
    wide = dataclasses.replace(config.descriptor, members=2)
    ensemble = Network(dataclasses.replace(config, descriptor=wide))
    other = net.init(jax.random.key(1))["descriptor"]
    joint = {**params, "descriptor": {"member0": params["descriptor"], "member1": other}}
    cfg = RecognizerConfig(
        mode="ad", k=2, num_ranked=3, exclude=0, select_turns=1, shifts=(), oblique=()
    )
    rec = PlaceRecognizer(ensemble, joint, cfg)
    assert rec.descriptors.shape == (0, 2 * config.descriptor.dim)
    scans = toy()[1]
    for i in (0, 15, 30):
        rec.add(scans[i])
    assert rec.descriptors.shape == (3, 2 * config.descriptor.dim)
    heads = [PlaceRecognizer(net, p, cfg) for p in (params, {**params, "descriptor": other})]
    for head in heads:
        for i in (0, 15, 30):
            head.add(scans[i])
    r = rec.query(scans[16])
    squared = np.mean([np.sum((h.descriptors - h.embed(scans[16])[1]) ** 2, -1) for h in heads], 0)
    np.testing.assert_array_equal(r.candidates, np.argsort(squared))
    np.testing.assert_allclose(r.distances, np.sqrt(np.sort(squared)), atol=1e-5)


def test_growing_store_keeps_rows_across_growth():
    store = GrowingStore(capacity=2)
    for i in range(5):
        store.append({"a": np.full(3, i, np.float32), "b": np.int32(i)})
    assert store.capacity == 8 and store.size == 5
    np.testing.assert_array_equal(np.asarray(store.data["a"][:5, 0]), np.arange(5))
    np.testing.assert_array_equal(np.asarray(store.data["b"][:5]), np.arange(5))


def test_bad_config():
    with pytest.raises(ValueError, match="mode"):
        RecognizerConfig(mode="fast")
    with pytest.raises(ValueError, match="k"):
        RecognizerConfig(k=0)
    with pytest.raises(ValueError, match="storage"):
        RecognizerConfig(storage="float8")
    with pytest.raises(ValueError, match="verify_turns"):
        RecognizerConfig(verify_turns=3)
    with pytest.raises(ValueError, match="verify_penalty"):
        RecognizerConfig(verify_penalty=-0.1)
    with pytest.raises(ValueError, match="nearest_steps >= 1, got 5, 7.5, 0"):
        RecognizerConfig(nearest_steps=0)
    with pytest.raises(ValueError, match="nearest_scans and nearest_beyond must be >= 0"):
        RecognizerConfig(nearest_beyond=-1.0)
    with pytest.raises(ValueError, match="aligned_weight must be in"):
        RecognizerConfig(aligned_weight=1.5)
    assert _RecognizerConfig().reverifies_aligned
    assert not _RecognizerConfig(mode="ad").reverifies_aligned
    assert not _RecognizerConfig(aligned_weight=0.0).reverifies_aligned


def test_paper_config_turns_every_addition_off():
    """The paper's recognizer describes and verifies the query as it is, selects by the
    descriptor alone and ranks by tau alone; options given on top are kept."""
    uses = ("aligns", "breaks_ties", "reverifies_aligned", "fuses_context", "reranks_context")
    uses += ("uses_context", "selects_oblique")
    assert all(getattr(_RecognizerConfig(), name) for name in uses)
    paper = _RecognizerConfig.paper()
    assert not any(getattr(paper, name) for name in uses)
    net, params = tiny_network()
    assert len(PlaceRecognizer(net, params, paper).view_headings) == 1
    assert len(PlaceRecognizer(net, params, _RecognizerConfig()).view_headings) == 10
    changed = _RecognizerConfig.paper(k=7, oblique=(45.0,))
    assert (changed.k, changed.oblique, changed.shifts, changed.aligned_weight) == (
        7,
        (45.0,),
        (),
        0.0,
    )


@pytest.mark.parametrize(
    "turns, verify_turns, describe_turns", [(2, 2, 1), (2, 1, 1), (1, 2, 1), (1, 1, 2), (1, 2, 4)]
)
def test_turned_views_in_the_pipeline(turns, verify_turns, describe_turns):
    """CF scores are the best tau over the query's ``verify_turns`` views (180 deg apart); the
    descriptor pools the model's ``turns`` views or sums the descriptors of ``describe_turns``
    views; the database keeps the plain feature."""
    net, _ = tiny_network()
    desc = dataclasses.replace(net.config.descriptor, turns=turns)
    net = Network(net.config.replace(descriptor=desc))
    params = net.init(jax.random.key(0))
    scans = toy()[1][:24]
    cfg = _RecognizerConfig.paper(
        mode="cf",
        k=3,
        num_ranked=3,
        exclude=4,
        verify_turns=verify_turns,
        describe_turns=describe_turns,
    )
    rec = PlaceRecognizer(net, params, cfg)
    results = [rec.process(s) for s in scans]
    bevs = np.stack([voxelize_scan(s.points, net.config.voxel) for s in scans])
    views4 = np.asarray(net.encode_turns(params, bevs, 4))
    views = views4[:, ::2]
    if turns == 2:
        want = np.asarray(net.describe(params, views))
    else:
        each = [
            np.asarray(net.describe(params, views4[:, t : t + 1]))
            for t in quarter_turns(describe_turns)
        ]
        total = np.sum(each, axis=0)
        want = total / np.linalg.norm(total, axis=1, keepdims=True)
    np.testing.assert_allclose(rec.descriptors, want, atol=1e-5)
    for r in results[-5:]:
        got = r.candidates[:3]
        per_view = [np.asarray(net.verify(params, v, views[got, 0])[0]) for v in views[r.index]]
        best = np.max(per_view, axis=0) if verify_turns == 2 else per_view[0]
        np.testing.assert_allclose(r.taus[:3], best, atol=1e-5)
        tau, turn = net.verify_turned(params, views[r.index], views[got, 0])
        np.testing.assert_allclose(tau, np.max(per_view, axis=0), atol=1e-6)
        np.testing.assert_array_equal(turn, np.argmax(per_view, axis=0))


def test_a_pooling_descriptor_refuses_summed_turns():
    net, _ = tiny_network()
    desc = dataclasses.replace(net.config.descriptor, turns=2)
    net = Network(net.config.replace(descriptor=desc))
    with pytest.raises(ValueError, match="already pools"):
        PlaceRecognizer(
            net,
            net.init(jax.random.key(0)),
            RecognizerConfig(
                describe_turns=2, select_turns=1, shifts=(), verify_shifts=(), oblique=()
            ),
        )
    with pytest.raises(ValueError, match="select_turns=1"):
        PlaceRecognizer(net, net.init(jax.random.key(0)), RecognizerConfig())
    with pytest.raises(ValueError, match="shifts=()"):
        PlaceRecognizer(net, net.init(jax.random.key(0)), RecognizerConfig(select_turns=1))
    with pytest.raises(ValueError, match="describe_turns"):
        RecognizerConfig(describe_turns=3)


@pytest.mark.parametrize("describe_turns, angle", [(2, np.pi), (4, np.pi / 2)])
def test_summed_turns_make_the_descriptor_invariant_to_those_turns(describe_turns, angle):
    """A scan and the same scan turned by 180 (or 90) degrees about the sensor get the same
    descriptor with ``describe_turns`` 2 (or 4), though the encoder is not equivariant."""
    net, params = tiny_network()
    points = toy()[1][5].points
    c, s = np.cos(angle), np.sin(angle)
    turned = points.copy()
    turned[:, 0], turned[:, 1] = (
        c * points[:, 0] - s * points[:, 1],
        s * points[:, 0] + c * points[:, 1],
    )

    def descriptor(cloud, turns):
        rec = PlaceRecognizer(
            net,
            params,
            _RecognizerConfig.paper(describe_turns=turns),
        )
        return np.asarray(rec.embed(cloud)[1])

    np.testing.assert_allclose(
        descriptor(points, describe_turns), descriptor(turned, describe_turns), atol=1e-5
    )
    assert not np.allclose(descriptor(points, 1), descriptor(turned, 1), atol=1e-3)


@pytest.mark.parametrize("select_turns", [1, 4])
def test_union_verifies_the_top_k_of_both_descriptors(select_turns):
    """The first list is the ``select_turns`` selection, the second the top ``k`` of the
    descriptor summed over 2 views; both are verified in one call."""
    net, params = tiny_network()
    k, penalty = 3, 0.05
    cfg = _RecognizerConfig.paper(
        mode="cf",
        k=k,
        num_ranked=6,
        exclude=EXCLUDE,
        union_turns=2,
        select_turns=select_turns,
        turn_penalty=penalty,
    )
    rec = PlaceRecognizer(net, params, cfg)
    scans = toy()[1]
    results = [rec.process(scan) for scan in scans]
    bev = np.stack([voxelize_scan(s.points, net.config.voxel) for s in scans])
    views = net.encode_turns(params, bev, 4)
    plain = np.asarray(net.describe_turned(params, views, 1))
    summed = np.asarray(net.describe_turned(params, views, 2))
    per_view = np.stack([np.asarray(net.describe(params, views[:, t])) for t in range(4)], 1)
    feats = np.asarray(views[:, 0])
    checked = widened = 0
    for i, r in enumerate(results):
        n = i - EXCLUDE
        if n < 2 * k:
            continue
        probes = per_view[i, :select_turns]
        turned = np.linalg.norm(plain[None, :n] - probes[:, None], axis=-1)
        turned[1:] += penalty
        first = np.argsort(turned.min(axis=0), kind="stable")[:k]
        second = np.argsort(np.linalg.norm(summed[:n] - summed[i], axis=1), kind="stable")[:k]
        assert list(r.candidates[:k]) == list(first)
        union = list(dict.fromkeys([*first, *second]))
        tau = np.asarray(net.verify(params, feats[i], feats[union])[0])
        assert r.num_verified == 2 * k
        assert set(r.ranking[: len(union)]) == set(union)
        np.testing.assert_allclose(r.ranking_scores[: len(union)], np.sort(tau)[::-1], atol=1e-4)
        ranked = r.ranking[r.ranking >= 0]
        assert len(r.ranking) == cfg.depth and len(set(ranked)) == len(ranked)
        checked += 1
        widened += len(union) > k
    assert checked > 10 and widened > 5


def test_union_needs_cf():
    net, params = tiny_network()
    with pytest.raises(ValueError, match="union_turns"):
        PlaceRecognizer(net, params, RecognizerConfig(mode="ad", union_turns=2))


def test_turned_query_views_find_a_scan_seen_turned():
    """With ``select_turns = 4`` a scan driven through at a right angle (the cloud turned by 90
    degrees about the sensor) finds the original: one of its turned views is that scan's BEV
    exactly, so its distance is the penalty alone, and nothing else is nearer."""
    net, params = tiny_network()
    scans = toy()[1][:12]
    points = scans[3].points
    turned = points.copy()
    turned[:, 0], turned[:, 1] = -points[:, 1], points[:, 0]
    penalty = 0.01
    cfg = RecognizerConfig(
        mode="cf",
        k=3,
        num_ranked=4,
        exclude=0,
        select_turns=4,
        turn_penalty=penalty,
        shifts=(),
        verify_shifts=(),
    )
    rec = PlaceRecognizer(net, params, cfg)
    plain = PlaceRecognizer(net, params, dataclasses.replace(cfg, select_turns=1))
    for scan in scans:
        rec.add(scan)
        plain.add(scan)
    result = rec.query(turned)
    assert result.candidates[0] == 3
    np.testing.assert_allclose(result.distances[0], penalty, atol=1e-3)
    assert plain.query(turned).distances[0] > 10 * penalty
    np.testing.assert_array_equal(rec.query(points).candidates, plain.query(points).candidates)


def test_select_turns_refuses_summed_descriptors():
    with pytest.raises(ValueError, match="select_turns"):
        RecognizerConfig(select_turns=4, describe_turns=2)
    RecognizerConfig(select_turns=4, union_turns=4)  # the union's second list is apart
    with pytest.raises(ValueError, match="turn_penalty"):
        RecognizerConfig(turn_penalty=-0.1)


def test_a_shifted_query_view_finds_the_scan_a_few_metres_behind():
    """The query's sensor is 4 m ahead of where database scan 3 was taken, heading unchanged:
    its view shifted back by 4 m is that scan's BEV exactly, so the scan is selected at
    distance 0 and verified against itself, which the query as it is does not achieve."""
    net, params = tiny_network()
    scans = toy()[1][:12]
    grid = lambda p: (np.round(np.asarray(p, np.float64) * 64) / 64).astype(np.float32)  # noqa: E731
    clouds = [grid(s.points) for s in scans]
    ahead = clouds[3].copy()
    ahead[:, 0] -= 4.0
    cfg = RecognizerConfig(mode="cf", k=3, num_ranked=4, exclude=0, shifts=(-4.0, 4.0))
    rec = PlaceRecognizer(net, params, cfg)
    plain = PlaceRecognizer(net, params, dataclasses.replace(cfg, shifts=(), verify_shifts=()))
    for cloud in clouds:
        rec.add(cloud)
        plain.add(cloud)
    result = rec.query(ahead)
    assert result.candidates[0] == 3
    np.testing.assert_allclose(result.distances[0], 0.0, atol=1e-3)
    assert plain.query(ahead).distances[0] > 0.01
    feat = net.encode(params, voxelize_scan(clouds[3], net.config.voxel)[None])
    self_tau = float(net.verify(params, feat[0], feat)[0][0])
    assert result.taus[0] >= self_tau - 1e-5
    np.testing.assert_array_equal(rec.shifted_views(ahead).shape, (2, *net.config.feature_shape))


def _with_and_without(cfg, clouds, query, **without):
    """``(recognizer, its result, the result of one with ``cfg`` changed by ``without``)`` for
    ``query`` against a database of ``clouds``."""
    net, params = tiny_network()
    rec = PlaceRecognizer(net, params, cfg)
    plain = PlaceRecognizer(net, params, dataclasses.replace(cfg, **without))
    for cloud in clouds:
        rec.add(cloud)
        plain.add(cloud)
    return rec, rec.query(query), plain.query(query)


def _self_tau(bev) -> float:
    """The tau of a BEV ``[X, Y, Z]`` with itself."""
    net, params = tiny_network()
    feat = net.encode(params, bev[None])
    return float(net.verify(params, feat[0], feat)[0][0])


def test_a_verify_shift_view_verifies_the_scan_8_m_behind_without_selecting():
    """The query's sensor is 8 m ahead of where database scan 3 was taken: its view of
    ``verify_shifts=(-8,)`` is that scan's BEV, so scan 3's tau is its tau with itself, while
    the candidates and their descriptor distances are those without the view."""
    net, _ = tiny_network()
    grid = lambda p: (np.round(np.asarray(p, np.float64) * 64) / 64).astype(np.float32)  # noqa: E731
    clouds = [grid(s.points) for s in toy()[1][:12]]
    ahead = clouds[3].copy()
    ahead[:, 0] -= 8.0
    cfg = RecognizerConfig(
        mode="cf", k=12, num_ranked=12, exclude=0, shifts=(-4.0,), verify_shifts=(-8.0,),
        oblique=(90.0,), select_oblique=True,
    )  # fmt: skip
    rec, result, before = _with_and_without(cfg, clouds, ahead, verify_shifts=())
    np.testing.assert_array_equal(result.candidates, before.candidates)
    np.testing.assert_allclose(result.distances, before.distances, atol=1e-6)
    assert result.view_taus.shape == (12, cfg.verify_turns + 1 + 1 + 1)
    np.testing.assert_allclose(result.view_taus[:, [0, 1, 2, 3, 4, 6]], before.view_taus, atol=1e-6)
    row = int(np.flatnonzero(result.candidates == 3)[0])
    self_tau = _self_tau(voxelize_scan(clouds[3], net.config.voxel))
    np.testing.assert_allclose(result.view_taus[row, 5], self_tau, atol=1e-5)
    assert rec.view_headings[5] == 0.0


def test_an_oblique_view_verifies_a_scan_seen_turned_between_quarter_turns():
    """The query is database scan 3 seen from its sensor turned -45 degrees (its points turned
    +45): the oblique view, the sensor turned +45 degrees, is that scan's BEV, so its tau is the scan's tau with itself, and
    the selection (which leaves oblique views out) is unchanged."""
    net, _ = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    a = np.radians(45.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    turned = (clouds[3][:, :3] @ rot.T).astype(np.float32)
    cfg = RecognizerConfig(
        mode="cf",
        k=12,
        num_ranked=12,
        exclude=0,
        shifts=(),
        verify_shifts=(),
        oblique=(45.0,),
        select_oblique=False,
    )
    rec, result, before = _with_and_without(cfg, clouds, turned, oblique=())
    np.testing.assert_array_equal(result.candidates, before.candidates)
    bev = np.asarray(voxelize_scan(clouds[3], net.config.voxel))
    back = np.asarray(rec._voxelize(turned, {}, shifted=True)[1])
    assert np.sum(back != bev) <= 0.01 * bev.sum()  # float rounding at cell borders only
    as_is = np.asarray(voxelize_scan(turned, net.config.voxel))
    assert np.sum(as_is != bev) > 0.3 * bev.sum()
    self_tau = _self_tau(bev)
    row = int(np.flatnonzero(result.candidates == 3)[0])
    np.testing.assert_allclose(result.taus[row], self_tau, atol=5e-3)
    assert np.all(result.taus >= before.taus - 1e-6)


def test_shifts_are_metres():
    assert RecognizerConfig(shifts=[-4, 4]).shifts == (-4.0, 4.0)
    assert RecognizerConfig(shifts=(), verify_shifts=()).shifts == ()
    with pytest.raises(ValueError, match="finite"):
        RecognizerConfig(shifts=(float("nan"),))
    assert RecognizerConfig(oblique=45).oblique == (45.0,)
    assert RecognizerConfig(verify_shifts=[-8, 8]).verify_shifts == (-8.0, 8.0)
    with pytest.raises(ValueError, match="verify_shifts must be finite"):
        RecognizerConfig(verify_shifts=(float("inf"),))
    with pytest.raises(ValueError, match="oblique must be finite degrees"):
        RecognizerConfig(oblique=(float("inf"),))
    with pytest.raises(ValueError, match="shifts=()"):
        RecognizerConfig(describe_turns=2, select_turns=1)
    with pytest.raises(ValueError, match="select_oblique=False"):
        RecognizerConfig(describe_turns=2, select_turns=1, shifts=(), verify_shifts=())
    RecognizerConfig(
        describe_turns=2, select_turns=1, shifts=(), verify_shifts=(), select_oblique=False
    )


def test_select_oblique_finds_a_scan_seen_turned_between_quarter_turns():
    """With ``select_oblique``, the query's oblique views join the probe (``turn_penalty``
    added): database scan 3 seen turned -45 degrees is selected first, at about the penalty,
    which the selection without them does not achieve."""
    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    a = np.radians(45.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    turned = (clouds[3][:, :3] @ rot.T).astype(np.float32)
    cfg = RecognizerConfig(
        mode="cf", k=3, num_ranked=4, exclude=0, shifts=(), verify_shifts=(), oblique=(45.0,)
    )
    rec = PlaceRecognizer(net, params, cfg)
    plain = PlaceRecognizer(net, params, dataclasses.replace(cfg, select_oblique=False))
    for cloud in clouds:
        rec.add(cloud)
        plain.add(cloud)
    result, before = rec.query(turned), plain.query(turned)
    assert result.candidates[0] == 3
    assert result.distances[0] == pytest.approx(cfg.turn_penalty, abs=0.02)
    assert before.distances[0] > result.distances[0] + 0.02
    assert rec._penalty.shape == (cfg.select_turns + 1,)


@pytest.mark.parametrize("penalty", [0.05, 10.0])
def test_verify_penalty_discounts_only_the_views_across_the_road(penalty):
    """Each candidate's tau is max(tau over the views along the road, tau over all - penalty):
    the query as it is, turned by 180 degrees and shifted is not discounted, turned by 90 and
    270 degrees and obliquely it is; a large penalty leaves the taus of the views along."""
    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:16]]
    base = RecognizerConfig(
        mode="cf",
        k=8,
        num_ranked=8,
        exclude=0,
        verify_turns=4,
        select_turns=4,
        shifts=(4.0,),
        oblique=(45.0,),
        select_oblique=False,
        tie_margin=0.0,
        context_weight=0.0,
    )
    recognizers = {
        "all": PlaceRecognizer(net, params, base),
        "along": PlaceRecognizer(
            net, params, dataclasses.replace(base, verify_turns=2, oblique=())
        ),
        "penalised": PlaceRecognizer(
            net, params, dataclasses.replace(base, verify_penalty=penalty)
        ),
    }
    for rec in recognizers.values():
        for cloud in clouds[:12]:
            rec.add(cloud)
    across_won = False
    for cloud in clouds[12:]:
        got = {name: rec.query(cloud) for name, rec in recognizers.items()}
        across_won |= bool(np.any(got["all"].taus > got["along"].taus + 1e-3))
        np.testing.assert_array_equal(got["penalised"].candidates, got["all"].candidates)
        np.testing.assert_array_equal(got["along"].candidates, got["all"].candidates)
        want = np.maximum(got["along"].taus, got["all"].taus - penalty)
        np.testing.assert_allclose(got["penalised"].taus, want, atol=1e-5)
    assert across_won  # a view across scores higher somewhere: not vacuous


def test_align_yaws_add_tie_break_views_only():
    """The query is database scan 3 with its points turned +30 degrees: a tie-break view turned
    by 30 degrees sees scan 3's own structure, so its peak against scan 3 is far sharper than
    with the quarter turns alone; the candidates and taus do not change."""
    from c2f_jax import alignment

    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    turned = (clouds[3][:, :3] @ rot.T).astype(np.float32)
    cfg = RecognizerConfig(
        mode="cf", k=12, num_ranked=12, exclude=0, shifts=(), verify_shifts=(), oblique=()
    )
    peaks, results = {}, {}
    for yaws in ((), (30.0,)):
        rec = PlaceRecognizer(net, params, dataclasses.replace(cfg, align_yaws=yaws))
        for cloud in clouds:
            rec.add(cloud)
        results[yaws] = rec.query(turned)
        spectra = rec._embed_query(turned, {})[3]["structure_views"]
        assert spectra.shape[0] == 4 + len(yaws)
        structure = rec._store.data["structure"][3:4]
        peaks[yaws] = float(alignment.phase_offsets(spectra, structure)[1][0])
    np.testing.assert_array_equal(results[()].candidates, results[(30.0,)].candidates)
    np.testing.assert_allclose(results[()].taus, results[(30.0,)].taus, atol=1e-6)
    assert peaks[(30.0,)] > 0.5 > 2 * peaks[()]


def test_context_weight_ranks_by_tau_minus_the_scan_context_distance():
    """With ``context_weight`` the candidates and taus stay those of tau alone; each verified
    candidate's Scan Context distance is the baseline's, and the ranking is by tau minus the
    weighted distance (a huge weight ranks by the distance: the query's own scan first)."""
    from c2f_jax.baselines import scan_context

    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    base = RecognizerConfig(
        mode="cf",
        k=8,
        num_ranked=8,
        exclude=0,
        shifts=(),
        verify_shifts=(),
        oblique=(),
        tie_margin=0.0,
    )
    recognizers = {w: PlaceRecognizer(net, params, dataclasses.replace(base, context_weight=w))
                   for w in (0.0, 0.5, 1e3)}  # fmt: skip
    for rec in recognizers.values():
        for cloud in clouds:
            rec.add(cloud)
    contexts = np.stack([scan_context.scan_context(c) for c in clouds])
    for q in (2, 7, 11):
        got = {w: rec.query(clouds[q]) for w, rec in recognizers.items()}
        assert got[0.0].context_distances is None
        for w in (0.5, 1e3):
            r = got[w]
            np.testing.assert_array_equal(r.candidates, got[0.0].candidates)
            np.testing.assert_allclose(r.taus, got[0.0].taus, atol=1e-6)
            want = scan_context.column_shift_distance(contexts[q], contexts[r.candidates])[0]
            np.testing.assert_allclose(r.context_distances, want, atol=1e-6)
            fused = r.taus - w * want
            assert set(r.ranking) == set(r.candidates)
            np.testing.assert_allclose(r.ranking_scores, np.sort(fused)[::-1], rtol=1e-6)
        assert got[1e3].match == q and got[1e3].context_distances.min() == pytest.approx(0.0)


def test_view_taus_are_each_query_views_tau_and_context_shifts_the_baselines():
    """``view_taus`` ``[R, T]`` holds each verified view's own tau (view 0: the query as it
    is, as ``Network.verify`` scores it; ``taus`` their maximum); ``context_shifts`` the
    Scan Context baseline's best column shift of each candidate."""
    from c2f_jax.baselines import scan_context

    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    cfg = RecognizerConfig(
        mode="cf", k=6, num_ranked=8, exclude=0, verify_turns=4, shifts=(4.0,),
        oblique=(45.0,), tie_margin=0.0, context_weight=0.5,
    )  # fmt: skip
    rec = PlaceRecognizer(net, params, cfg)
    for cloud in clouds:
        rec.add(cloud)
    feats = net.encode(params, np.stack([voxelize_scan(c, net.config.voxel) for c in clouds]))
    contexts = np.stack([scan_context.scan_context(c) for c in clouds])
    for q in (1, 8):
        r = rec.query(clouds[q])
        verified = r.candidates[: cfg.k]
        assert r.view_taus.shape == (cfg.num_ranked, 4 + 1 + 1)
        assert np.isnan(r.view_taus[cfg.k :]).all()
        np.testing.assert_allclose(r.view_taus[: cfg.k].max(1), r.taus[: cfg.k], atol=1e-6)
        own = net.verify(params, feats[q], feats[verified])[0]
        np.testing.assert_allclose(r.view_taus[: cfg.k, 0], own, atol=1e-4)
        want = scan_context.column_shift_distance(contexts[q], contexts[verified])[1]
        np.testing.assert_array_equal(r.context_shifts[: cfg.k], want)


def _turned_points(points: np.ndarray, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return (np.asarray(points)[:, :3] @ rot.T).astype(np.float32)


def test_headings_estimate_the_querys_turn_against_the_match():
    """The query is database scan 3 with its points turned by ``a`` (its sensor by ``-a``):
    the verified view that sees scan 3's own BEV is the one whose ``view_headings`` entry is
    ``-a``. Without Scan Context a heading is its best view's; with it, the best column shift
    within 25 degrees of that view's, so when the view is right (here: the one view verified,
    nearest the Scan Context heading) the heading of scan 3 is ``-a`` to a sector."""
    from c2f_jax.baselines import scan_context

    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    base = RecognizerConfig(
        mode="cf", k=12, num_ranked=12, exclude=0, shifts=(4.0,), oblique=(45.0,),
        tie_margin=0.0, context_weight=0.0, threshold=-1.0,
    )  # fmt: skip
    by_views = PlaceRecognizer(net, params, base)
    fused = dataclasses.replace(base, context_weight=0.5, verify_views=1)
    by_context = PlaceRecognizer(net, params, fused)
    headings = by_views.view_headings
    np.testing.assert_allclose(headings, [0, 90, 180, -90, 0, -45])
    own = net.encode(params, voxelize_scan(clouds[3], net.config.voxel)[None])[0]
    for turn in (90.0, -90.0, 180.0, 45.0):
        views = np.asarray(by_views._embed_query(_turned_points(clouds[3], turn), {})[2])
        nearest = np.argmin(np.abs(views - np.asarray(own)).mean(axis=(1, 2, 3)))
        assert headings[nearest] == metrics.wrap_degrees(-turn)
    for rec in (by_views, by_context):
        for cloud in clouds:
            rec.add(cloud)
    r = by_views.query(_turned_points(clouds[3], 90.0))
    view = int(np.flatnonzero(r.candidates == 3)[0])
    row = int(np.flatnonzero(r.ranking == 3)[0])
    assert r.headings[row] == headings[np.argmax(r.view_taus[view])]
    contexts = np.stack([scan_context.scan_context(c) for c in clouds])
    for turn in (90.0, 30.0, -160.0):
        query = _turned_points(clouds[3], turn)
        r = by_context.query(query)
        row = int(np.flatnonzero(r.ranking == 3)[0])
        assert abs(metrics.wrap_degrees(r.headings[row] + turn)) <= 6.0
        assert np.isnan(r.headings).sum() == 0  # all 12 verified
        assert r.closure.heading == r.headings[0]
        curves = scan_context.shift_distances(scan_context.scan_context(query), contexts[r.ranking])
        best = headings[np.nanargmax(r.view_taus, axis=1)]
        order = [int(np.flatnonzero(r.candidates == j)[0]) for j in r.ranking]
        np.testing.assert_allclose(r.headings, scan_context.heading_near(curves, best[order]))


def test_verify_views_verifies_each_candidate_against_the_views_nearest_its_heading():
    """With ``verify_views = n`` each candidate's ``view_taus`` hold exactly ``n`` taus, those
    of the views nearest its Scan Context heading, equal to the all-view recognizer's there;
    the candidates and the Scan Context distances do not change."""
    from c2f_jax.baselines import scan_context

    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    base = RecognizerConfig(
        mode="cf", k=8, num_ranked=8, exclude=0, shifts=(4.0,), oblique=(45.0, 135.0),
        tie_margin=0.0, context_weight=0.5,
    )  # fmt: skip
    every = PlaceRecognizer(net, params, base)
    nearest = PlaceRecognizer(net, params, dataclasses.replace(base, verify_views=2))
    for rec in (every, nearest):
        for cloud in clouds:
            rec.add(cloud)
    headings = every.view_headings
    for q, turn in ((2, 0.0), (5, 100.0), (9, -40.0)):
        query = _turned_points(clouds[q], turn)
        a, b = every.query(query), nearest.query(query)
        np.testing.assert_array_equal(a.candidates, b.candidates)
        np.testing.assert_allclose(a.context_distances, b.context_distances)
        rows = b.view_taus[: base.k]
        assert (~np.isnan(rows)).sum(axis=1).tolist() == [2] * base.k
        np.testing.assert_allclose(rows, np.where(np.isnan(rows), np.nan, a.view_taus[: base.k]),
                                   atol=1e-5)  # fmt: skip
        for row, heading in zip(rows, scan_context.shift_heading(b.context_shifts[: base.k])):
            gap = np.abs(metrics.wrap_degrees(headings - heading))
            assert gap[~np.isnan(row)].max() <= np.sort(gap)[1] + 1e-9
    with pytest.raises(ValueError, match="verify_views"):
        PlaceRecognizer(net, params, dataclasses.replace(base, verify_views=8))
    with pytest.raises(ValueError, match="verify_views"):
        RecognizerConfig(mode="ad", verify_views=2)


@pytest.mark.parametrize(
    "heading, x, y", [(0.0, 6.0, 0.0), (180.0, -3.0, 4.0), (30.0, 5.0, -5.0), (-100.0, -2.0, -7.0)]
)
def test_the_closure_pose_is_the_querys_sensor_in_the_matchs_frame(heading, x, y):
    """The query is database scan 3 seen from a sensor at ``(x, y)`` in scan 3's frame, turned
    by ``heading``: its translation is ``(x, y)`` within a cell of the structure image (3.1 m
    on the tiny grid) and, searched over ``pose_yaws``, its heading is found within a step
    (1.5 degrees), though the untrained network's own estimate is anywhere; without the search
    the translation holds, from the best structure view."""
    net, params = tiny_network()
    cloud = np.asarray(toy()[1][3].points, np.float32)[:, :3]
    query = _turned_points(cloud - np.array([x, y, 0.0], np.float32), -heading)
    searched = RecognizerConfig(mode="cf", k=4, exclude=0, threshold=-1.0)
    for config in (searched, dataclasses.replace(searched, pose_yaws=())):
        rec = PlaceRecognizer(net, params, config)
        rec.add(cloud)
        closure = rec.query(query).closure
        assert closure.match == 0
        np.testing.assert_allclose(closure.translation, (x, y), atol=3.2)
        if config.pose_yaws:
            assert abs(metrics.wrap_degrees(closure.heading - heading)) <= 1.5
    ad = PlaceRecognizer(net, params, dataclasses.replace(searched, mode="ad"))
    ad.add(cloud)
    closure = ad.query(query).closure
    assert np.isnan(closure.translation).all() and np.isnan(closure.heading)  # no structure


def test_nearest_scans_moves_a_far_match_to_the_nearest_scan_of_its_place():
    """A drive along a road (scans 2 m apart) and a query 8-12 m past its last database scan:
    with ``nearest_scans`` the match is the database scan nearest the query, its translation
    that scan's; the untrained network alone picks a farther one for at least one query."""
    seq = SyntheticSequence(num_scans=40, seed=1, spacing=2.0, density=600)
    net, params = tiny_network()
    base = _RecognizerConfig(mode="cf", k=4, exclude=0, threshold=-1.0)
    farther = 0
    for query in (16, 20):
        database = list(range(query - 12, query - 3))
        nearest = database[-1]  # 8 m behind the query (6-7 m for 20, on the way back)
        for reach in (0, 5):
            rec = PlaceRecognizer(net, params, dataclasses.replace(base, nearest_scans=reach))
            for i in database:
                rec.add(np.asarray(seq[i].points)[:, :3])
            result = rec.query(np.asarray(seq[query].points)[:, :3])
            match = database[result.match]
            if not reach:
                farther += match != nearest
                continue
            assert match == nearest
            true = metrics.relative_translation(seq.poses, [query], [match])[0]
            np.testing.assert_allclose(result.translation, true, atol=1.0)
            ranked = result.ranking[result.ranking >= 0]
            assert ranked[0] == result.match and len(set(ranked)) == len(ranked)
    assert farther >= 1


def test_nearest_steps_walk_a_far_match_along_the_drive_to_the_nearest_scan():
    """A drive along a road (scans 2 m apart) and queries 8 m past its last database scan, up
    to 36 m past its first, with a window of 2 scans (4 m): one step moves a far match at most
    4 m; walking it (``nearest_steps``) reaches the database scan nearest the query."""
    seq = SyntheticSequence(num_scans=40, seed=1, spacing=2.0, density=600)
    net, params = tiny_network()
    base = _RecognizerConfig(mode="cf", k=4, exclude=0, threshold=-1.0, nearest_scans=2)
    short = 0
    for query in (14, 16, 18):
        database = list(range(query - 4))  # the first leg, out along x; the last 8 m behind
        matches = {}
        for steps in (1, 12):
            rec = PlaceRecognizer(net, params, dataclasses.replace(base, nearest_steps=steps))
            for i in database:
                rec.add(np.asarray(seq[i].points)[:, :3])
            matches[steps] = rec.query(np.asarray(seq[query].points)[:, :3]).match
        assert matches[12] == database[-1]
        short += matches[1] != database[-1]
    assert short >= 1


@pytest.mark.parametrize("context_weight", [0.0, 0.7])
def test_aligned_weight_blends_each_tau_with_the_tau_of_the_aligned_query(context_weight):
    """The candidates are those of tau alone; each verified tau is ``(1 - w) tau + w
    tau_aligned``, and the query that is database scan 3 aligns with scan 3 as it is: its
    aligned tau is scan 3's tau against itself (the heading from the structure views nearest
    the verified one, alone and refined by Scan Context; one verified view, as random weights
    may score a turned view of a scan above the scan itself)."""
    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    base = RecognizerConfig(
        mode="cf",
        k=6,
        num_ranked=6,
        exclude=0,
        verify_turns=1,
        shifts=(),
        oblique=(),
        threshold=-1.0,
        context_weight=context_weight,
    )
    got = {}
    for weight in (0.0, 0.3, 1.0):
        rec = PlaceRecognizer(net, params, dataclasses.replace(base, aligned_weight=weight))
        for cloud in clouds:
            rec.add(cloud)
        got[weight] = rec.query(clouds[3])
    for weight in (0.3, 1.0):
        np.testing.assert_array_equal(got[weight].candidates, got[0.0].candidates)
    blend = 0.7 * got[0.0].taus + 0.3 * got[1.0].taus
    np.testing.assert_allclose(got[0.3].taus, blend, atol=1e-5)
    assert not np.allclose(got[1.0].taus, got[0.0].taus, atol=1e-3)
    feat = rec.embed(clouds[3])[0][:1]
    itself = float(net.verify(params, feat[0], feat)[0][0])
    at = int(np.flatnonzero(got[1.0].candidates == 3)[0])
    np.testing.assert_allclose(got[1.0].taus[at], itself, atol=1e-5)


def test_aligned_top_re_verifies_only_the_first_candidates_by_the_ranking_score():
    """``aligned_top=2``: the two candidates first by tau minus ``context_weight`` x Scan
    Context distance get the blend of every candidate re-verified (``aligned_top=0``); the
    others keep their tau."""
    net, params = tiny_network()
    clouds = [np.asarray(s.points, np.float32) for s in toy()[1][:12]]
    base = RecognizerConfig(
        mode="cf", k=6, num_ranked=6, exclude=0, shifts=(), oblique=(), threshold=-1.0
    )
    got = {}
    for weight, top in ((0.0, 0), (0.5, 0), (0.5, 2)):
        config = dataclasses.replace(base, aligned_weight=weight, aligned_top=top)
        rec = PlaceRecognizer(net, params, config)
        for cloud in clouds:
            rec.add(cloud)
        got[weight, top] = rec.query(clouds[5])
    plain, every, two = got[0.0, 0], got[0.5, 0], got[0.5, 2]
    score = plain.taus - base.context_weight * plain.context_distances
    first = np.argsort(-np.nan_to_num(score, nan=-np.inf), kind="stable")[:2]
    rest = np.setdiff1d(np.flatnonzero(~np.isnan(plain.taus)), first)
    assert len(rest) == 4
    np.testing.assert_allclose(two.taus[first], every.taus[first], atol=1e-5)
    np.testing.assert_allclose(two.taus[rest], plain.taus[rest], atol=1e-6)
    assert not np.allclose(every.taus[rest], plain.taus[rest], atol=1e-3)


def test_aligned_top_must_not_be_negative():
    with pytest.raises(ValueError, match="aligned_top must be >= 0"):
        RecognizerConfig(aligned_top=-1)
