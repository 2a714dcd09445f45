"""End-to-end smoke run of train_and_evaluate (both stages, tiny config) and its guards."""

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from c2f_jax.config import get_config
from c2f_jax.model import Network
from c2f_jax.training import checkpointing, fitting, loop, run_config
from c2f_jax.training.metrics_log import MetricsLog

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from configs import tiny as tiny_config  # noqa: E402

TINY = get_config("tiny")


def _tiny(tmp_path: Path):
    c = tiny_config.get_config()
    c.data.cache_dir = str(tmp_path / "cache")
    for s in (c.stage1, c.stage2, c.stage3):
        s.steps, s.eval_every, s.ckpt_every = 2, 2, 2
    c.stage2.mine_every = c.stage2.mine_after = 1
    c.export_dir = str(tmp_path / "export")
    return c


def test_smoke_both_stages_and_noop_resume(tmp_path):
    workdir = tmp_path / "run"
    results = loop.train_and_evaluate(_tiny(tmp_path), workdir)
    assert results["stage1"]["best_step"] == 2 and results["stage2"]["best_step"] == 2
    rows = MetricsLog(workdir / "metrics.jsonl").rows()
    assert {r["stage"] for r in rows if "loss" in r} == {1, 2}
    assert any("val_iou" in r for r in rows) and any("val_recall1" in r for r in rows)
    assert (workdir / "curves.png").stat().st_size > 0
    recorded = json.loads((workdir / "config.json").read_text())
    assert recorded["model"]["name"] == "tiny"
    config, exported = checkpointing.load_pretrained(str(tmp_path / "export"))
    assert config == TINY
    loop.export_run(workdir, tmp_path / "again")
    _, again = checkpointing.load_pretrained(str(tmp_path / "again"))
    jax.tree.map(np.testing.assert_array_equal, exported, again)
    # a second run with --workdir alone resumes at the end and trains nothing more
    again = loop.train_and_evaluate(run_config.load_recorded_config(workdir), workdir)
    assert again["stage2"]["best_step"] == 2
    assert len(MetricsLog(workdir / "metrics.jsonl").rows()) == len(rows)
    _export_latest_is_the_last_step_not_the_best(workdir, tmp_path, exported)


def _export_latest_is_the_last_step_not_the_best(workdir, tmp_path, best_params):
    config = run_config.load_recorded_config(workdir)
    template = fitting.state_template(config, run_config.model_config(config), 2)
    with checkpointing.Checkpointer(workdir / "stage2") as ckpt:
        state = ckpt.restore(template)
        state["params"] = jax.tree.map(lambda x: x + 1.0, state["params"])
        ckpt.save(3, state, force=True)
    path = loop.export_run(workdir, tmp_path / "last", which="latest")
    record = json.loads((path / checkpointing.CONFIG_FILE).read_text())["training"]
    assert (record["exported"], record["step"], record["best_step"]) == ("latest", 3, 2)
    _, last = checkpointing.load_pretrained(str(path))
    assert _changed(best_params, last)
    _, best = checkpointing.load_pretrained(str(loop.export_run(workdir, tmp_path / "best")))
    jax.tree.map(np.testing.assert_array_equal, best_params, best)
    with pytest.raises(ValueError, match="which"):
        loop.export_run(workdir, tmp_path / "x", which="last")
    # a stage with periodic saves only (killed before its first validation) exports its latest
    unvalidated = tmp_path / "unvalidated"
    shutil.copytree(workdir, unvalidated)
    (unvalidated / "stage2" / "best.json").unlink()
    shutil.rmtree(unvalidated / "stage2" / "best")
    path = loop.export_run(unvalidated, tmp_path / "last2", which="latest")
    record = json.loads((path / checkpointing.CONFIG_FILE).read_text())["training"]
    assert (record["stage"], record["step"], record["best_step"]) == (2, 3, None)
    path = loop.export_run(unvalidated, tmp_path / "best1")
    assert json.loads((path / checkpointing.CONFIG_FILE).read_text())["training"]["stage"] == 1
    with pytest.raises(FileNotFoundError, match="no stage with a best checkpoint"):
        loop.export_run(unvalidated, tmp_path / "x", stage=2)


def _changed(a, b) -> bool:
    a, b = (jax.tree.leaves(jax.tree.map(lambda x: np.asarray(x, np.float16), t)) for t in (a, b))
    return any(not np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("in_batch", [False, True])
def test_stage2_can_train_the_encoder_and_stage3_refits_the_head(tmp_path, in_batch):
    c = _tiny(tmp_path)
    c.stages = "2,3"
    c.stage2.train_encoder = True
    c.stage2.in_batch = in_batch
    c.stage3.val_pairs = 8
    c.stage3.hard_fraction = 0.5
    results = loop.train_and_evaluate(c, tmp_path / "run")
    assert results["stage2"]["best_step"] == 2 and results["stage3"]["best_step"] == 2
    rows = MetricsLog(tmp_path / "run" / "metrics.jsonl").rows()
    assert any("val_auc" in r and "val_auc_hard" in r for r in rows if r["stage"] == 3)
    _, exported = checkpointing.load_pretrained(str(tmp_path / "export"))
    init = Network(TINY).init(jax.random.PRNGKey(c.seed))
    assert _changed(exported["encoder"], init["encoder"])
    assert _changed(exported["descriptor"], init["descriptor"])
    assert _changed(exported["overlap"], init["overlap"])
    with checkpointing.Checkpointer(tmp_path / "run" / "stage2") as ckpt:
        stage2 = fitting.best_params(ckpt, fitting.state_template(c, TINY, 2))
    jax.tree.map(
        np.testing.assert_array_equal,
        exported["encoder"],
        jax.tree.map(lambda x: np.asarray(x, np.float16).astype(np.float32), stage2["encoder"]),
    )


def test_an_ensemble_descriptor_trains_and_its_head_refits(tmp_path):
    """Stages 2 and 3 with ``members=2``: both heads train, the export is the ensemble's."""
    c = _tiny(tmp_path)
    c.stages, c.model_changes, c.stage3.val_pairs = "2,3", "descriptor.members=2", 8
    loop.train_and_evaluate(c, tmp_path / "run")
    config, exported = checkpointing.load_pretrained(str(tmp_path / "export"))
    assert config.descriptor.members == 2
    ensemble = Network(config)
    init = ensemble.init(jax.random.PRNGKey(c.seed))
    for member in ("member0", "member1"):
        assert _changed(exported["descriptor"][member], init["descriptor"][member])
    assert _changed(exported["overlap"], init["overlap"])


def test_stage2_with_turned_queries_validates_both_selections(tmp_path):
    """``stage2.query_turns = 4``: the queries' turned views are cached, the step trains on
    them, and validation logs the turned selection's Recall@1 and the plain one's."""
    c = _tiny(tmp_path)
    c.stages = "2"
    c.stage2.query_turns = 4
    results = loop.train_and_evaluate(c, tmp_path / "run")
    assert results["stage2"]["best_step"] == 2
    assert (tmp_path / "run" / "stage2" / "features_train_turned4.npy").exists()
    rows = [r for r in MetricsLog(tmp_path / "run" / "metrics.jsonl").rows() if r["stage"] == 2]
    val = [r for r in rows if "val_recall1" in r]
    assert val and all(0.0 <= r["val_recall1_plain"] <= 1.0 for r in val)
    assert all(np.isfinite(r["loss"]) for r in rows if "loss" in r)
    c.stage2.in_batch = True
    with pytest.raises(ValueError, match="query_turns"):
        loop.train_and_evaluate(c, tmp_path / "other")


@pytest.mark.parametrize(
    "select_turns, shifts, oblique, stride",
    [(1, (), (), 1), (4, (-4.0, 4.0), (45.0, 315.0), 2)],
)
def test_stage3_with_the_ranking_term_selects_by_choice_recall(
    tmp_path, capsys, select_turns, shifts, oblique, stride
):
    c = _tiny(tmp_path)
    c.stages = "3"
    c.data.train = "synthetic:3:120"
    c.stage3.scan_stride = stride
    c.stage3.val_pairs = 8
    c.stage3.rank_weight = 1.0
    c.stage3.rank_select_turns = select_turns
    c.stage3.rank_shifts = shifts
    c.stage3.rank_oblique = oblique
    c.stage3.rank_pool, c.stage3.rank_candidates, c.stage3.rank_val_queries = 4, 3, 5
    results = loop.train_and_evaluate(c, tmp_path / "run")
    assert results["stage3"]["best_step"] == 2
    assert ("stage 3: 60 of 120 training scans (scan_stride 2)" in capsys.readouterr().out) == (
        stride == 2
    )
    rows = MetricsLog(tmp_path / "run" / "metrics.jsonl").rows()
    val = [r for r in rows if r["stage"] == 3 and "val_choice_r1" in r]
    assert val and 0.0 <= val[-1]["val_choice_r1"] <= 1.0 and "val_auc" in val[-1]
    if stride == 1:  # bench/choice_recall.py scores the export on the lists the run validated on
        sys.path.insert(0, str(ROOT / "bench"))
        import choice_recall

        scored = choice_recall.choice_recalls(tmp_path / "run", [c.export_dir])[c.export_dir]
        assert scored["subset"] == val[-1]["val_choice_r1"] and scored["lists"] >= 5
        assert 0.0 <= scored["all"] <= 1.0
    from matplotlib.image import imread

    # loss, AUC and choice recall: three 4-inch panels at 90 dpi
    assert imread(tmp_path / "run" / "curves.png").shape[1] == 3 * 4 * 90


def test_config_mismatch_is_a_clear_error(tmp_path):
    c = tiny_config.get_config()
    run_config.record_config(c, tmp_path)
    c.model = "small"
    with pytest.raises(checkpointing.CheckpointMismatchError, match="different model"):
        run_config.record_config(c, tmp_path)


def test_nan_loss_fails_loudly(tmp_path):
    cfg = tiny_config.get_config().stage1
    state = {"step": np.int32(0)}

    def bad_step(state, batch):
        return state, {"loss": np.float32("nan"), "grad_norm": np.float32(0)}

    with (
        checkpointing.Checkpointer(tmp_path / "ck") as ck,
        pytest.raises(FloatingPointError, match="step 0"),
    ):
        fitting.fit(
            1,
            cfg,
            state,
            bad_step,
            lambda s: None,
            lambda st: {},
            "iou",
            ck,
            MetricsLog(tmp_path / "m.jsonl"),
            tmp_path,
            1,
        )


def _assert_descriptor_fresh(params, saved, seed):
    """``params``: ``saved``'s encoder and overlap head, the descriptor of a fresh init."""
    fresh = Network(TINY).init(jax.random.PRNGKey(seed))
    jax.tree.map(np.testing.assert_array_equal, params["encoder"], saved["encoder"])
    jax.tree.map(np.testing.assert_array_equal, params["overlap"], saved["overlap"])
    jax.tree.map(np.testing.assert_array_equal, params["descriptor"], fresh["descriptor"])


def test_init_from_weights_with_another_head_config(tmp_path):
    """A head whose config changed starts fresh when a stage retrains it; nothing else may differ."""
    other = TINY.replace(
        descriptor=dataclasses.replace(TINY.descriptor, range_frequencies=2),
    )
    saved = Network(other).init(jax.random.PRNGKey(5))
    checkpointing.export_pretrained(tmp_path / "other", other, saved, {})
    c = tiny_config.get_config()
    c.init_from, c.stages = str(tmp_path / "other"), "2"
    _assert_descriptor_fresh(loop.initial_params(c, TINY, Network(TINY)), saved, c.seed)
    c.stages = "1,3"
    with pytest.raises(checkpointing.CheckpointMismatchError, match="descriptor"):
        loop.initial_params(c, TINY, Network(TINY))
    wider = TINY.replace(encoder=dataclasses.replace(TINY.encoder, out_channels=64))
    checkpointing.export_pretrained(
        tmp_path / "wider", wider, Network(wider).init(jax.random.PRNGKey(0)), {}
    )
    c.init_from, c.stages = str(tmp_path / "wider"), "1,2,3"
    with pytest.raises(checkpointing.CheckpointMismatchError, match="encoder"):
        loop.initial_params(c, TINY, Network(TINY))


def test_init_keep_matching_grows_a_head(tmp_path):
    """With ``init_keep_matching``, a head given a new parameter keeps the loaded ones."""
    saved = Network(TINY).init(jax.random.PRNGKey(5))
    checkpointing.export_pretrained(tmp_path / "plain", TINY, saved, {})
    c = tiny_config.get_config()
    c.init_from, c.stages, c.init_keep_matching = str(tmp_path / "plain"), "2", True
    c.model_changes = "descriptor.distance_bins=3"
    grown = run_config.model_config(c)
    assert grown.descriptor.distance_bins == 3 and grown.encoder == TINY.encoder
    params = loop.initial_params(c, grown, Network(grown))
    attention = params["descriptor"]["attention"]
    np.testing.assert_array_equal(attention.pop("distance_bias"), np.zeros(3))
    jax.tree.map(np.testing.assert_array_equal, params["descriptor"], saved["descriptor"])
    jax.tree.map(np.testing.assert_array_equal, params["encoder"], saved["encoder"])


def test_init_fresh_restarts_a_named_head(tmp_path):
    """``init_fresh`` re-draws a head of the same config; only a stage that trains it may."""
    saved = Network(TINY).init(jax.random.PRNGKey(5))
    checkpointing.export_pretrained(tmp_path / "plain", TINY, saved, {})
    c = tiny_config.get_config()
    c.init_from, c.stages, c.init_fresh = str(tmp_path / "plain"), "2", "descriptor"
    _assert_descriptor_fresh(loop.initial_params(c, TINY, Network(TINY)), saved, c.seed)
    c.init_fresh = "overlap"
    with pytest.raises(checkpointing.CheckpointMismatchError, match="fresh overlap"):
        loop.initial_params(c, TINY, Network(TINY))
    c.init_fresh = "encoder"
    with pytest.raises(ValueError, match="not heads"):
        loop.initial_params(c, TINY, Network(TINY))


def test_model_changes_take_tuples():
    c = tiny_config.get_config()
    c.model_changes = "encoder.blocks=((False, 3, 8), (True, 3, 16)), descriptor.layout_bins=2"
    model = run_config.model_config(c)
    assert model.encoder.blocks == ((False, 3, 8), (True, 3, 16))
    assert model.descriptor.layout_bins == 2 and model.voxel == TINY.voxel


@pytest.mark.parametrize(
    "changes, message",
    [
        ("descriptor.bins=3", "not a field"),
        ("head.dim=3", "not a field"),
        ("descriptor.dim=x", "literal"),
    ],
)
def test_model_changes_refuses_what_it_cannot_apply(changes, message):
    c = tiny_config.get_config()
    c.model_changes = changes
    with pytest.raises(ValueError, match=message):
        run_config.model_config(c)
