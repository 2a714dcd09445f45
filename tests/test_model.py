import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from nets_helpers import random_bev, tiny_net, tiny_params

from c2f_jax import compact
from c2f_jax.config import VoxelConfig, get_config
from c2f_jax.model import Network


@functools.lru_cache
def _pair_feats():
    return np.asarray(tiny_net().encode(tiny_params(), random_bev(4, seed=7)))


@pytest.fixture(scope="module")
def feats():
    return _pair_feats()


@pytest.mark.parametrize("name", ["paper", "small", "tiny"])
def test_api_shapes_without_allocation(name):
    cfg = get_config(name)
    net = Network(cfg)
    params = jax.eval_shape(net.init, jax.random.key(0))
    assert set(params) == {"encoder", "descriptor", "overlap"}
    h, w, c = cfg.feature_shape
    feat = jax.ShapeDtypeStruct((h, w, c), jnp.float32)
    cands = jax.ShapeDtypeStruct((cfg.top_k, h, w, c), jnp.float32)
    tau, mq, mc = jax.eval_shape(net.apply_verify, params, feat, cands)
    assert tau.shape == (cfg.top_k,) and mq.shape == mc.shape == (cfg.top_k, h, w)
    lp, lq = jax.eval_shape(net.apply_overlap_logits, params, cands, cands)
    assert lp.shape == lq.shape == (cfg.top_k, h, w)


def test_parameter_counts():
    counts = {
        n: Network(n).param_counts(Network(n).param_shapes()) for n in ("paper", "small", "tiny")
    }
    assert counts["paper"]["descriptor"] > 16384 * 1024  # the VLAD->1024 FC alone
    assert all(counts["small"][k] < counts["paper"][k] for k in counts["paper"])
    assert counts["tiny"] == tiny_net().param_counts(tiny_params())


def test_init_deterministic_and_distinct():
    net = tiny_net()
    a, b, c = net.init(jax.random.key(3)), net.init(jax.random.key(3)), net.init(jax.random.key(4))
    assert all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.all(x == y)), a, b)))
    assert not np.allclose(a["overlap"]["query"], c["overlap"]["query"])


def test_vmap_verify_equals_loop_of_single_verifies(feats):
    net, params = tiny_net(), tiny_params()
    tau, mq, mc = net.verify(params, feats[0], feats)
    for i in range(len(feats)):
        t1, q1, c1 = net.verify(params, feats[0], feats[i : i + 1])
        np.testing.assert_allclose(t1[0], tau[i], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(q1[0], mq[i], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(c1[0], mc[i], rtol=1e-5, atol=1e-6)


def test_verify_prepared_entries_equal_raw_features_and_jit_equals_eager(feats):
    net, params = tiny_net(), tiny_params()
    raw = net.verify(params, feats[0], feats)
    prepared = net.verify(params, feats[0], net.prepare_candidate(params, feats))
    bf16 = net.verify(params, feats[0], feats.astype(jnp.bfloat16))
    with jax.disable_jit():
        eager = net.apply_verify(params, jnp.asarray(feats[0]), jnp.asarray(feats))
    for a, b, c in zip(raw, prepared, eager):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a, c, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(bf16[0], raw[0], atol=2e-2)


@settings(max_examples=10, deadline=None)
@given(st.lists(st.integers(0, 3), min_size=8, max_size=8))
def test_verify_pairs_are_the_verify_views_at_those_views(views):
    """Each pair ``[k, j]`` is the tau of view ``views[k, j]`` against candidate ``k``, from
    raw features or prepared (compressed) entries alike."""
    net, params = tiny_net(), tiny_params()
    fs = _pair_feats()
    every = np.asarray(net.verify_views(params, fs, fs)).T  # [K, T]
    views = np.asarray(views, np.int32).reshape(4, 2)
    want = np.take_along_axis(every, views, axis=1)
    got = net.verify_pairs(params, fs, fs, views)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    entries = compact.compress(net.prepare_candidate(params, fs), "int8")
    packed = net.verify_pairs(params, fs, entries, views)
    np.testing.assert_allclose(packed, np.asarray(net.verify_views(params, fs, entries)).T[
        np.arange(4)[:, None], views], atol=1e-5)  # fmt: skip


def test_overlap_logits_agree_with_verify_maps(feats):
    net, params = tiny_net(), tiny_params()
    lp, lq = net.overlap_logits(params, np.repeat(feats[:1], 4, 0), feats)
    _, mq, mc = net.verify(params, feats[0], feats)
    masks = np.asarray(net.feature_mask(feats))
    np.testing.assert_allclose(jax.nn.sigmoid(lp) * masks[0], mq, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jax.nn.sigmoid(lq) * masks, mc, rtol=1e-5, atol=1e-6)


def test_gradients_flow_through_pure_forms():
    net, params = tiny_net(), tiny_params()
    bev = random_bev(2, seed=8)

    @jax.jit
    def loss(p):
        feat = net.apply_encode(p, bev)
        desc = net.apply_describe(p, feat)
        lp, lq = net.apply_overlap_logits(p, feat, feat[::-1])
        return jnp.sum(desc[0] * desc[1]) + jnp.mean(jax.nn.sigmoid(lp)) + jnp.mean(lq)

    grads = jax.grad(loss)(params)
    norms = {
        k: float(jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(v))))
        for k, v in grads.items()
    }
    assert all(np.isfinite(v) and v > 0 for v in norms.values()), norms


def test_compressed_storage_is_smaller():
    net, params = tiny_net(), tiny_params()
    entry = net.prepare_candidate(params, np.asarray(net.encode(params, random_bev(1)))[0])
    sizes = {f: compact.nbytes(compact.compress(entry, f)) for f in compact.FORMATS}
    assert sizes["int8"] < sizes["bfloat16"] < sizes["float32"]


def test_bad_inputs_raise_clear_errors(feats):
    net, params = tiny_net(), tiny_params()
    with pytest.raises(ValueError, match="cand_feats"):
        net.verify(params, feats[0], feats[:, :4])
    with pytest.raises(ValueError, match="neither a BEV"):
        net.feature_mask(np.zeros((1, 5, 5, 5)))
    with pytest.raises(ValueError, match="unknown config"):
        Network("huge")
    with pytest.raises(ValueError, match="not divisible"):
        get_config("tiny").replace(voxel=VoxelConfig(shape=(30, 32, 8)))
