"""Metrics to a JSONL file in the workdir, and a PNG of the training curves."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any


class MetricsLog:
    """Append-only JSONL of ``{"stage", "step", ...}`` rows."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def rows(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]

    def truncate(self, stage: int, step: int) -> None:
        """Forget rows of ``stage`` after ``step`` (a resumed run logs them again)."""
        keep = [r for r in self.rows() if not (r.get("stage") == stage and r.get("step", 0) > step)]
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in keep))
        tmp.replace(self.path)

    def write(self, **row: Any) -> None:
        clean = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in row.items()
        }
        with self.path.open("a") as f:
            f.write(json.dumps(clean) + "\n")


PANELS = {
    1: [(1, "loss", "stage 1: overlap loss"), (1, "val_iou", "stage 1: validation IoU")],
    2: [(2, "loss", "stage 2: triplet loss"), (2, "val_recall1", "stage 2: validation Recall@1")],
    3: [
        (3, "loss", "stage 3: overlap head loss"),
        (3, "val_auc", "stage 3: validation tau AUC"),
        (3, "val_choice_r1", "stage 3: validation CF Recall@1"),
    ],
}
OPTIONAL = {"val_choice_r1"}  # panels drawn only when the log holds the key


def plot_curves(log: MetricsLog, path: str | Path) -> Path:
    """Loss and validation curves of the stages present in ``log`` (two panels each), as one PNG."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = log.rows()
    stages = sorted({r["stage"] for r in rows if "stage" in r} & set(PANELS)) or [1, 2]
    keys = {k for r in rows for k in r}
    panels = [p for s in stages for p in PANELS[s] if p[1] not in OPTIONAL or p[1] in keys]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.5))
    for ax, (stage, key, title) in zip(axes, panels):
        pts = [
            (r["step"], r[key]) for r in rows if r.get("stage") == stage and r.get(key) is not None
        ]
        if pts:
            xs, ys = (np.asarray(v, float) for v in zip(*pts))
            if key.startswith("val"):
                ax.plot(xs, ys, marker=".")
            else:
                ax.plot(xs, ys, alpha=0.3)
                k = min(20, len(ys))
                ax.plot(
                    xs[k - 1 :], np.convolve(ys, np.ones(k) / k, mode="valid"), label=f"mean of {k}"
                )
                ax.legend(loc="upper right")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
