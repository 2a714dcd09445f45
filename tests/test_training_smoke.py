"""End-to-end smoke run of train_and_evaluate (both stages, tiny config) and its guards."""

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from c2f_jax.config import get_config
from c2f_jax.training import checkpointing, loop
from c2f_jax.training.metrics_log import MetricsLog

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from configs import tiny as tiny_config  # noqa: E402

TINY = get_config("tiny")


def _tiny(tmp_path: Path):
    c = tiny_config.get_config()
    c.data.cache_dir = str(tmp_path / "cache")
    for s in (c.stage1, c.stage2):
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
    loop.export_best(workdir, tmp_path / "again")
    _, again = checkpointing.load_pretrained(str(tmp_path / "again"))
    jax.tree.map(np.testing.assert_array_equal, exported, again)
    # a second run with --workdir alone resumes at the end and trains nothing more
    again = loop.train_and_evaluate(loop.load_recorded_config(workdir), workdir)
    assert again["stage2"]["best_step"] == 2
    assert len(MetricsLog(workdir / "metrics.jsonl").rows()) == len(rows)


def test_stage2_can_train_the_encoder(tmp_path):
    c = _tiny(tmp_path)
    c.stages = "2"
    c.stage2.train_encoder = True
    results = loop.train_and_evaluate(c, tmp_path / "run")
    assert results["stage2"]["best_step"] == 2
    _, exported = checkpointing.load_pretrained(str(tmp_path / "export"))
    init = loop.Network(TINY).init(jax.random.PRNGKey(c.seed))
    before = [np.asarray(x, np.float16) for x in jax.tree.leaves(init["encoder"])]
    after = [np.asarray(x, np.float16) for x in jax.tree.leaves(exported["encoder"])]
    assert any(not np.array_equal(a, b) for a, b in zip(after, before))


def test_config_mismatch_is_a_clear_error(tmp_path):
    c = tiny_config.get_config()
    loop.record_config(c, tmp_path)
    c.model = "small"
    with pytest.raises(checkpointing.CheckpointMismatchError, match="different model"):
        loop.record_config(c, tmp_path)


def test_nan_loss_fails_loudly(tmp_path):
    cfg = tiny_config.get_config().stage1
    state = {"step": np.int32(0)}

    def bad_step(state, batch):
        return state, {"loss": np.float32("nan"), "grad_norm": np.float32(0)}

    with (
        checkpointing.Checkpointer(tmp_path / "ck") as ck,
        pytest.raises(FloatingPointError, match="step 0"),
    ):
        loop._fit(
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
