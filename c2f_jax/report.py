"""Outputs of an evaluation run: the results folder, closures CSV, plots, the terminal table.

``write_results`` makes ``<out>/<run>/`` (timestamped) and points ``<out>/latest`` at it.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np

from c2f_jax import metrics
from c2f_jax.evaluation import EvalConfig, EvaluationError, RunRecord
from c2f_jax.pipeline import descriptor_similarity


def results_dir(config: EvalConfig, name: str) -> Path:
    """A new timestamped folder under ``config.out`` and the ``latest`` link pointing at it."""
    root = Path(config.out).expanduser()
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = f"{name}-{config.mode}-{stamp}".replace("/", "_")
    path, n = root / base, 1
    while path.exists():
        path, n = root / f"{base}-{n}", n + 1
    path.mkdir(parents=True)
    latest = root / "latest"
    if latest.is_symlink() or latest.exists():
        latest.unlink()
    latest.symlink_to(path.name, target_is_directory=True)
    return path


def write_closures(
    path: Path, record: RunRecord, positions_2d: np.ndarray | None, radius: float
) -> Path:
    """Accepted closures as CSV: ``query, match, tau, heading, x, y, distance, correct``
    (``tau``: the score; ``heading``: the estimated relative heading in degrees; ``x, y``: the
    query's sensor in the match's frame, metres; blank if unknown; distance and correct blank
    without poses)."""
    rows = [r for r in record.answered if r.accepted]
    q = np.asarray([r.index for r in rows], np.int64)
    m = np.asarray([r.match for r in rows], np.int64)
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["query", "match", "tau", "heading", "x", "y", "distance", "correct"])
        if positions_2d is not None and len(rows):
            dist = metrics.match_distance(positions_2d, q, m)
            correct = dist <= radius
        else:
            dist, correct = [None] * len(rows), [None] * len(rows)
        for r, d, c in zip(rows, dist, correct):
            closure = r.closure
            x, y = closure.translation
            writer.writerow(
                [
                    r.index,
                    r.match,
                    f"{r.score:.6f}",
                    *(
                        f"{v:.{n}f}" if np.isfinite(v) else ""
                        for v, n in ((closure.heading, 1), (x, 2), (y, 2))
                    ),
                    "" if d is None else f"{d:.3f}",
                    "" if c is None else int(c),
                ]
            )
    return path


def _fmt(value: float) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{100 * value:5.1f}"


def summary_table(name: str, result: dict[str, Any], runtime: list[dict[str, Any]]) -> str:
    """The terminal table: paper layout (Recall@1 / Recall@1%), PR figures, K ablation, runtime."""
    lines = [f"== {name} =="]
    m = result.get("metrics")
    if m is None:
        lines.append("no poses: loop closures found, no metrics (ground truth needed)")
    else:
        first = m["ad"]
        lines.append(
            f"queries {first['num_queries']}, with a revisit {first['num_revisits']}, Recall@1% is Recall@{first['one_percent_n']}"
        )
        header = f"{'method':<16}{'R@1':>7}{'R@1%':>7}{'R@5':>7}{'R@10':>7}{'R@25':>7}{'F1max':>7}{'R@P100':>8}"
        lines += [header, "-" * len(header)]
        for key, label in (
            ("ad", "Ours-AD"),
            ("cf", "Ours-CF"),
            ("exhaustive", "Exhaustive"),
            ("scan_context", "Scan Context"),
        ):
            if key not in m:
                continue
            r = m[key]
            at = r["recall_at_n"]
            lines.append(
                f"{label:<16}{_fmt(r['recall_at_1']):>7}{_fmt(r['recall_at_1pct']):>7}{_fmt(at.get(5)):>7}"
                f"{_fmt(at.get(10)):>7}{_fmt(at.get(25)):>7}{_fmt(r.get('f1_max')):>7}{_fmt(r.get('recall_at_100_precision')):>8}"
            )
        if "k_ablation" in m:
            abl = m["k_ablation"]
            lines.append(
                "CF-K Recall@1:  " + "  ".join(f"K={k}: {_fmt(v).strip()}" for k, v in abl.items())
            )
        op = m["operating_point"]
        lines.append(
            f"accepted at tau >= {op['threshold']}: {op['accepted']} ({op['true_positives']} true, "
            f"{op['false_positives']} false), precision {_fmt(op['precision']).strip()}%, recall {_fmt(op['recall']).strip()}%"
        )
        if m.get("heading_error", {}).get("count"):
            h = m["heading_error"]
            lines.append(
                f"heading of the {h['count']} right matches: error median {h['median_deg']:.1f} "
                f"deg, 95th percentile {h['p95_deg']:.1f}, within 10 deg "
                f"{_fmt(h['within_10_deg']).strip()}%"
            )
        if m.get("translation_error", {}).get("count"):
            e = m["translation_error"]
            lines.append(
                f"translation of the {e['count']} right matches: error median {e['median_m']:.2f} "
                f"m, 95th percentile {e['p95_m']:.2f}, within 2 m {_fmt(e['within_2_m']).strip()}%"
            )
        best = [(k, m[k]) for k in ("cf", "exhaustive") if k in m] or [("ad", m["ad"])]
        key, best_m = best[0]
        lines.append(
            f"F1max of {key} ({_fmt(best_m['f1_max']).strip()}%) at score >= {best_m['f1_threshold']:.3f}"
        )
    lines.append(f"{'module':<48}{'mean ms':>10}{'median ms':>11}")
    for row in runtime:
        lines.append(f"{row['module']:<48}{row['mean_ms']:>10.2f}{row['median_ms']:>11.2f}")
    return "\n".join(lines)


def _focus_query(config: EvalConfig, record: RunRecord, has_revisit: np.ndarray | None) -> int:
    if config.focus_query is not None:
        if not 0 <= config.focus_query < len(record.results):
            raise EvaluationError(
                f"--focus_query={config.focus_query} is outside [0, {len(record.results)})"
            )
        return config.focus_query
    if has_revisit is not None and has_revisit.any():
        return int(np.flatnonzero(has_revisit)[-1])
    return len(record.results) - 1


def write_plots(
    folder: Path, config: EvalConfig, record: RunRecord, positions_2d: np.ndarray, result: dict
) -> list[Path]:
    from c2f_jax import plots

    s = record.stacked()
    q = s["queries"]
    has = metrics.revisits(positions_2d, config.exclude, config.radius)
    correct = metrics.match_correct(positions_2d, q, s["ranking"][:, :1], config.radius)[:, 0]
    label = {
        "ad": "Ours-AD",
        "cf": "Ours-CF",
        "exhaustive": "Exhaustive",
        "scan_context": "Scan Context",
    }
    m = result["metrics"]
    out = [
        plots.trajectory_loops(
            folder / "trajectory_loops.png",
            positions_2d,
            q,
            s["ranking"][:, 0],
            s["accepted"],
            correct,
            has[q],
            title=f"{record.name}: loops ({label[config.mode]}, tau >= {config.threshold})",
        ),
        plots.descriptor_distance(
            folder / "descriptor_distance.png",
            positions_2d,
            record.descriptors,
            _focus_query(config, record, has),
        ),
        plots.recall_curves(
            folder / "recall_at_n.png",
            {label[k]: m[k]["recall_at_n"] for k in label if k in m},
            title=f"{record.name}: Recall@N",
        ),
    ]
    curves = {}
    ranked = {"ad": (s["candidates"], descriptor_similarity(s["distances"][:, 0]))}
    if config.mode != "ad":
        ranked[config.mode] = (s["ranking"], s["ranking_scores"][:, 0])
    for key, (ranking, scores) in ranked.items():
        top1 = metrics.match_correct(positions_2d, q, ranking[:, :1], config.radius)[:, 0]
        pr = metrics.precision_recall(scores, top1, has[q])
        curves[label[key]] = (pr.precision, pr.recall)
    out.append(
        plots.pr_curves(folder / "pr_curve.png", curves, title=f"{record.name}: precision-recall")
    )
    return out


def write_results(
    config: EvalConfig, record: RunRecord, sequence, model_config, result: dict
) -> Path:
    folder = results_dir(config, record.name)
    positions = sequence.positions_2d
    (folder / "config.json").write_text(
        json.dumps(
            {
                "eval": dataclasses.asdict(config),
                "recognizer": dataclasses.asdict(record.recognizer),
                "model": dataclasses.asdict(model_config),
                "sequence": {"name": record.name, "scans": len(sequence)},
            },
            indent=2,
            default=str,
        )
    )
    (folder / "metrics.json").write_text(json.dumps(jsonable(result), indent=2))
    write_closures(folder / "closures.csv", record, positions, config.radius)
    with (folder / "runtime.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["module", "mean_ms", "median_ms", "calls"])
        writer.writeheader()
        writer.writerows(result["runtime"])
    np.savez_compressed(folder / "rankings.npz", descriptors=record.descriptors, **record.stacked())
    if config.plots and positions is not None:
        write_plots(folder, config, record, positions, result)
    (folder / "summary.txt").write_text(
        summary_table(record.name, result, result["runtime"]) + "\n"
    )
    return folder


def jsonable(value):
    """``value`` with numpy scalars/arrays as Python numbers and non-finite floats as ``None``."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    return value
