import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from nets_helpers import random_bev, tiny_net, tiny_params

from c2f_jax.config import get_config
from c2f_jax.encoder import Encoder, MaskedNorm
from c2f_jax.model import Network


@pytest.mark.parametrize("name", ["paper", "small", "tiny"])
def test_encoder_shapes(name):
    cfg = get_config(name)
    net = Network(cfg)
    params = jax.eval_shape(net.init, jax.random.key(0))
    bev = jax.ShapeDtypeStruct((2, *cfg.voxel.shape), jnp.uint8)
    out = jax.eval_shape(net.apply_encode, params, bev)
    assert out.shape == (2, *cfg.feature_shape) and out.dtype == jnp.float32


def test_paper_encoder_parameter_count():
    net = Network(get_config("paper"))
    counts = net.param_counts(jax.eval_shape(net.init, jax.random.key(0)))
    assert 1.70e6 < counts["encoder"] < 1.80e6  # the authors' design: ~1.76 M


def test_features_zero_exactly_at_inactive_cells():
    net, params = tiny_net(), tiny_params()
    bev = random_bev(2)
    feat = np.asarray(net.encode(params, bev))
    mask = np.asarray(net.feature_mask(bev))
    assert 0 < mask.mean() < 1
    assert np.all(feat[~mask] == 0)
    assert np.all(np.any(feat[mask] != 0, axis=-1))
    np.testing.assert_array_equal(np.asarray(net.feature_mask(feat)), mask)


def test_encoder_jit_matches_eager_and_batch_independent():
    net, params = tiny_net(), tiny_params()
    bev = random_bev(3, seed=1)
    jitted = net.encode(params, bev)
    with jax.disable_jit():
        eager = net.apply_encode(params, bev)
    np.testing.assert_allclose(jitted, eager, rtol=1e-4, atol=1e-5)
    single = net.encode(params, bev[1:2])
    np.testing.assert_allclose(jitted[1:2], single, rtol=1e-4, atol=1e-5)


def test_masked_norm_ignores_masked_cells():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, 6, 6, 8)).astype(np.float32)
    mask = (rng.random((1, 6, 6, 1)) < 0.5).astype(np.float32)
    norm = MaskedNorm(groups=2)
    variables = norm.init(jax.random.key(0), x, mask)
    y = norm.apply(variables, x, mask)
    x2 = np.where(mask > 0, x, 1e3 * rng.normal(size=x.shape)).astype(np.float32)
    np.testing.assert_allclose(norm.apply(variables, x2, mask), y, rtol=1e-5, atol=1e-5)
    kept = np.asarray(y)[mask[..., 0] > 0].reshape(-1, 2, 4)
    np.testing.assert_allclose(kept.mean(axis=(0, 2)), 0, atol=1e-5)
    np.testing.assert_allclose(kept.std(axis=(0, 2)), 1, atol=1e-3)
    assert np.all(np.asarray(y)[mask[..., 0] == 0] == 0)


def test_submanifold_switch_changes_features():
    cfg = get_config("tiny")
    dense = Encoder(dataclasses.replace(cfg.encoder, submanifold=False))
    sparse = Encoder(cfg.encoder)
    bev = random_bev(1, seed=2)
    variables = {"params": tiny_params()["encoder"]}
    a, b = sparse.apply(variables, bev), dense.apply(variables, bev)
    mask = np.asarray(tiny_net().feature_mask(bev))
    assert np.all(np.asarray(b)[~mask] == 0)
    assert not np.allclose(np.asarray(a)[mask], np.asarray(b)[mask], atol=1e-4)


def test_bad_bev_shape_raises():
    net, params = tiny_net(), tiny_params()
    with pytest.raises(ValueError, match="bev"):
        net.encode(params, np.zeros((1, 16, 16, 8), np.uint8))
