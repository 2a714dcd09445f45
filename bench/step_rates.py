"""Step rates of training runs, from their ``metrics.jsonl``: per stage, the last step logged,
the median examples (pairs / queries) per second and the minutes logged.

    python bench/step_rates.py .cache/runs/small/metrics.jsonl [more.jsonl ...]

Used by ``bench/device_train.sh`` to time the paper config's steps on a GPU machine beside the
``small`` recipe's; the first step of each stage (compilation) is never in the rate.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from c2f_jax.training.metrics_log import MetricsLog


def stage_rates(path: str | Path) -> dict[int, dict[str, float]]:
    """``{stage: {"steps", "examples_per_s", "minutes"}}`` of one metrics file: the last step
    logged, the median rate and the minutes between the stage's first and last rows."""
    rows = MetricsLog(path).rows()
    if not rows:
        raise ValueError(f"{path}: no metrics rows (is it a run's metrics.jsonl?)")
    out: dict[int, dict[str, float]] = {}
    for stage in sorted({r["stage"] for r in rows if "stage" in r}):
        mine = [r for r in rows if r.get("stage") == stage]
        rates = [r["examples_per_s"] for r in mine if r.get("examples_per_s")]
        times = [r["time"] for r in mine if "time" in r]
        steps = [r["step"] for r in mine if "loss" in r]
        out[stage] = {
            "steps": float(max(steps, default=0)),
            "examples_per_s": statistics.median(rates) if rates else float("nan"),
            "minutes": (max(times) - min(times)) / 60 if len(times) > 1 else 0.0,
        }
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("metrics", nargs="+", help="metrics.jsonl files of training runs")
    args = parser.parse_args(argv)
    print("| run | stage | last step | examples/s (median) | minutes logged |")
    print("|---|---|---|---|---|")
    for path in args.metrics:
        for stage, r in stage_rates(path).items():
            print(
                f"| {path} | {stage} | {r['steps']:.0f} | {r['examples_per_s']:.1f} "
                f"| {r['minutes']:.2f} |"
            )


if __name__ == "__main__":
    main()
