"""``select_context_extra``: the descriptor's first k and a few more re-ranked with Scan Context
before the k candidates are verified."""

import dataclasses
import functools

import numpy as np
import pytest
from toyseq import ToySequence, tiny_network

from c2f_jax.baselines import scan_context
from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig, context_order

BASE = RecognizerConfig(
    mode="cf", k=4, num_ranked=10, exclude=0, shifts=(), verify_shifts=(), oblique=(),
    tie_margin=0.0, context_weight=0.5, select_context_extra=0,
)  # fmt: skip


@functools.lru_cache
def clouds():
    seq = ToySequence()
    return tuple(np.asarray(seq[i].points, np.float32) for i in range(12))


def filled(config: RecognizerConfig) -> PlaceRecognizer:
    net, params = tiny_network()
    rec = PlaceRecognizer(net, params, config)
    for cloud in clouds():
        rec.add(cloud)
    return rec


def test_context_order_sorts_the_fused_distance_padding_last():
    order = context_order([0.1, 0.2, 0.3, np.nan], [0.5, 0.0, 0.1, np.nan], 1.0)
    assert order.tolist() == [1, 2, 0, 3]
    assert context_order([0.1, 0.2], [0.3, 0.2], 0.0).tolist() == [0, 1]


@pytest.mark.parametrize("weight", [0.0, 1.0, 1e3])
def test_the_verified_candidates_are_the_first_k_of_the_fused_order(weight):
    """``candidates`` / ``distances`` stay the descriptor's; exactly the first ``k`` of its
    first ``k + extra`` by distance + weight x Scan Context distance are verified, with the
    taus and Scan Context distances a recognizer verifying all of them gives; weight 0 is the
    plain recognizer."""
    extra = 4
    reach = BASE.k + extra
    fused = filled(dataclasses.replace(
        BASE, select_context_extra=extra, select_context_weight=weight))  # fmt: skip
    every = filled(dataclasses.replace(BASE, k=reach))
    plain = filled(BASE)
    contexts = np.stack([scan_context.scan_context(c) for c in clouds()])
    for q in (1, 6, 11):
        got, ref, off = fused.query(clouds()[q]), every.query(clouds()[q]), plain.query(clouds()[q])
        np.testing.assert_array_equal(got.candidates, off.candidates)
        np.testing.assert_allclose(got.distances, off.distances)
        top = got.candidates[:reach]
        context = scan_context.column_shift_distance(contexts[q], contexts[top])[0]
        want = np.argsort(got.distances[:reach] + weight * context, kind="stable")[: BASE.k]
        verified = np.flatnonzero(~np.isnan(got.taus))
        assert sorted(verified) == sorted(want)
        np.testing.assert_allclose(got.taus[verified], ref.taus[verified], atol=1e-6)
        np.testing.assert_allclose(got.context_distances[verified], context[verified], atol=1e-6)
        assert set(got.ranking[: BASE.k]) == set(top[want])
        if weight == 0.0:
            np.testing.assert_array_equal(got.ranking, off.ranking)
        if weight == 1e3:
            assert q in top[want]  # its own scan: Scan Context distance 0


def test_with_the_union_the_extra_candidates_keep_their_scan_context():
    """``union_turns`` adds its candidates after the re-ranked ``k``; each verified candidate,
    of either list, has the Scan Context distance the baseline gives it."""
    rec = filled(dataclasses.replace(
        BASE, select_turns=1, union_turns=2, select_context_extra=3))  # fmt: skip
    contexts = np.stack([scan_context.scan_context(c) for c in clouds()])
    for q in (3, 9):
        got = rec.query(clouds()[q])
        pool = got.ranking[: got.num_verified]
        pool = pool[pool >= 0]
        assert len(pool) > BASE.k  # the union verified more than k
        verified = np.flatnonzero(~np.isnan(got.taus))
        want = scan_context.column_shift_distance(contexts[q], contexts[got.candidates[verified]])
        np.testing.assert_allclose(got.context_distances[verified], want[0], atol=1e-6)


def test_select_context_configs():
    with pytest.raises(ValueError, match="select_context_extra"):
        dataclasses.replace(BASE, select_context_extra=-1)
    with pytest.raises(ValueError, match="select_context_weight"):
        dataclasses.replace(BASE, select_context_weight=-1.0)
    assert dataclasses.replace(BASE, select_context_extra=30).depth == 34
    assert dataclasses.replace(BASE, select_context_extra=3).depth == 10  # num_ranked
    assert dataclasses.replace(BASE, select_context_extra=3, context_weight=0.0).uses_context
    ad = dataclasses.replace(BASE, mode="ad", select_context_extra=10, context_weight=0.0)
    assert not ad.reranks_context and not ad.uses_context and ad.depth == 10
    assert RecognizerConfig().select_context_extra == 10 and RecognizerConfig().depth == 35


def test_fewer_views_per_candidate_with_the_re_ranked_selection():
    """``verify_views`` picks each re-ranked candidate's views by its own Scan Context heading:
    every verified candidate has exactly that many taus, the others none."""
    rec = filled(dataclasses.replace(
        BASE, oblique=(45.0, 135.0), select_context_extra=3, verify_views=2))  # fmt: skip
    for q in (2, 8):
        got = rec.query(clouds()[q])
        counts = (~np.isnan(got.view_taus)).sum(axis=1)
        verified = ~np.isnan(got.taus)
        assert verified.sum() == BASE.k
        assert (counts[verified] == 2).all() and (counts[~verified] == 0).all()
