"""Stage-3 ranking: candidate lists by the evaluation protocol, the listwise loss, its batches."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from nets_helpers import tiny_net, tiny_params

from c2f_jax import metrics
from c2f_jax.config import get_config
from c2f_jax.training import steps
from c2f_jax.training.cache import load_scan_set
from c2f_jax.training.evaluate import encode_set, turned_grids
from c2f_jax.training.head import FeaturePairs
from c2f_jax.training.losses import listwise_softmax
from c2f_jax.training.ranking import (
    RankingData,
    candidate_lists,
    choice_recall,
    choose_subset,
    listed_views,
    probe_descriptors,
    query_views,
    revisit_queries,
    shift_cells,
    view_penalties,
)
from c2f_jax.voxelize import shift_grid, voxelize_shifted

TINY = get_config("tiny")


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """Two out-and-back drives long enough for 6-candidate lists beyond the 50-scan window."""
    sources = ["synthetic:5:120", "synthetic:6:100"]
    return load_scan_set(sources, TINY.voxel, root=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def ranked(scans):
    net, params = tiny_net(), tiny_params()
    pairs = FeaturePairs(net, params, scans)
    desc = pairs.descriptors(net, params)
    lists = candidate_lists(desc, scans, k=6, inject=True)
    views = query_views(net, params, scans, pairs.feats, revisit_queries(scans))
    return net, params, desc, RankingData(pairs.feats, lists, views)


def views_of(net, params, scans, data, shifts=(), oblique=()):
    """The revisit queries' views with ``shifts`` / ``oblique``, on ``data``'s features."""
    return query_views(net, params, scans, data.feats, revisit_queries(scans), shifts, oblique)


def test_lists_follow_the_evaluation_protocol(scans, ranked):
    _, _, desc, _ = ranked
    lists = candidate_lists(desc, scans, k=6)
    for q, cands, pos in zip(*lists[:3]):
        same = np.flatnonzero(scans.seq == scans.seq[q])
        database = same[same < q - metrics.EXCLUDE]
        dist = np.sum((desc[database] - desc[q]) ** 2, axis=1)
        np.testing.assert_array_equal(cands, database[np.argsort(dist)[:6]])
        near = np.linalg.norm(scans.positions[cands, :2] - scans.positions[q, :2], axis=1)
        np.testing.assert_array_equal(pos, near < metrics.RADIUS)
    xy = [scans.positions[scans.seq == s][:, :2] for s in np.unique(scans.seq)]
    revisit_queries = sum(int(metrics.revisits(p).sum()) for p in xy)
    assert 0 < len(lists.queries) <= revisit_queries and not lists.injected.any()


def test_turned_lists_select_by_the_nearest_view(scans, ranked):
    """With probes, a list is the top k of the smallest distance over the query's views,
    ``turn_penalty`` added for a turned one; one view per query gives the plain lists."""
    net, params, desc, data = ranked
    queries = revisit_queries(scans)
    probes = probe_descriptors(net, params, views_of(net, params, scans, data), desc, 4)
    assert probes.shape == (len(queries), 4, desc.shape[1])
    np.testing.assert_array_equal(probes[:, 0], desc[queries])
    assert not np.allclose(probes[:, 1], probes[:, 0], atol=1e-3)
    plain = candidate_lists(desc, scans, k=6)
    alone = candidate_lists(desc, scans, k=6, probes=(queries, probes[:, :1]), turn_penalty=9.0)
    np.testing.assert_array_equal(alone.candidates, plain.candidates)
    penalty = 0.02
    lists = candidate_lists(desc, scans, k=6, probes=(queries, probes), turn_penalty=penalty)
    row_of = {int(q): r for r, q in enumerate(queries)}
    for q, cands in zip(lists.queries, lists.candidates):
        same = np.flatnonzero(scans.seq == scans.seq[q])
        database = same[same < q - metrics.EXCLUDE]
        views = probes[row_of[int(q)]]
        dist = np.linalg.norm(desc[database][None] - views[:, None], axis=-1)
        dist[1:] += penalty
        np.testing.assert_array_equal(cands, database[np.argsort(dist.min(0), kind="stable")[:6]])
    changed = sum(not np.array_equal(a, b) for a, b in zip(lists.candidates, plain.candidates))
    assert np.array_equal(lists.queries, plain.queries) and changed > 0


def test_shifted_probes_are_the_descriptors_of_the_moved_grids(scans, ranked):
    """Shifted views follow the turned ones, are described from the grid moved by whole cells,
    and select with no penalty (the pipeline's per-view penalties)."""
    net, params, desc, data = ranked
    cell = TINY.voxel.cell_size[0]
    cells = shift_cells(net, (-4.0, 4.0))
    assert cells == (-round(4.0 / cell), round(4.0 / cell)) and cells[1] > 0
    views = views_of(net, params, scans, data, cells)
    probes = probe_descriptors(net, params, views, desc, 2)
    queries = views.queries
    assert probes.shape == (len(queries), 4, desc.shape[1])
    np.testing.assert_array_equal(probes[:, 0], desc[queries])
    turned = np.rot90(scans.bev(queries[:6]), 2, (1, 2))
    want = np.asarray(net.describe(params, net.encode(params, turned)[:, None]))
    np.testing.assert_allclose(probes[:6, 1], want, atol=2e-3)  # float16 features
    moved = shift_grid(scans.bev(queries[:6]), cells[1])
    want = np.asarray(net.describe(params, net.encode(params, moved)[:, None]))
    np.testing.assert_allclose(probes[:6, 3], want, atol=2e-3)
    np.testing.assert_array_equal(view_penalties(2, 2, 0.3), [0.0, 0.3, 0.0, 0.0])
    np.testing.assert_array_equal(view_penalties(4, 0, 0.3), [0.0, 0.3, 0.3, 0.3])


def test_ranking_views_hold_the_shifted_queries(scans, ranked):
    net, params, _, data = ranked
    cells = shift_cells(net, (4.0,))
    shifted = RankingData(data.feats, data.lists, views_of(net, params, scans, data, cells))
    assert shifted.views.shape == (len(data), 5, *TINY.feature_shape)
    np.testing.assert_array_equal(shifted.views[:, :4], data.views)
    moved = shift_grid(scans.bev(data.lists.queries[:3]), cells[0])
    want = np.asarray(net.encode(params, moved)).astype(np.float16)
    np.testing.assert_allclose(shifted.views[:3, 4], want, atol=2e-3)


def test_turned_grids_turn_as_the_pipelines_oblique_views():
    """A grid re-voxelized turned by 90 degrees is the quarter-turned grid (here exactly; a
    re-sampled point on a cell boundary may land a voxel over) and nearly the pipeline's view
    (``voxelize_shifted`` with that yaw); a 45-degree turn and back keeps most cells."""
    rng = np.random.default_rng(3)
    points = rng.uniform([-40, -40, -3], [40, 40, 2], (3000, 3)).astype(np.float32)
    grid = np.asarray(voxelize_shifted(points, np.ones(len(points), bool), [(0, 0, 0)], TINY.voxel))
    pipeline = np.asarray(
        voxelize_shifted(points, np.ones(len(points), bool), [(0, 0, np.pi / 2)], TINY.voxel)
    )
    turned = turned_grids(grid, TINY.voxel, 90.0)
    np.testing.assert_array_equal(turned, np.rot90(grid, -1, (1, 2)))
    assert np.mean(turned == pipeline) > 0.97
    oblique = turned_grids(grid, TINY.voxel, 45.0)
    back = turned_grids(oblique, TINY.voxel, -45.0)
    assert 0.8 < oblique.sum() / grid.sum() < 1.6
    assert (back & grid).sum() > 0.5 * grid.sum()


def test_oblique_probes_follow_the_shifted_ones_penalised_as_turns(scans, ranked):
    """Oblique views come last in a query's probe and in its verified views; one turned 90
    degrees is the quarter-turned view; they select with the turned views' penalty."""
    net, params, desc, data = ranked
    cells = shift_cells(net, (4.0,))
    views = views_of(net, params, scans, data, cells, (45.0, 90.0))
    probes = probe_descriptors(net, params, views, desc, 4)
    assert probes.shape == (len(views.queries), 7, desc.shape[1])
    close = np.isclose(probes[:, 6], probes[:, 3], atol=2e-3).all(axis=1)
    assert close.mean() > 0.9  # re-sampled points on a cell boundary may move a voxel over
    assert not np.allclose(probes[:, 5], probes[:, 0], atol=1e-3)
    np.testing.assert_array_equal(view_penalties(4, 1, 0.3, 2), [0, 0.3, 0.3, 0.3, 0, 0.3, 0.3])
    oblique = RankingData(data.feats, data.lists, views_of(net, params, scans, data, (), (90.0,)))
    assert oblique.views.shape == (len(data), 5, *TINY.feature_shape)
    same = np.isclose(oblique.views[:, 4], oblique.views[:, 3], atol=2e-3).all(axis=(1, 2, 3))
    assert same.mean() > 0.9  # re-sampled points on a cell boundary may move a voxel over


def test_ranking_views_are_the_selections_views(scans, ranked):
    """A list query's verified views are the rows of the views that selected it (encoded
    once), and a scan without views is a clear error."""
    net, params, _, data = ranked
    views = views_of(net, params, scans, data, (), (45.0,))
    ranking = RankingData(data.feats, data.lists, views)
    rows = views.rows(data.lists.queries)
    np.testing.assert_array_equal(ranking.views, views.feats[rows])
    np.testing.assert_array_equal(views.queries[rows], data.lists.queries)
    np.testing.assert_array_equal(ranking.views[:, :4], data.views)
    not_a_query = np.setdiff1d(np.arange(len(scans)), views.queries)[:1]
    with pytest.raises(KeyError, match="no encoded query views"):
        views.rows(not_a_query)


def test_listed_views_keep_only_the_listed_queries(scans, ranked):
    """Encoded a few queries at a time, the lists are those of all the views at once and the
    views kept are exactly the listed queries' ones: with a descriptor that knows the places,
    the lists that teach nothing (all candidates right) and their views are dropped."""
    net, params, desc, data = ranked
    every = views_of(net, params, scans, data, (1,))
    probes = (every.queries, probe_descriptors(net, params, every, desc, 4))
    penalty = view_penalties(4, 1, 0.05)
    whole = candidate_lists(desc, scans, 6, probes=probes, turn_penalty=penalty)
    lists, views = listed_views(
        net, params, scans, data.feats, desc, 6, False, 4, (1,), (), 0.05, chunk=7
    )
    for got, want in zip(lists, whole):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(views.feats, every.feats[every.rows(lists.queries)])
    knows = scans.positions[:, :2] + 0.01 * np.arange(len(scans))[:, None]
    lists, views = listed_views(net, params, scans, data.feats, knows, 6, True, chunk=7)
    for got, want in zip(lists, candidate_lists(knows, scans, 6, inject=True)):
        np.testing.assert_array_equal(got, want)
    assert 0 < len(lists.queries) < len(every.queries)
    np.testing.assert_array_equal(views.queries, lists.queries)
    np.testing.assert_array_equal(views.feats, every.feats[every.rows(lists.queries), :4])
    assert RankingData(data.feats, lists, views).views is views.feats


def test_injected_lists_hold_a_positive_and_a_negative(scans, ranked):
    lists = ranked[3].lists
    assert len(lists.queries) and lists.positive.any(1).all() and (~lists.positive).any(1).all()
    for q, cands, added in zip(lists.queries, lists.candidates, lists.injected):
        if added:
            same = np.flatnonzero(scans.seq == scans.seq[q])
            database = same[same < q - metrics.EXCLUDE]
            near = np.linalg.norm(scans.positions[database, :2] - scans.positions[q, :2], axis=1)
            assert cands[-1] == database[np.argmin(near)]


def test_no_revisit_is_a_clear_error(tmp_path):
    short = load_scan_set(["synthetic:7:40"], TINY.voxel, root=tmp_path)
    with pytest.raises(ValueError, match="synthetic-7.*revisit"):
        candidate_lists(np.zeros((len(short), 4)), short, k=3)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.booleans(), min_size=2, max_size=30).filter(any), st.integers(1, 30))
def test_a_subset_always_holds_a_positive(flags, size):
    positive = np.array(flags)
    cols, pos = choose_subset(positive, size, np.random.default_rng(len(flags) + size))
    assert len(cols) == min(size, len(flags)) and len(set(cols)) == len(cols)
    assert pos.any()
    np.testing.assert_array_equal(pos, positive[cols])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 9))
def test_listwise_softmax_is_the_cross_entropy_of_the_positive_mass(seed, k):
    rng = np.random.default_rng(seed)
    scores = rng.uniform(0, 1, (3, k))
    positive = rng.random((3, k)) < 0.4
    positive[:, 0] = True
    p = np.exp(scores / 0.1)
    want = -np.mean(np.log((p * positive).sum(1) / p.sum(1)))
    got = float(listwise_softmax(jnp.asarray(scores), jnp.asarray(positive), 0.1))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    grad = jax.grad(lambda s: listwise_softmax(s, jnp.asarray(positive), 0.1))(jnp.asarray(scores))
    assert (np.asarray(grad)[positive] <= 1e-7).all() and (np.asarray(grad)[~positive] >= 0).all()


def test_ranking_loss_is_the_loss_of_the_pipelines_taus(ranked):
    """The vmapped batch loss equals the loss of net.verify_turned's taus, list by list."""
    net, params, _, data = ranked
    batch = data.batch(seed=0, step=3, queries=3, size=4)
    assert batch["query_views"].shape == (3, 4, *TINY.feature_shape)
    assert batch["cand_feats"].shape == (3, 4, *TINY.feature_shape)
    assert batch["positive"].any(1).all()
    tau = np.stack(
        [
            np.asarray(net.verify_turned(params, v, c)[0])
            for v, c in zip(batch["query_views"], batch["cand_feats"])
        ]
    )
    want = float(listwise_softmax(jnp.asarray(tau), jnp.asarray(batch["positive"]), 0.05))
    got = float(steps.ranking_loss(net, params, batch, 0.05))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    again = data.batch(seed=0, step=3, queries=3, size=4)
    jax.tree.map(np.testing.assert_array_equal, batch, again)


def test_the_ranking_term_is_learned(ranked):
    """Steps of the stage-3 step on one fixed batch lower its ranking loss."""
    net, params, _, data = ranked
    rank = data.batch(seed=1, step=0, queries=4, size=5)
    h, w, _ = TINY.feature_shape
    pairs = dict(
        feat_p=rank["cand_feats"][:, 0],
        feat_q=rank["cand_feats"][:, 1],
        mask_p=np.ones((4, h, w), np.float32),
        mask_q=np.ones((4, h, w), np.float32),
        gt_p=np.zeros((4, h, w), np.float32),
        gt_q=np.zeros((4, h, w), np.float32),
    )
    tx = steps.make_optimizer(3e-3, 40, 1, 0.0, 1.0)
    state = steps.init_state(params, tx, ("overlap",), 0)
    step = steps.make_stage1_step(net, tx, False, 0.0, ("overlap",), rank_weight=1.0)
    before = float(steps.ranking_loss(net, params, rank, 0.05))
    for _ in range(40):
        state, _ = step(state, {**pairs, "rank": rank})
    after = float(steps.ranking_loss(net, state["params"], rank, 0.05))
    assert after < 0.7 * before


def test_choice_recall_counts_the_highest_tau(ranked):
    net, params, _, data = ranked
    rows = np.arange(min(5, len(data)))
    hits = []
    for r in rows:
        cands = data.feats[data.lists.candidates[r]]
        tau = np.max([np.asarray(net.verify(params, v, cands)[0]) for v in data.views[r]], 0)
        hits.append(data.lists.positive[r][np.argmax(tau)])
    assert choice_recall(net, params, data, rows) == pytest.approx(np.mean(hits))


def test_encoding_a_set_shows_its_progress_and_is_batch_independent(scans, capsys):
    net, params = tiny_net(), tiny_params()
    subset = scans.subset(np.arange(40))
    feats, masks = encode_set(net, params, subset, batch=16, turn=1)
    assert "encoding 40 scans (turn 1)" in capsys.readouterr().err
    one_batch, one_masks = encode_set(net, params, subset, batch=40, turn=1)
    assert capsys.readouterr().err == ""
    np.testing.assert_allclose(feats, one_batch, atol=1e-5)
    np.testing.assert_array_equal(masks, one_masks)
