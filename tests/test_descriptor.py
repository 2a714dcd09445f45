import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from nets_helpers import random_bev, tiny_net, tiny_params

from c2f_jax.config import get_config
from c2f_jax.descriptor import (
    NetVLAD,
    cell_ranges,
    distance_bins,
    masked_softmax,
    occupancy_layout,
)
from c2f_jax.model import Network


def _ranged_net_and_params(seed: int = 0):
    """The tiny network with a range encoding of 3 frequencies."""
    cfg = get_config("tiny")
    net = Network(cfg.replace(descriptor=dataclasses.replace(cfg.descriptor, range_frequencies=3)))
    return net, net.init(jax.random.key(seed))


@pytest.fixture(scope="module")
def feats():
    net, params = tiny_net(), tiny_params()
    bev = random_bev(2, seed=3)
    return bev, np.asarray(net.encode(params, bev))


@pytest.mark.parametrize("name", ["paper", "small", "tiny"])
def test_descriptor_shape(name):
    cfg = get_config(name)
    net = Network(cfg)
    params = jax.eval_shape(net.init, jax.random.key(0))
    out = jax.eval_shape(
        net.apply_describe, params, jax.ShapeDtypeStruct((3, *cfg.feature_shape), jnp.float32)
    )
    assert out.shape == (3, cfg.descriptor.dim)


def test_descriptor_unit_norm_and_jit_matches_eager(feats):
    net, params = tiny_net(), tiny_params()
    desc = np.asarray(net.describe(params, feats[1]))
    np.testing.assert_allclose(np.linalg.norm(desc, axis=-1), 1.0, rtol=1e-5)
    with jax.disable_jit():
        eager = net.apply_describe(params, jnp.asarray(feats[1]))
    np.testing.assert_allclose(desc, eager, rtol=1e-4, atol=1e-5)
    assert not np.allclose(desc[0], desc[1], atol=1e-3)


def test_netvlad_invariant_to_permuting_cells():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 20, 6)).astype(np.float32)
    w = (rng.random((2, 20)) < 0.7).astype(np.float32)
    vlad = NetVLAD(clusters=3)
    variables = vlad.init(jax.random.key(0), x, w)
    perm = rng.permutation(20)
    a = vlad.apply(variables, x, w)
    b = vlad.apply(variables, x[:, perm], w[:, perm])
    assert a.shape == (2, 18)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_describe_invariant_to_permuting_cells(feats):
    net, params = tiny_net(), tiny_params()
    feat = feats[1][:1]
    h, w, c = feat.shape[1:]
    perm = np.random.default_rng(1).permutation(h * w)
    shuffled = feat.reshape(1, h * w, c)[:, perm].reshape(feat.shape)
    np.testing.assert_allclose(
        net.describe(params, shuffled), net.describe(params, feat), rtol=1e-4, atol=1e-5
    )


def test_empty_cells_change_nothing(feats):
    net, params = tiny_net(), tiny_params()
    feat = feats[1]
    mask = np.asarray(net.feature_mask(feat))
    noise = np.random.default_rng(2).normal(size=feat.shape).astype(np.float32) * 10
    dirty = np.where(mask[..., None], feat, noise)
    clean = net.describe(params, feat, mask)
    np.testing.assert_allclose(net.describe(params, dirty, mask), clean, rtol=1e-4, atol=1e-5)
    assert not np.allclose(net.describe(params, dirty), clean, atol=1e-3)  # mask from nonzero cells


def test_rotation_by_180_degrees(feats):
    """Documents the (un)invariance to a reverse revisit (the scan turned by 180 degrees).

    Rotating the *feature map* permutes its cells, so the descriptor is exactly invariant.
    Rotating the *scan* is not: the learned conv kernels are not rotation-equivariant and the
    stride-2 pooling grid shifts by a cell, so the pipeline's invariance must be learned.
    """
    net, params = tiny_net(), tiny_params()
    bev, feat = feats
    desc = np.asarray(net.describe(params, feat))
    rotated_feat = np.ascontiguousarray(feat[:, ::-1, ::-1])
    np.testing.assert_allclose(net.describe(params, rotated_feat), desc, rtol=1e-4, atol=1e-5)
    rotated_scan = np.ascontiguousarray(bev[:, ::-1, ::-1])
    desc_scan = np.asarray(net.describe(params, net.encode(params, rotated_scan)))
    assert np.min(np.linalg.norm(desc_scan - desc, axis=-1)) > 1e-3


def test_masked_softmax_rows():
    logits = jnp.asarray([[1.0, 2.0, 3.0], [0.5, 0.5, 9.0]])
    keep = jnp.asarray([True, True, False])
    w = np.asarray(masked_softmax(logits, keep))
    np.testing.assert_allclose(w.sum(-1), 1.0, rtol=1e-6)
    assert np.all(w[:, 2] == 0)
    none = np.asarray(masked_softmax(logits, jnp.zeros(3, bool)))
    assert np.all(none == 0)


def test_cell_ranges_symmetric():
    r = np.asarray(cell_ranges(4, 4)).reshape(4, 4)
    np.testing.assert_allclose(r, r[::-1], atol=1e-6)
    np.testing.assert_allclose(r, r.T, atol=1e-6)
    np.testing.assert_allclose(r[1, 1], np.hypot(0.25, 0.25), rtol=1e-6)


@pytest.mark.parametrize("turns", [1, 2, 3])
def test_range_encoding_keeps_rotation_invariance(feats, turns):
    net, params = _ranged_net_and_params()
    feat = feats[1]
    rotated = np.ascontiguousarray(np.rot90(feat, turns, axes=(1, 2)))
    np.testing.assert_allclose(
        net.describe(params, rotated), net.describe(params, feat), rtol=1e-4, atol=1e-5
    )


def test_range_encoding_sees_where_cells_are(feats):
    """Moving structure to another distance from the sensor changes the descriptor."""
    net, params = _ranged_net_and_params()
    feat = feats[1][:1]
    h, w, c = feat.shape[1:]
    perm = np.random.default_rng(1).permutation(h * w)
    shuffled = feat.reshape(1, h * w, c)[:, perm].reshape(feat.shape)
    gap = np.linalg.norm(net.describe(params, shuffled) - net.describe(params, feat))
    assert gap > 1e-2


LAYOUT_OPTIONS = ("distance_bins", "layout_bins")


def _layout_net_and_params(option: str, zero: bool = False):
    """The ranged tiny network with 4 bins of ``option``, the new parameters random (or zero,
    as at init), and the ranged network's parameters."""
    net, ranged = _ranged_net_and_params()
    cfg = net.config
    net = Network(cfg.replace(descriptor=dataclasses.replace(cfg.descriptor, **{option: 4})))
    grown = net.init(jax.random.key(0))
    params = jax.tree_util.tree_map(lambda x: x, ranged)
    part, name = ("attention", "distance_bias") if option == "distance_bins" else (None, "layout")
    rng = np.random.default_rng(7)
    if part:
        shape = grown["descriptor"][part][name].shape
        params["descriptor"][part][name] = jnp.asarray(rng.normal(size=shape) * (not zero))
    else:
        layer = grown["descriptor"][name]
        assert not np.any(layer["kernel"]), "zero at init"
        noise = rng.normal(size=layer["kernel"].shape) * (not zero)
        params["descriptor"][name] = {"kernel": jnp.asarray(noise, jnp.float32)}
    return net, params, ranged


def test_distance_bins_of_a_grid():
    bins = np.asarray(distance_bins(3, 4, 5))
    assert bins.shape == (12, 12) and bins.dtype == np.int32
    np.testing.assert_array_equal(bins, bins.T)
    assert np.all(np.diag(bins) == 0) and bins[0, 11] == 4  # opposite corners: the last bin
    assert bins[0, 1] == 1  # a cell apart: 1 of the diagonal's 5 cells
    np.testing.assert_array_equal(distance_bins(3, 4, 5, views=2), np.tile(bins, (2, 2)))


def test_occupancy_layout_counts_the_cells_around():
    mask = np.zeros((1, 1, 3, 3), np.float32)
    mask[0, 0, 0, 0] = 1.0
    layout = np.asarray(occupancy_layout(jnp.asarray(mask), 3))[0, 0]
    # bins of 0.94 cells: the far corner's first holds itself, its second the 3 cells 1-1.4
    # away, its third the 5 others, one of them the occupied corner
    np.testing.assert_allclose(layout[8], [0.0, 0.0, 0.2], rtol=1e-6)
    np.testing.assert_allclose(layout[0], [1.0, 0.0, 0.0])  # the corner itself


@pytest.mark.parametrize("option", LAYOUT_OPTIONS)
def test_layout_options_refuse_negative_bins(option):
    with pytest.raises(ValueError, match=option):
        dataclasses.replace(get_config("tiny").descriptor, **{option: -1})


@pytest.mark.parametrize("option", LAYOUT_OPTIONS)
def test_a_new_layout_option_at_init_changes_nothing(feats, option):
    net, params, ranged = _layout_net_and_params(option, zero=True)
    plain, _ = _ranged_net_and_params()
    np.testing.assert_allclose(
        net.describe(params, feats[1]), plain.describe(ranged, feats[1]), rtol=1e-5, atol=1e-6
    )


@pytest.mark.parametrize("option", LAYOUT_OPTIONS)
@pytest.mark.parametrize("turns", [1, 2, 3])
def test_layout_options_keep_rotation_invariance(feats, option, turns):
    net, params, _ = _layout_net_and_params(option)
    feat = feats[1]
    rotated = np.ascontiguousarray(np.rot90(feat, turns, axes=(1, 2)))
    np.testing.assert_allclose(
        net.describe(params, rotated), net.describe(params, feat), rtol=1e-4, atol=1e-5
    )


@pytest.mark.parametrize("option", LAYOUT_OPTIONS)
def test_layout_options_see_the_layout(feats, option):
    """Moving a cell to an empty one at the same range moves structure relative to the rest: with the
    range encoding alone the descriptor cannot tell, with either layout option it can."""
    net, params, ranged = _layout_net_and_params(option)
    plain, _ = _ranged_net_and_params()
    feat = feats[1][:1]
    h, w, c = feat.shape[1:]
    ranges = np.asarray(cell_ranges(h, w))
    flat = feat.reshape(h * w, c)
    occupied = np.asarray(net.feature_mask(feat)).reshape(h * w)
    a, b = next(
        (a, b)
        for a in np.flatnonzero(occupied)
        for b in np.flatnonzero(~occupied)
        if np.isclose(ranges[a], ranges[b])
    )  # an occupied and an empty cell at the same range
    swapped = flat.copy()
    swapped[[a, b]] = flat[[b, a]]
    swapped = swapped.reshape(feat.shape)
    np.testing.assert_allclose(
        plain.describe(ranged, swapped), plain.describe(ranged, feat), rtol=1e-4, atol=1e-5
    )
    gap = np.linalg.norm(net.describe(params, swapped) - net.describe(params, feat))
    assert gap > 1e-4


def _turning_net(turns: int):
    cfg = get_config("tiny")
    desc = dataclasses.replace(cfg.descriptor, turns=turns, range_frequencies=2)
    net = Network(cfg.replace(descriptor=desc))
    return net, net.init(jax.random.key(1))


@pytest.mark.parametrize("turns, invariant_to", [(2, (2,)), (4, (1, 2, 3))])
def test_turned_views_make_the_scan_descriptor_invariant(turns, invariant_to):
    """A reverse revisit (the scan turned by 180 degrees) gets the same descriptor when turns > 1."""
    net, params = _turning_net(turns)
    bev = random_bev(2, seed=4)
    desc = np.asarray(net.describe_bev(params, bev))
    for k in invariant_to:
        turned = np.ascontiguousarray(np.rot90(bev, k, axes=(1, 2)))
        np.testing.assert_allclose(net.describe_bev(params, turned), desc, rtol=1e-4, atol=1e-5)
    views = np.asarray(net.encode_turns(params, bev))
    assert views.shape == (2, turns, *net.config.feature_shape)
    np.testing.assert_allclose(views[:, 0], net.encode(params, bev), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(net.describe(params, views), desc, rtol=1e-5, atol=1e-6)
    if turns == 2:
        quarter = np.ascontiguousarray(np.rot90(bev, 1, axes=(1, 2)))
        assert np.min(np.linalg.norm(net.describe_bev(params, quarter) - desc, axis=-1)) > 1e-3


def test_turned_descriptor_refuses_a_single_view(feats):
    net, params = _turning_net(2)
    with pytest.raises(ValueError, match=r"\[B, 2, h, w, C\]"):
        net.describe(params, feats[1])
    with pytest.raises(ValueError, match="turns"):
        dataclasses.replace(get_config("tiny").descriptor, turns=3)
