"""Recall on the evaluation split, searching only the queries that have a revisit.

Recall@N counts only queries with a true revisit in their database, so searching those alone
(every other scan is only inserted) gives the same Recall@1 / @N / @1% and CF-K figures as
``bench/run_all.py`` in a fraction of the time: for comparing weights and settings. It gives no
precision-recall figures and no Scan Context; the README's tables come from ``run_all.py``.

    python bench/recall_split.py --checkpoint DIR            # the shipped weights by default
    python bench/recall_split.py --k 50 --sequences 00 07
    python bench/recall_split.py --mode ad --checkpoint DIR  # the descriptor alone, faster

Prints Recall@1 / R@25 / R@1% of AD and Recall@1 / R@1% of CF per sequence and their means, and
writes ``<out>/recall_split.json`` and, per sequence, ``<out>/runs/<name>/`` with the
``config.json`` and ``rankings.npz`` that ``bench/revisit_kinds.py`` reads:

    python bench/revisit_kinds.py <out>/runs/*
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from run_all import TURN_OPTIONS, add_turn_options, parse_turn_options

from c2f_jax import metrics
from c2f_jax.evaluation import (
    EvalConfig,
    compute_metrics,
    load_model,
    load_sequence,
    prerender_sim,
    recognizer_config,
    run_sequence,
)
from c2f_jax.paths import cache_dir
from c2f_jax.pipeline import PlaceRecognizer
from c2f_jax.report import jsonable

SEQUENCES = ("00", "02", "05", "06", "07")
EVAL_FIELDS = ("stride", "limit", "seed", "checkpoint", "mode", "k", "exclude", *TURN_OPTIONS)


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", default="small")
    parser.add_argument("--sequences", nargs="+", default=list(SEQUENCES))
    parser.add_argument("--stride", type=int, default=1)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0, help="simulator world seed")
    parser.add_argument(
        "--mode",
        choices=("cf", "ad"),
        default="cf",
        help="ad: the descriptor alone, nothing verified (its CF columns repeat AD's)",
    )
    parser.add_argument("--k", type=int, default=25)
    parser.add_argument("--exclude", type=int, default=metrics.EXCLUDE)
    add_turn_options(parser)
    parser.add_argument("--out", default=None, help="default: <cache>/recall_split")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    parser.add_argument(
        "--render-workers", type=int, default=0, help="processes rendering missing scans (0: cores)"
    )
    return parse_turn_options(parser, argv)


def sequence_recall(
    config: EvalConfig, sequence=None, progress: bool = True, run_dir: Path | None = None
) -> dict:
    """Recall figures of one sequence (``config`` as for ``evaluate``; ``sequence`` overrides
    loading), searching only the scans with a revisit; ``run_dir``: write the searched
    queries' ``rankings.npz`` and the ``config.json`` there."""
    config = config.resolved()
    sequence = load_sequence(config) if sequence is None else sequence
    if sequence.positions_2d is None:
        raise ValueError(f"{sequence.name}: no poses, so no revisits to search")
    net, params = load_model(config)
    recognizer = PlaceRecognizer(net, params, recognizer_config(config, len(sequence)))
    queries = metrics.revisits(sequence.positions_2d, config.exclude, config.radius)
    start = time.perf_counter()
    record = run_sequence(recognizer, sequence, progress, queries=queries)
    out = compute_metrics(
        record, sequence.positions_2d, config.radius, precision=False, poses=sequence.poses
    )
    out["scans"], out["wall_s"] = len(sequence), time.perf_counter() - start
    if run_dir is not None:
        write_rankings(run_dir, config, record)
    return out


def write_rankings(folder: Path, config: EvalConfig, record) -> None:
    """``config.json`` (``{"eval": ..., "recognizer": ...}``) and ``rankings.npz`` (no descriptors)."""
    folder.mkdir(parents=True, exist_ok=True)
    saved = {
        "eval": dataclasses.asdict(config),
        "recognizer": dataclasses.asdict(record.recognizer),
    }
    (folder / "config.json").write_text(json.dumps(saved, indent=2, default=str))
    np.savez_compressed(folder / "rankings.npz", **record.stacked())


def table(runs: dict[str, dict]) -> str:
    """Markdown: AD R@1 / R@25 / R@1%, CF R@1 / R@1% per sequence and the mean, in %."""
    cols = {
        "AD R@1": lambda m: m["ad"]["recall_at_1"],
        "AD R@25": lambda m: m["ad"]["recall_at_n"][25],
        "AD R@1%": lambda m: m["ad"]["recall_at_1pct"],
        "CF R@1": lambda m: m.get("cf", m["ad"])["recall_at_1"],
        "CF R@1%": lambda m: m.get("cf", m["ad"])["recall_at_1pct"],
    }
    lines = ["| sequence | revisits | " + " | ".join(cols) + " |", "|---" * (len(cols) + 2) + "|"]
    for name, m in runs.items():
        cells = [f"{100 * get(m):.1f}" for get in cols.values()]
        lines.append(f"| {name} | {m['ad']['num_revisits']} | " + " | ".join(cells) + " |")
    means = [f"{100 * np.mean([get(m) for m in runs.values()]):.1f}" for get in cols.values()]
    lines.append("| mean | | " + " | ".join(means) + " |")
    headed = {n: m["heading_error"] for n, m in runs.items() if m.get("heading_error")}
    if headed:
        cells = [
            f"{n} {h['median_deg']:.1f} / {h['p95_deg']:.1f} / {100 * h['within_10_deg']:.1f}"
            for n, h in headed.items()
            if h["count"]
        ]
        lines.append(
            "\nheading of the right CF matches, error median / 95th percentile (deg) / % within "
            "10 deg: " + "; ".join(cells)
        )
    moved = {n: m["translation_error"] for n, m in runs.items() if m.get("translation_error")}
    cells = [
        f"{n} {e['median_m']:.2f} / {e['p95_m']:.2f} / {100 * e['within_2_m']:.1f}"
        for n, e in moved.items()
        if e["count"]
    ]
    if cells:
        lines.append(
            "translation of the right CF matches, error median / 95th percentile (m) / % within "
            "2 m: " + "; ".join(cells)
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    args = parse(argv)
    out = Path(args.out) if args.out else cache_dir() / "recall_split"
    runs = {}
    for seq in args.sequences:
        given = {name: getattr(args, name) for name in EVAL_FIELDS}
        config = EvalConfig(dataset="sim", sequence=seq, **given)
        prerender_sim(config, args.render_workers)
        runs[seq] = sequence_recall(config, progress=args.progress, run_dir=out / "runs" / seq)
        print(f"{seq}: {runs[seq]['scans']} scans in {runs[seq]['wall_s']:.0f} s", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "recall_split.json").write_text(json.dumps(jsonable({"args": vars(args), "runs": runs})))
    print(table(runs))


if __name__ == "__main__":
    main()
