"""bench/step_rates.py: per-stage step rates from a run's metrics.jsonl."""

import sys
from pathlib import Path

import pytest

from c2f_jax.training.metrics_log import MetricsLog

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import step_rates  # noqa: E402


def test_rates_per_stage_from_the_logged_rows(tmp_path, capsys):
    log = MetricsLog(tmp_path / "metrics.jsonl")
    for step, rate in [(5, 0.0), (10, 8.0), (15, 10.0), (20, 12.0)]:
        log.write(stage=1, step=step, loss=0.3, examples_per_s=rate, time=100.0 + 6 * step)
    log.write(stage=1, step=20, val_iou=0.4, time=280.0)
    log.write(stage=2, step=50, loss=0.2, examples_per_s=3.0, time=400.0)
    rates = step_rates.stage_rates(log.path)
    assert rates[1] == {"steps": 20.0, "examples_per_s": 10.0, "minutes": 2.5}
    assert rates[2] == {"steps": 50.0, "examples_per_s": 3.0, "minutes": 0.0}
    step_rates.main([str(log.path)])
    assert "| 1 | 20 | 10.0 | 2.50 |" in capsys.readouterr().out


def test_an_empty_log_is_refused_by_name(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text("")
    with pytest.raises(ValueError, match="metrics.jsonl: no metrics rows"):
        step_rates.stage_rates(path)
