"""Structure alignment: packing, phase-correlation offsets, the tie-break and its pipeline use."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from toyseq import ToySequence, tiny_network

from c2f_jax import alignment, metrics
from c2f_jax.config import get_config
from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig
from c2f_jax.training.synthetic import SyntheticSequence
from c2f_jax.voxelize import moved_points, voxelize_numpy, voxelize_scan_shifted

SMALL = get_config("small")


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([8, 32, 128]))
def test_pack_round_trip(seed, size):
    image = np.random.default_rng(seed).random((3, size, size)) < 0.3
    packed = alignment.pack(jnp.asarray(image))
    assert packed.shape == (3, size, size // 8) and packed.dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(alignment.unpack(packed, size)), image)


def test_structure_image_keeps_columns_above_the_ground_and_pools():
    voxel = get_config("paper").voxel  # 256 cells a side: pooled by 2
    bev = np.zeros(voxel.shape, np.uint8)
    first = int(np.ceil((alignment.MIN_HEIGHT - voxel.z_range[0]) / voxel.cell_size[2]))
    bev[10, 20, first - 1] = 1  # ground: dropped
    bev[31, 41, first] = 1
    bev[255, 0, -1] = 1
    image = np.asarray(alignment.structure_image(jnp.asarray(bev), voxel))
    assert image.shape == (128, 128)
    assert set(zip(*np.nonzero(image))) == {(15, 20), (127, 0)}


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["tiny", "small", "paper"]))
def test_structure_images_of_moved_points_equal_those_of_the_moved_bevs(seed, name):
    """The images scattered straight from the points (only those high enough kept) are the
    structure images of the BEVs voxelized from the moved sensor, cell for cell, with points
    on the height cut, outside the crop and non-finite among them."""
    voxel = get_config(name).voxel
    rng = np.random.default_rng(seed)
    points = rng.uniform([-80, -80, -6], [80, 80, 5], (3000, 3)).astype(np.float32)
    first = int(np.ceil((alignment.MIN_HEIGHT - voxel.z_range[0]) / voxel.cell_size[2]))
    points[:300, 2] = voxel.z_range[0] + first * voxel.cell_size[2]  # on the cut
    points[300:310] = np.nan
    moves = np.concatenate(
        [rng.uniform(-8, 8, (5, 2)), rng.uniform(-np.pi, np.pi, (5, 1))], axis=1
    ).astype(np.float32)
    with pytest.warns(UserWarning, match="NaN"):
        bevs = voxelize_scan_shifted(points, moves, voxel)
    expected = np.asarray(alignment.structure_image(bevs, voxel))
    images = np.asarray(alignment.scan_structure_images(points, moves, voxel))
    assert images.dtype == bool and expected.any()
    np.testing.assert_array_equal(images, expected)


@settings(max_examples=30, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.floats(-180, 180),
    st.tuples(st.floats(-30, 30), st.floats(-30, 30)),
)
def test_moves_onto_show_the_points_from_the_other_sensor(seed, heading, translation):
    """The sensor moves of a heading and translation (the query's sensor in another scan's
    frame) put the query's points where that scan's sensor sees them: ``Rz(h) p + t``."""
    points = np.random.default_rng(seed).uniform(-50, 50, (200, 3)).astype(np.float32)
    move = alignment.moves_onto(np.array([heading]), np.array([translation]))
    assert move.shape == (1, 3) and move.dtype == np.float32
    moved = np.asarray(moved_points(jnp.asarray(points), jnp.asarray(move[0])))
    a = np.radians(heading)
    turn = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    np.testing.assert_allclose(moved[:, :2], points[:, :2] @ turn.T + translation, atol=1e-3)
    np.testing.assert_array_equal(moved[:, 2], points[:, 2])


def test_structure_images_name_the_scan_with_a_bad_shape():
    with pytest.raises(ValueError, match="scan-3: expected points of shape"):
        alignment.scan_structure_images(np.zeros(5), np.zeros((1, 3)), SMALL.voxel, "scan-3")


@pytest.mark.parametrize("turn", [0, 2])
def test_phase_offsets_measure_the_sensor_distance(turn):
    """Scans of one place 8 m apart, the query seen as it is or from the other lane driving
    back: the offset of the best view is that distance, a far-off place's is not, and the
    shift puts the query's sensor where the poses do in the candidate's frame, to a third of a
    cell with its sub-cell fraction."""
    seq = SyntheticSequence(num_scans=60, seed=1, spacing=2.0, density=600)
    voxel = SMALL.voxel

    def image(i):
        bev = voxelize_numpy(seq[i].points, voxel)
        return alignment.structure_image(jnp.asarray(bev), voxel)

    query = 10 if turn == 0 else 50
    views = jnp.stack([jnp.rot90(image(query), t) for t in range(4)])
    spectra = alignment.view_spectra(views)
    cands = [14, 4]
    packed = alignment.pack(jnp.stack([image(c) for c in cands]))
    shift, peak = alignment.phase_offsets(spectra, packed)
    metres = alignment.offset_metres(np.asarray(shift), voxel, 128)
    true = np.linalg.norm(seq.positions_2d[cands] - seq.positions_2d[query], axis=1)
    np.testing.assert_allclose(metres, true, atol=1.5)
    assert (np.asarray(peak) > 0.1).all()
    near = [14, 13, 11, 15]  # 2-10 m away, off the 0.78 m cells
    _, whole, _, fraction = alignment.phase_peaks(
        spectra, alignment.pack(jnp.stack([image(c) for c in near]))
    )
    pose_says = metrics.relative_translation(seq.poses, [query] * len(near), near)
    where = alignment.shift_metres(np.asarray(whole), voxel, 128)
    np.testing.assert_allclose(where, pose_says, atol=0.8)  # within a cell
    refined = alignment.shift_metres(np.asarray(whole + fraction), voxel, 128)
    np.testing.assert_allclose(refined, pose_says, atol=0.25)  # within a third of one


@settings(max_examples=50, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.floats(0.0, 0.3),
    st.floats(1.0, 20.0),
    st.sampled_from([0.0, 0.5, 5.0]),
)
def test_tie_break_puts_aligned_near_ties_first(seed, margin, radius, weight):
    """The aligned near ties first, by ``tau + weight * peak``; then the rest by tau."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 12))
    taus = rng.random(k)
    taus[rng.random(k) < 0.2] = np.nan
    offsets = np.where(rng.random(k) < 0.5, rng.uniform(0, 30, k), np.inf)
    peaks = np.where(np.isfinite(offsets), rng.random(k), np.nan)
    order = alignment.tie_break(taus, offsets, margin, radius, peaks, weight)
    assert sorted(order.tolist()) == list(range(k))
    near = alignment.near_ties(taus, margin)
    assert near.sum() <= alignment.MAX_TIES
    aligned = near & (offsets < radius)
    n = int(aligned.sum())
    assert aligned[order[:n]].all()
    fused = taus[order[:n]] + weight * peaks[order[:n]]
    assert (fused[:-1] >= fused[1:]).all()
    rest = np.where(np.isnan(taus[order[n:]]), -np.inf, taus[order[n:]])
    assert (rest[:-1] >= rest[1:]).all()
    if not np.isnan(taus).all():
        best = np.nanargmax(taus)
        assert order[0] == best or aligned[order[0]]


def test_peak_weight_prefers_the_sharper_alignment():
    """Two aligned near ties: by tau without a weight, by the sharper peak with one."""
    taus = np.array([0.60, 0.57, 0.30])
    offsets = np.array([2.0, 1.0, 1.0])
    peaks = np.array([0.05, 0.40, np.nan])
    np.testing.assert_array_equal(alignment.tie_break(taus, offsets, 0.05, 10.0), [0, 1, 2])
    np.testing.assert_array_equal(
        alignment.tie_break(taus, offsets, 0.05, 10.0, peaks, 5.0), [1, 0, 2]
    )


def test_a_negative_peak_weight_is_refused():
    with pytest.raises(ValueError, match="tie_peak_weight"):
        RecognizerConfig(tie_peak_weight=-1.0)


@pytest.mark.parametrize("weight", [0.0, 5.0])
def test_the_recognizer_picks_the_aligned_tie(weight):
    """With every candidate a near tie, the match is the candidate whose structure aligns with
    the query's within ``tie_radius`` (computed here from the scans directly) of highest
    ``tau + weight * peak``, the ranking holds the same candidates, and its scores are their
    taus."""
    net, params = tiny_network()
    seq = ToySequence()
    scans = [seq[i] for i in range(len(seq))]
    base = RecognizerConfig(
        mode="cf", k=6, num_ranked=6, exclude=10, shifts=(), verify_shifts=(), oblique=(),
        tie_margin=0.0, align_yaws=(), context_weight=0.0, select_context_extra=0,
        nearest_scans=0,  # the tie-break's own choice
    )  # fmt: skip
    tied = dataclasses.replace(base, tie_margin=1.0, tie_radius=3.0, tie_peak_weight=weight)
    results = {}
    for name, cfg in (("plain", base), ("tied", tied)):
        rec = PlaceRecognizer(net, params, cfg)
        results[name] = [rec.process(s) for s in scans]
    voxel = net.config.voxel

    def image(i):
        return alignment.structure_image(jnp.asarray(voxelize_numpy(scans[i].points, voxel)), voxel)

    moved = 0
    for plain, tied_r in zip(results["plain"], results["tied"]):
        if plain.num_database == 0:
            continue
        np.testing.assert_array_equal(plain.candidates, tied_r.candidates)
        np.testing.assert_allclose(plain.taus, tied_r.taus, atol=1e-6)
        cands = plain.candidates[: base.k]
        cands = cands[cands >= 0]
        assert sorted(tied_r.ranking[: len(cands)].tolist()) == sorted(cands.tolist())
        spectra = alignment.view_spectra(
            jnp.stack([jnp.rot90(image(plain.index), t) for t in range(4)])
        )
        taus = plain.taus[: len(cands)]
        near = alignment.near_ties(taus, 1.0)
        shift, peak = alignment.phase_offsets(
            spectra, alignment.pack(jnp.stack([image(c) for c in cands]))
        )
        offsets = alignment.offset_metres(np.asarray(shift), voxel, voxel.shape[0])
        aligned = near & (offsets < 3.0)
        expected = (
            cands[np.argmax(np.where(aligned, taus + weight * np.asarray(peak), -np.inf))]
            if aligned.any()
            else plain.match
        )
        assert tied_r.match == expected
        score = dict(zip(cands.tolist(), taus))[tied_r.match]
        assert tied_r.score == pytest.approx(score, abs=1e-6)
        moved += tied_r.match != plain.match
    assert moved > 0


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 11), st.sampled_from([(32, 3), (128, 26)]))
def test_a_rows_phase_peak_does_not_depend_on_the_rows_aligned_beside_it(seed, count, shape):
    """The law the nearest scan's walk relies on when it aligns each database row once and
    reuses it: ``phase_peaks`` of a row is the same, bit for bit, in a batch of any size
    (``shape``: image size and views; 128 and 26: the small model's pose search)."""
    size, views = shape
    rng = np.random.default_rng(seed)
    images = rng.random((count + views, size, size)) < 0.1
    packed = alignment.pack(jnp.asarray(images))
    spectra = alignment.view_spectra(jnp.asarray(images[:views]))
    together = alignment.phase_peaks(spectra, packed[views:])
    for row in range(count):
        alone = alignment.phase_peaks(spectra, packed[views + row : views + row + 1])
        for part, single in zip(together, alone):
            np.testing.assert_array_equal(np.asarray(part)[row], np.asarray(single)[0])


@settings(max_examples=5, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 4))
def test_paired_peaks_are_the_diagonal_of_every_view_against_every_row(seed, count):
    """Each query view correlated with its own row alone gives what the all-pairs correlation
    of that view alone with that row gives."""
    rng = np.random.default_rng(seed)
    images = rng.random((2 * count, 32, 32)) < 0.1
    spectra = alignment.view_spectra(jnp.asarray(images[:count]))
    packed = alignment.pack(jnp.asarray(images[count:]))
    shift, peak, fraction = alignment.paired_peaks(spectra, packed)
    assert shift.shape == (count, 2) and peak.shape == (count,)
    for m in range(count):
        _, want_shift, want_peak, want_fraction = alignment.phase_peaks(
            spectra[m : m + 1], packed[m : m + 1]
        )
        np.testing.assert_array_equal(np.asarray(shift)[m], np.asarray(want_shift)[0])
        np.testing.assert_allclose(np.asarray(peak)[m], np.asarray(want_peak)[0], rtol=1e-5)
        np.testing.assert_allclose(np.asarray(fraction)[m], np.asarray(want_fraction)[0], atol=1e-5)


@settings(max_examples=5, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 3), st.integers(1, 3))
def test_subset_peaks_are_phase_peaks_of_each_rows_own_views(seed, count, views):
    """Each row correlated with its own ``views`` query views gives what ``phase_peaks`` of
    those views against that row alone gives."""
    rng = np.random.default_rng(seed)
    images = rng.random((count * views + count, 32, 32)) < 0.1
    spectra = alignment.view_spectra(jnp.asarray(images[: count * views]))
    packed = alignment.pack(jnp.asarray(images[count * views :]))
    got = alignment.subset_peaks(spectra.reshape(count, views, *spectra.shape[1:]), packed)
    for m in range(count):
        want = alignment.phase_peaks(spectra[m * views : (m + 1) * views], packed[m : m + 1])
        for part, single in zip(got, want):
            np.testing.assert_allclose(np.asarray(part)[m], np.asarray(single)[0], atol=1e-5)
