"""Figures of an evaluation run (matplotlib, Agg backend; each function writes one PNG)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _trajectory_axes(positions_2d: np.ndarray, title: str):
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(positions_2d[:, 0], positions_2d[:, 1], color="0.75", lw=1, zorder=1)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    return fig, ax


def trajectory_loops(
    path: Path,
    positions_2d: np.ndarray,
    queries: np.ndarray,
    matches: np.ndarray,
    accepted: np.ndarray,
    correct: np.ndarray,
    has_revisit: np.ndarray,
    title: str = "loop closures",
) -> Path:
    """Trajectory ``[N, 2]`` with true (green), false (red) and missed (orange) loops.

    Per-query arrays ``[Q]``: scan index, top-1 match, accepted, match correct, has a revisit.
    True and false loops draw a line from query to match.
    """
    fig, ax = _trajectory_axes(positions_2d, title)
    true = accepted & correct
    false = accepted & ~correct
    missed = has_revisit & ~true
    for sel, color, label in ((true, "tab:green", "true"), (false, "tab:red", "false")):
        q, m = queries[sel], matches[sel]
        segs = np.stack([positions_2d[q], positions_2d[m]], axis=1)
        for seg in segs:
            ax.plot(seg[:, 0], seg[:, 1], color=color, lw=0.5, alpha=0.35, zorder=2)
        ax.scatter(*positions_2d[q].T, s=8, color=color, label=f"{label} ({sel.sum()})", zorder=3)
    ax.scatter(
        *positions_2d[queries[missed]].T,
        s=8,
        color="tab:orange",
        label=f"missed ({missed.sum()})",
        zorder=3,
    )
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def descriptor_distance(
    path: Path, positions_2d: np.ndarray, descriptors: np.ndarray, query: int, title: str = ""
) -> Path:
    """Trajectory coloured by descriptor distance to scan ``query`` (paper Fig. 1).

    ``descriptors`` ``[N, D]`` for the first ``N`` scans of ``positions_2d``.
    """
    n = len(descriptors)
    dist = np.linalg.norm(descriptors - descriptors[query], axis=1)
    dist[query] = np.nan  # its own zero would stretch the colour scale
    fig, ax = _trajectory_axes(positions_2d[:n], title or f"descriptor distance to scan {query}")
    sc = ax.scatter(*positions_2d[:n].T, c=dist, s=6, cmap="viridis_r", zorder=2)
    ax.scatter(
        *positions_2d[query],
        marker="*",
        s=200,
        color="tab:red",
        edgecolor="k",
        label="query",
        zorder=3,
    )
    fig.colorbar(sc, ax=ax, shrink=0.8, label="descriptor distance")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def recall_curves(
    path: Path, curves: Mapping[str, Mapping[int, float]], title: str = "Recall@N"
) -> Path:
    """Recall@N of several methods (``{label: {N: recall}}``), paper Fig. 4."""
    fig, ax = plt.subplots(figsize=(5, 4))
    for label, curve in curves.items():
        ns = sorted(curve)
        ax.plot(ns, [100 * curve[n] for n in ns], marker="o", ms=3, label=label)
    ax.set_xlabel("N (top candidates)")
    ax.set_ylabel("Recall@N [%]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    return _save(fig, path)


def pr_curves(
    path: Path, curves: Mapping[str, tuple[np.ndarray, np.ndarray]], title: str = "precision-recall"
) -> Path:
    """Precision over recall (``{label: (precision [T], recall [T])}``)."""
    fig, ax = plt.subplots(figsize=(5, 4))
    for label, (precision, recall) in curves.items():
        ax.plot(recall, precision, label=label)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
    return _save(fig, path)
