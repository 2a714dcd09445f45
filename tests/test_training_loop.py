"""Training steps: over-fitting, exact resume, crash-safe checkpoints."""

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from c2f_jax.config import get_config
from c2f_jax.model import Network
from c2f_jax.training import checkpointing, steps
from c2f_jax.training.cache import load_scan_set
from c2f_jax.training.data import PairSampler

ROOT = Path(__file__).resolve().parent.parent

TINY = get_config("tiny")
POOLS = sum(1 for p, _, _ in TINY.encoder.blocks if p)


@pytest.fixture(scope="module")
def net():
    return Network(TINY)


@pytest.fixture(scope="module")
def params(net):
    return net.init(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def stage1(net):
    """One optimizer and jitted step shared by the tests (one compilation)."""
    tx = steps.make_optimizer(3e-3, 30, 1, 1e-4, 1.0)
    return tx, steps.make_stage1_step(net, tx)


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    scans = load_scan_set(["synthetic:0:40"], TINY.voxel, root=tmp_path_factory.mktemp("cache"))
    return PairSampler(scans, TINY.voxel, POOLS)


def test_overlap_loss_falls_when_overfitting(params, pairs, stage1):
    tx, step = stage1
    state = steps.init_state(params, tx, steps.STAGE_TRAINABLE[1], 0)
    batch = pairs.batch(0, 0, 2)
    losses = []
    for _ in range(30):
        state, out = step(state, batch)
        losses.append(float(out["loss"]))
    assert losses[-1] < 0.5 * losses[0], losses
    untouched = jax.tree.leaves(state["params"]["descriptor"])[0]
    np.testing.assert_array_equal(untouched, jax.tree.leaves(params["descriptor"])[0])


def test_triplet_loss_falls_when_overfitting(net, params):
    rng = np.random.default_rng(0)
    h, w, c = TINY.feature_shape
    feats = rng.normal(size=(2, 13, h, w, c)).astype(np.float32)
    feats[:, 1:3] = feats[:, :1] + 0.3 * rng.normal(size=(2, 2, h, w, c))
    tx = steps.make_optimizer(3e-3, 30, 1, 0.0, 1.0)
    state = steps.init_state(params, tx, steps.STAGE_TRAINABLE[2], 0)
    step = steps.make_stage2_step(net, tx, num_pos=2)
    first = None
    for _ in range(30):
        state, out = step(state, feats)
        first = float(out["loss"]) if first is None else first
    assert float(out["loss"]) < 0.5 * first


def test_end_to_end_triplet_trains_encoder_and_falls(net, params):
    rng = np.random.default_rng(0)
    bev = (rng.random((2, 13, *TINY.voxel.shape)) < 0.05).astype(np.uint8)
    bev[:, 1:3] = bev[:, :1] | (rng.random((2, 2, *TINY.voxel.shape)) < 0.01)
    tx = steps.make_optimizer(3e-3, 30, 1, 0.0, 1.0)
    state = steps.init_state(params, tx, steps.stage_trainable(2, True), 0)
    step = steps.make_stage2_step(net, tx, num_pos=2, train_encoder=True)
    first = None
    for _ in range(30):
        state, out = step(state, bev)
        first = float(out["loss"]) if first is None else first
    assert float(out["loss"]) < 0.5 * first
    moved = jax.tree.leaves(state["params"]["encoder"])[0]
    assert not np.allclose(moved, jax.tree.leaves(params["encoder"])[0])
    untouched = jax.tree.leaves(state["params"]["overlap"])[0]
    np.testing.assert_array_equal(untouched, jax.tree.leaves(params["overlap"])[0])


def test_in_batch_step_trains_and_falls(net, params):
    rng = np.random.default_rng(1)
    bev = (rng.random((4, 3, *TINY.voxel.shape)) < 0.05).astype(np.uint8)
    bev[:, 1:] = bev[:, :1] | (rng.random((4, 2, *TINY.voxel.shape)) < 0.01)
    negative = ~np.eye(4, dtype=bool)
    tx = steps.make_optimizer(3e-3, 30, 1, 0.0, 1.0)
    state = steps.init_state(params, tx, steps.stage_trainable(2, True), 0)
    step = steps.make_stage2_step(net, tx, 2, train_encoder=True, in_batch_negatives=5)
    losses = []
    for _ in range(30):
        state, out = step(state, {"grids": bev, "negative": negative})
        losses.append(float(out["loss"]))
    assert losses[-1] < 0.5 * losses[0], losses


def test_resume_matches_uninterrupted_run(params, pairs, stage1, tmp_path):
    tx, step = stage1
    fresh = lambda: steps.init_state(params, tx, steps.STAGE_TRAINABLE[1], 0)  # noqa: E731

    def run(state, start, stop):
        for s in range(start, stop):
            state, _ = step(state, pairs.batch(0, s, 2))
        return state

    straight = jax.device_get(run(fresh(), 0, 4))
    half = run(fresh(), 0, 2)
    saved = jax.device_get(half)
    with checkpointing.Checkpointer(tmp_path / "ck") as ck:
        ck.save(2, half)
    with checkpointing.Checkpointer(tmp_path / "ck") as ck:
        assert ck.latest_step() == 2
        restored = ck.restore(jax.eval_shape(fresh))
    assert int(restored["step"]) == 2
    jax.tree.map(
        np.testing.assert_array_equal, saved["opt_state"], jax.device_get(restored["opt_state"])
    )
    resumed = jax.device_get(run(restored, 2, 4))
    jax.tree.map(np.testing.assert_allclose, straight["params"], resumed["params"])
    jax.tree.map(np.testing.assert_allclose, straight["opt_state"], resumed["opt_state"])


SAVER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from c2f_jax.training.checkpointing import Checkpointer
    with Checkpointer(sys.argv[1], max_to_keep=3) as ck:
        for step in range(1, 1000):
            state = {"step": np.int32(step), "w": np.full((4096, 4096), step, np.float32)}
            print("saving", step, flush=True)
            ck.save(step, state, force=True)
            ck.wait()
            print("saved", step, flush=True)
    """
)


def test_kill_during_save_resumes_from_last_complete_step(tmp_path):
    directory = tmp_path / "ck"
    proc = subprocess.Popen(
        [sys.executable, "-c", SAVER, str(directory)], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        for line in proc.stdout:
            if line.strip() == "saving 3":
                time.sleep(0.05)
                proc.send_signal(signal.SIGKILL)
                break
    finally:
        proc.kill()
        proc.wait()
    template = {"step": np.int32(0), "w": np.zeros((4096, 4096), np.float32)}
    with checkpointing.Checkpointer(directory) as ck:
        last = ck.latest_step()
        assert last in (2, 3)
        restored = ck.restore(jax.eval_shape(lambda: template))
        assert int(restored["step"]) == last
        assert np.all(np.asarray(restored["w"]) == last)
        ck.save(
            last + 1, {"step": np.int32(last + 1), "w": np.full((4096, 4096), last + 1, np.float32)}
        )
    with checkpointing.Checkpointer(directory) as ck:
        assert ck.latest_step() == last + 1


def test_prefetch_threads_hand_out_batches_in_step_order():
    from c2f_jax.training.fitting import Prefetch

    def make(step):
        time.sleep(0.02 * ((-step) % 3))  # later steps finish first within each window
        if step == 15:
            raise ValueError("bad step 15")
        return step * step

    feed = Prefetch(make, 3, 20, threads=4)
    assert [feed.get() for _ in range(12)] == [(s, s * s) for s in range(3, 15)]
    with pytest.raises(ValueError, match="bad step 15"):
        feed.get()
    feed.close()
