"""What the query's extra views cost: per-query latency of ``PlaceRecognizer.query`` with the
default views, tie-break (its structure views every 15 degrees), Scan Context in the selection
and the ranking and each verified candidate re-verified against the query voxelized from its
aligned pose (``aligned_weight=0.5``); with only the first 8 re-verified (``aligned_top``); with
none re-verified (``aligned_weight=0``, before the forty-sixth session) and, from there, with Scan
Context in the ranking only (``select_context_extra=0``, before the thirty-third session), without
it (``context_weight=0`` too, before the thirtieth), with the tie-break's views at the quarter turns
and oblique views only (``align_yaws=()``, before the twenty-ninth), with the narrower tie-break by
tau of the thirteenth to twenty-sixth sessions, each candidate verified against only the 4 or 3
query views nearest its Scan Context heading (``verify_views``), without the pose search
(``pose_yaws=()``: the translation of the best structure view alone, no nearest scan), without the
tie-break, without the oblique views, with four more (60, 120, 240 and 300 degrees, taken from
the tie-break's views) and with the query as it is (the paper), in one run.

    python bench/query_views.py                       # shipped weights, simulated 07
    python bench/query_views.py --database 200 --queries 40

The database is the first ``--database`` scans of the sequence, the queries the next
``--queries`` (the whole database searched: ``exclude = 0``). Prints per setting the median
milliseconds per query, each stage's share (the recognizer's own timings) and the ratio to the
paper's single view, all measured in this run.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig
from c2f_jax.recognizer_config import ALIGN_YAWS

OFF = {"aligned_weight": 0.0}  # the defaults before the forty-sixth session
SETTINGS = {
    "defaults": {},
    "the first 8 re-verified aligned (aligned_top 8)": {"aligned_top": 8},
    "not re-verified aligned (aligned_weight 0, before)": OFF,
    "Scan Context in the ranking only (before)": {**OFF, "select_context_extra": 0},
    "no Scan Context (before)": {**OFF, "context_weight": 0.0, "select_context_extra": 0},
    "tie-break views at the quarter turns and oblique views only (before)": {
        **OFF,
        "align_yaws": (),
        "context_weight": 0.0,
        "select_context_extra": 0,
    },
    "tie-break by tau, margin 0.05 (before)": {
        **OFF,
        "tie_margin": 0.05,
        "tie_peak_weight": 0.0,
        "align_yaws": (),
        "context_weight": 0.0,
        "select_context_extra": 0,
    },
    "4 views per candidate, nearest its Scan Context heading": {"verify_views": 4},
    "3 views per candidate, nearest its Scan Context heading": {"verify_views": 3},
    "no pose search (nor the nearest scan)": {"pose_yaws": ()},
    "no structure alignment (no tie-break, not re-verified aligned)": {**OFF, "tie_margin": 0.0},
    "no oblique views": {"oblique": ()},
    "four more oblique views, at 60, 120, 240 and 300 degrees": {
        "oblique": (*RecognizerConfig.oblique, 60.0, 120.0, 240.0, 300.0),
        "align_yaws": tuple(a for a in ALIGN_YAWS if a % 60),
    },
    "the paper (one view)": {
        **OFF,
        "verify_turns": 1,
        "select_turns": 1,
        "shifts": (),
        "oblique": (),
        "tie_margin": 0.0,
        "context_weight": 0.0,
        "select_context_extra": 0,
    },
}


def time_queries(net, params, database, queries, changes: dict, k: int = 25) -> dict:
    """``{"ms": median ms per query, "stages": {stage: median ms}}`` of ``queries`` searched
    against ``database`` (lists of scans) by a recognizer with ``changes`` to the defaults."""
    config = dataclasses.replace(RecognizerConfig(k=k, num_ranked=k, exclude=0), **changes)
    rec = PlaceRecognizer(net, params, config)
    for scan in database:
        rec.add(scan)
    rec.query(queries[0])  # compile
    total, stages = [], {}
    for scan in queries:
        start = time.perf_counter()
        result = rec.query(scan)
        total.append(time.perf_counter() - start)
        for stage, seconds in result.timings.items():
            stages.setdefault(stage, []).append(seconds)
    return {
        "ms": 1e3 * float(np.median(total)),
        "stages": {s: 1e3 * float(np.median(v)) for s, v in stages.items()},
    }


def add_sequence_options(parser: argparse.ArgumentParser, database: int) -> None:
    """``--checkpoint``, ``--sequence`` (simulated) and ``--database`` (its first scans)."""
    parser.add_argument("--checkpoint", default="small")
    parser.add_argument("--sequence", default="07")
    parser.add_argument("--database", type=int, default=database)


def weights_and_sequence(args: argparse.Namespace):
    """``(net, params, sequence)`` of :func:`add_sequence_options`' flags (every scan)."""
    from c2f_jax.evaluation import EvalConfig, load_model, load_sequence

    config = EvalConfig(checkpoint=args.checkpoint, sequence=args.sequence, stride=1).resolved()
    return (*load_model(config), load_sequence(config))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_sequence_options(parser, database=100)
    parser.add_argument("--queries", type=int, default=30)
    args = parser.parse_args()
    net, params, seq = weights_and_sequence(args)
    scans = [seq[i] for i in range(args.database + args.queries)]
    database, queries = scans[: args.database], scans[args.database :]
    rows = {name: time_queries(net, params, database, queries, c) for name, c in SETTINGS.items()}
    base = rows["the paper (one view)"]["ms"]
    print(
        "| setting | ms per query | x the paper | " + " | ".join(rows["defaults"]["stages"]) + " |"
    )
    print("|---" * (3 + len(rows["defaults"]["stages"])) + "|")
    for name, row in rows.items():
        cells = " | ".join(f"{row['stages'].get(s, 0.0):.1f}" for s in rows["defaults"]["stages"])
        print(f"| {name} | {row['ms']:.0f} | {row['ms'] / base:.2f} | {cells} |")


if __name__ == "__main__":
    main()
