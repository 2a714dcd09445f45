"""bench/verification_headroom.py: phase correlation and the tie-break among near-equal taus."""

import sys
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import verification_headroom as vh  # noqa: E402


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    di=st.integers(-12, 12),
    dj=st.integers(-12, 12),
    turn=st.integers(0, 3),
)
def test_phase_correlation_recovers_a_shift_and_a_quarter_turn(seed, di, dj, turn):
    """The candidate is the query turned back by ``turn`` quarter turns and moved by ``(di, dj)``
    cells; structure is sparse blocks well inside the grid, so nothing leaves it."""
    rng = np.random.default_rng(seed)
    base = np.zeros((64, 64), np.float32)
    for i, j in rng.integers(16, 46, size=(25, 2)):
        base[i : i + 2, j : j + rng.integers(1, 4)] = 1.0
    candidate = np.roll(base, (di, dj), axis=(0, 1))
    query = np.rot90(base, -turn)
    peak, shift, found = vh.phase_offset(query, candidate)
    assert found == turn and tuple(shift) == (di, dj) and peak > 0.5


def test_tie_break_takes_the_smallest_key_among_near_ties():
    taus = np.array([[0.90, 0.88, 0.50, np.nan], [0.70, 0.80, 0.79, 0.10]])
    key = np.array([[9.0, 3.0, 1.0, 0.0], [1.0, 9.0, 5.0, 0.0]])
    np.testing.assert_array_equal(vh.tie_break(taus, key, 0.0), [0, 1])
    np.testing.assert_array_equal(vh.tie_break(taus, key, 0.05), [1, 2])
    np.testing.assert_array_equal(vh.tie_break(taus, key, 1.0), [2, 3])  # nan never counts


def test_structure_leaves_out_the_ground():
    from c2f_jax.config import get_config

    voxel = get_config("small").voxel
    ground = np.array([[5.0, 5.0, -1.73], [10.0, -3.0, -1.7]])
    wall = np.array([[20.0, 0.0, 0.5], [20.0, 0.0, 1.5]])
    image = vh.structure_image(np.concatenate([ground, wall]), voxel)
    assert image.shape == voxel.shape[:2] and image.sum() == 1
