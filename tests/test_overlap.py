import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from nets_helpers import random_bev, tiny_net, tiny_params

from c2f_jax import compact, overlap
from c2f_jax.config import get_config
from c2f_jax.model import Network


@pytest.fixture(scope="module")
def feats():
    net, params = tiny_net(), tiny_params()
    return np.asarray(
        net.encode(
            params, np.concatenate([random_bev(2, seed=5), random_bev(1, seed=6, empty_rows=20)])
        )
    )


def reference_pair(p, fp, fq, mp, mq, temperature=0.0):
    """The paper's formula, computed directly (no precomputation, no folding).

    ``temperature > 0``: similarity attention, ``softmax(t cos(q - mean q, k - mean k))``.
    """

    def unit(x, m):
        x = x - (x * m[:, None]).sum(0) / m.sum()
        return x / np.sqrt((x * x).sum(-1, keepdims=True) + 1e-6)

    def conv(x, k, b):
        y = jax.lax.conv_general_dilated(
            x[None], k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
        return y[0] + b

    def side(fa, fb, ma, mb):
        h, w, c = fa.shape
        a, b = (fa * ma[..., None]).reshape(h * w, c), (fb * mb[..., None]).reshape(h * w, c)
        q, k = a @ p["query"] + p["query_bias"], b @ p["key"] + p["key_bias"]
        if temperature > 0:
            q, k = unit(q, ma.reshape(-1)), unit(k, mb.reshape(-1))
            sim = temperature * q @ k.T
        else:
            sim = q @ k.T / np.sqrt(q.shape[-1])
        logits = jnp.where(mb.reshape(-1)[None] > 0, sim, -np.inf)
        att = jax.nn.softmax(logits, axis=-1) @ (b @ p["value"] + p["value_bias"])
        hidden = jax.nn.relu(a @ p["own"] + p["own_bias"] + att)  # W1 split: own half, value half
        r = (a + hidden @ p["out"] + p["out_bias"]) * ma.reshape(-1, 1)
        y = jax.nn.relu(conv(r.reshape(h, w, c), p["conv1"], p["conv1_bias"])) * ma[..., None]
        return jax.nn.sigmoid(conv(y, p["conv2"], p["conv2_bias"])[..., 0]) * ma

    gp, gq = side(fp, fq, mp, mq), side(fq, fp, mq, mp)
    return 0.5 * (gp.sum() / mp.sum() + gq.sum() / mq.sum()), gp, gq


def test_regrouped_head_matches_paper_formula(feats):
    net, params = tiny_net(), tiny_params()
    masks = np.asarray(net.feature_mask(feats)).astype(np.float32)
    tau, gq, gc = net.verify(params, feats[0], feats[1:])
    for i in (1, 2):
        ref_tau, ref_p, ref_q = reference_pair(
            params["overlap"], feats[0], feats[i], masks[0], masks[i]
        )
        np.testing.assert_allclose(tau[i - 1], ref_tau, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(gq[i - 1], ref_p, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(gc[i - 1], ref_q, rtol=1e-4, atol=1e-5)


def test_tau_in_unit_interval_and_symmetric(feats):
    net, params = tiny_net(), tiny_params()
    tau_pq, map_p, map_q = net.verify(params, feats[0], feats)
    assert np.all((np.asarray(tau_pq) >= 0) & (np.asarray(tau_pq) <= 1))
    for i in range(len(feats)):
        tau_qp, map_q2, map_p2 = net.verify(params, feats[i], feats[:1])
        np.testing.assert_allclose(tau_qp[0], tau_pq[i], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(map_p2[0], map_p[i], rtol=1e-4, atol=1e-6)


def test_maps_zero_at_empty_cells_and_empty_cells_change_nothing(feats):
    net, params = tiny_net(), tiny_params()
    masks = np.asarray(net.feature_mask(feats))
    assert not masks.all()
    tau, map_q, map_c = (np.asarray(x) for x in net.verify(params, feats[0], feats))
    assert np.all(map_q[:, ~masks[0]] == 0) and np.all(map_c[~masks] == 0)
    noise = np.random.default_rng(0).normal(size=feats.shape).astype(np.float32) * 5
    dirty = np.where(masks[..., None], feats, noise)
    entries = net.prepare_candidate(params, dirty, masks)
    query = net.prepare_candidate(params, dirty[0], masks[0])
    tau2, map_q2, map_c2 = jax.vmap(
        lambda c: overlap.pair_verify(params["overlap"], query, c, (8, 8))
    )(entries)
    np.testing.assert_allclose(tau2, tau, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(map_c2, map_c, rtol=1e-4, atol=1e-6)
    lp, lq = net.overlap_logits(params, dirty[:1], dirty[1:2], masks[:1], masks[1:2])
    clean_p, _ = net.overlap_logits(params, feats[:1], feats[1:2])
    np.testing.assert_allclose(
        np.asarray(lp)[:, masks[0]], np.asarray(clean_p)[:, masks[0]], rtol=1e-4, atol=1e-5
    )


def test_empty_scan_scores_zero_on_its_side(feats):
    net, params = tiny_net(), tiny_params()
    empty = np.zeros_like(feats[:1])
    tau, map_q, map_c = net.verify(params, feats[0], empty)
    assert np.all(np.asarray(map_c) == 0)
    assert 0 <= float(tau[0]) <= 0.5


@pytest.mark.parametrize(("fmt", "tol"), [("float32", 1e-6), ("bfloat16", 2e-2), ("int8", 1e-2)])
def test_compact_entries_verify_close(feats, fmt, tol):
    net, params = tiny_net(), tiny_params()
    entry = net.prepare_candidate(params, feats)
    ref = np.asarray(net.verify(params, feats[0], feats)[0])
    small = compact.compress(entry, fmt)
    assert compact.nbytes(small) <= compact.nbytes(entry)
    np.testing.assert_allclose(net.verify(params, feats[0], small)[0], ref, atol=tol)


def test_pack_occupied_round_trip(feats):
    net, params = tiny_net(), tiny_params()
    for fmt in ("float32", "int8"):
        entry = compact.compress(net.prepare_candidate(params, feats[2]), fmt)
        packed = compact.pack_occupied(entry)
        restored = compact.unpack_occupied(packed)
        assert sum(v.nbytes for v in packed.values()) < compact.nbytes(entry)
        a, b = compact.decompress(restored), compact.decompress(entry)
        np.testing.assert_array_equal(np.sort(a.valid), np.sort(b.valid))
        rows_a, rows_b = np.asarray(a.valid) > 0, np.asarray(b.valid) > 0
        for x, y in zip(a, b):
            np.testing.assert_allclose(np.asarray(x)[rows_a], np.asarray(y)[rows_b])


def test_max_cells_keeps_nearest_cells_and_equals_dropping_the_rest(feats):
    cfg = get_config("tiny")
    cap = 20
    capped = Network(cfg.replace(overlap=dataclasses.replace(cfg.overlap, max_cells=cap)))
    net, params = tiny_net(), tiny_params()
    masks = np.asarray(net.feature_mask(feats))
    assert masks.sum(axis=(1, 2)).min() > cap
    entry = capped.prepare_candidate(params, feats)
    assert entry.query.shape[1] == cap and np.all(np.asarray(entry.valid) == 1)
    kept = np.zeros(masks.shape, bool).reshape(len(feats), -1)
    for i, cells in enumerate(np.asarray(entry.cells)):
        kept[i, cells] = True
    kept = kept.reshape(masks.shape)
    ii, jj = np.meshgrid(np.arange(8) - 3.5, np.arange(8) - 3.5, indexing="ij")
    dist = ii**2 + jj**2
    for i in range(len(feats)):
        assert kept[i][masks[i]].sum() == cap and not kept[i][~masks[i]].any()
        assert dist[kept[i]].max() <= dist[masks[i] & ~kept[i]].min()
    tau, mq, mc = capped.verify(params, feats[0], feats)
    dropped = feats * kept[..., None]
    ref_tau, ref_q, ref_c = net.verify(params, dropped[0], dropped)
    np.testing.assert_allclose(tau, ref_tau, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mc, ref_c, rtol=1e-4, atol=1e-6)


def test_stack_and_take_build_candidate_batches(feats):
    net, params = tiny_net(), tiny_params()
    singles = [compact.compress(net.prepare_candidate(params, f), "bfloat16") for f in feats]
    db = compact.stack(singles)
    idx = np.array([2, 0, -1])
    tau = np.asarray(net.verify(params, feats[0], compact.take(db, idx))[0])
    ref = np.asarray(net.verify(params, feats[0], feats[[2, 0, 0]].astype(np.float32))[0])
    np.testing.assert_allclose(tau, ref, atol=2e-2)
    with pytest.raises(ValueError, match="no entries"):
        compact.stack([])


def test_compress_rejects_unknown_format(feats):
    with pytest.raises(ValueError, match="float16"):
        compact.compress(tiny_net().prepare_candidate(tiny_params(), feats[0]), "float16")


def similarity_net(temperature: float = 10.0) -> Network:
    base = get_config("tiny")
    return Network(
        dataclasses.replace(
            base, overlap=dataclasses.replace(base.overlap, similarity_temperature=temperature)
        )
    )


def test_similarity_attention_matches_direct_formula_and_is_symmetric(feats):
    net = similarity_net(10.0)
    params = net.init(jax.random.key(0))
    masks = np.asarray(net.feature_mask(feats)).astype(np.float32)
    tau, gq, _ = net.verify(params, feats[0], feats[1:])
    ref_tau, ref_p, _ = reference_pair(
        params["overlap"], feats[0], feats[1], masks[0], masks[1], temperature=10.0
    )
    np.testing.assert_allclose(tau[0], ref_tau, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(gq[0], ref_p, rtol=1e-4, atol=1e-5)
    back, _, _ = net.verify(params, feats[1], feats[:1])
    np.testing.assert_allclose(back[0], tau[0], rtol=1e-5, atol=1e-6)
    assert np.all((np.asarray(tau) >= 0) & (np.asarray(tau) <= 1))


def test_similarity_init_ties_key_to_query_and_negates_value():
    params = similarity_net().init(jax.random.key(1))["overlap"]
    np.testing.assert_array_equal(params["key"], params["query"])
    np.testing.assert_array_equal(params["value"], -params["own"])
    plain = tiny_net().init(jax.random.key(1))["overlap"]
    assert not np.array_equal(plain["key"], plain["query"])
