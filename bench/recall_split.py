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

Stopped and started again with the same arguments, it takes the sequences it finished from
``<out>/done/`` and resumes the one it was in from its journal (``<out>/.journal/``;
``--fresh``: everything again).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from run_all import TURN_OPTIONS, add_turn_options, parse_turn_options

from c2f_jax import metrics
from c2f_jax.datasets.io import atomic_write_text
from c2f_jax.evaluation import (
    EvalConfig,
    compute_metrics,
    load_model,
    load_sequence,
    prerender_sim,
    recognizer_config,
    run_journal,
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
        "--fresh",
        action="store_true",
        help="run every sequence again (default: reuse the figures of a pass finished with "
        "the same settings and weights, and resume a stopped one from its journal)",
    )
    parser.add_argument(
        "--render-workers", type=int, default=0, help="processes rendering missing scans (0: cores)"
    )
    return parse_turn_options(parser, argv)


def sequence_recall(
    config: EvalConfig,
    sequence=None,
    progress: bool = True,
    run_dir: Path | None = None,
    resume_dir: Path | None = None,
) -> dict:
    """Recall figures of one sequence (``config`` as for ``evaluate``; ``sequence`` overrides
    loading), searching only the scans with a revisit; ``run_dir``: write the searched
    queries' ``rankings.npz`` and the ``config.json`` there. ``resume_dir``: keep the pass's
    journal there (``<resume_dir>/.journal/``, every ``config.journal_every`` s) and, when it
    ends, its figures (``<resume_dir>/done/<journal>.json``), and take them from there if this
    very pass (settings, sequence, weights) has finished before."""
    config = config.resolved()
    sequence = load_sequence(config) if sequence is None else sequence
    if sequence.positions_2d is None:
        raise ValueError(f"{sequence.name}: no poses, so no revisits to search")
    net, params = load_model(config)
    journal, done = None, None
    if resume_dir is not None:
        kept = dataclasses.replace(config, out=str(resume_dir))
        journal = run_journal(kept, sequence, params, "revisit queries")
        if journal is not None:
            done = Path(resume_dir) / "done" / f"{journal.folder.name}.json"
            if done.is_file() and (run_dir is None or _written_by(run_dir, journal.key)):
                print(f"{sequence.name}: the figures of this pass, finished before: {done}")
                return _with_int_depths(json.loads(done.read_text()))
    recognizer = PlaceRecognizer(net, params, recognizer_config(config, len(sequence)))
    queries = metrics.revisits(sequence.positions_2d, config.exclude, config.radius)
    record = run_sequence(recognizer, sequence, progress, queries=queries, journal=journal)
    out = compute_metrics(
        record, sequence.positions_2d, config.radius, precision=False, poses=sequence.poses
    )
    out["scans"], out["wall_s"] = len(sequence), record.seconds
    if run_dir is not None:
        write_rankings(run_dir, config, record, None if journal is None else journal.key)
    if done is not None:
        done.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(done, json.dumps(jsonable(out)))
        journal.clear()
    return out


def _with_int_depths(tree):
    """Figures read back from JSON with the integer keys of each ``recall_at_n`` again."""
    if not isinstance(tree, dict):
        return tree
    return {
        k: {int(n): r for n, r in v.items()} if k == "recall_at_n" else _with_int_depths(v)
        for k, v in tree.items()
    }


def _written_by(folder: Path, key: str) -> bool:
    """Whether ``folder`` holds the rankings of the pass named ``key``."""
    try:
        saved = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return saved.get("key") == key and (folder / "rankings.npz").is_file()


def write_rankings(folder: Path, config: EvalConfig, record, key: str | None = None) -> None:
    """``config.json`` (``{"eval": ..., "recognizer": ..., "key": the pass's journal key}``) and
    ``rankings.npz`` (no descriptors)."""
    folder.mkdir(parents=True, exist_ok=True)
    saved = {
        "eval": dataclasses.asdict(config),
        "recognizer": dataclasses.asdict(record.recognizer),
        "key": key,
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
        resume_dir = None if args.fresh else out
        runs[seq] = sequence_recall(
            config, progress=args.progress, run_dir=out / "runs" / seq, resume_dir=resume_dir
        )
        print(f"{seq}: {runs[seq]['scans']} scans in {runs[seq]['wall_s']:.0f} s", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "recall_split.json").write_text(json.dumps(jsonable({"args": vars(args), "runs": runs})))
    print(table(runs))


if __name__ == "__main__":
    main()
