"""Recall@1 of finished evaluation runs, split by how each query revisits its place.

Kinds, from :func:`c2f_jax.metrics.revisit_geometry` (the query against its nearest database
scan): ``same`` (directions of travel less than 30 degrees apart), ``crossing`` (30 to 150:
through an intersection on another road), ``reverse`` (more than 150); each ``near`` (the
nearest database scan is less than ``--far`` m away) or ``far``. Per kind: AD (the nearest
descriptor is right), top-K (one of the K candidates is: the ceiling of CF) and CF (the
verified ranking's first is).

    python bench/revisit_kinds.py .cache/run_all_full/runs/sim-*-cf-*
    python bench/revisit_kinds.py results/latest

Then the verification misses: queries whose candidates hold the right place but whose first
ranked is not, by how far the place CF picked lies from the query. ``--list-misses`` also
lists the candidate misses (no right place among the candidates), each with its nearest
database scan: how many scans back, how far, how turned.

Reads each run folder's ``config.json`` and ``rankings.npz`` (``evaluate.py`` writes both) and
the sequence's poses (for ``sim``, from the render cache).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from c2f_jax import metrics

KINDS = ("same", "crossing", "reverse")


def verified_right(positions: np.ndarray, rankings: dict, radius: float, k: int) -> np.ndarray:
    """``[Q]`` whether a candidate CF verified is right: those with a tau (the first ``k``,
    or the ``k`` chosen with ``select_context_extra``), the first ``k`` if none has one."""
    queries = np.asarray(rankings["queries"])
    right = metrics.match_correct(positions, queries, np.asarray(rankings["candidates"]), radius)
    taus = np.asarray(rankings["taus"]) if "taus" in rankings else np.full(right.shape, np.nan)
    reach = ~np.isnan(taus)
    if not reach.any():
        reach[:, :k] = True
    return (right & reach).any(axis=1)


def kind_labels(distance: np.ndarray, turn: np.ndarray, far: float) -> np.ndarray:
    """``[N]`` labels ``"<kind> <near|far>"`` (``""`` where there is no revisit)."""
    kind = np.where(turn < 30, "same", np.where(turn > 150, "reverse", "crossing"))
    reach = np.where(distance < far, "near", "far")
    return np.where(np.isfinite(distance), np.char.add(np.char.add(kind, " "), reach), "")


def split_hits(
    positions: np.ndarray, rankings: dict, exclude: int, radius: float, k: int, far: float
):
    """``{label: {"AD": [...], "top-K": [...], "CF": [...]}}`` hits of the revisit queries."""
    distance, turn = metrics.revisit_geometry(positions, exclude, radius)
    labels = kind_labels(distance, turn, far)
    queries = np.asarray(rankings["queries"])
    right = metrics.match_correct(positions, queries, np.asarray(rankings["candidates"]), radius)
    reached = verified_right(positions, rankings, radius, k)
    first = metrics.match_correct(
        positions, queries, np.asarray(rankings["ranking"])[:, :1], radius
    )
    out: dict[str, dict[str, list[bool]]] = {}
    for row, q in enumerate(queries):
        if labels[q]:
            hits = out.setdefault(str(labels[q]), {"AD": [], "top-K": [], "CF": []})
            hits["AD"].append(bool(right[row, 0]))
            hits["top-K"].append(bool(reached[row]))
            hits["CF"].append(bool(first[row, 0]))
    return out


MISS_BANDS = (10.0, 20.0, 60.0)


def verification_misses(positions: np.ndarray, rankings: dict, radius: float, k: int) -> np.ndarray:
    """Metres from each query to the place CF ranked first, over the queries whose ``k``
    candidates hold a right place (within ``radius``) but whose first ranked is not one."""
    queries = np.asarray(rankings["queries"])
    first = np.asarray(rankings["ranking"])[:, 0]
    first_right = metrics.match_correct(positions, queries, first[:, None], radius)[:, 0]
    missed = verified_right(positions, rankings, radius, k) & ~first_right
    return np.linalg.norm(positions[first[missed]] - positions[queries[missed]], axis=1)


def candidate_misses(
    positions: np.ndarray, rankings: dict, exclude: int, radius: float, k: int
) -> list[dict]:
    """The revisit queries none of whose ``k`` candidates is right, each with its nearest
    database scan: ``{"query", "nearest", "back" (scans between them), "metres", "turn"
    (degrees between the directions of travel), "positives" (database scans within
    ``radius``)}``."""
    distance, turn = metrics.revisit_geometry(positions, exclude, radius)
    queries = np.asarray(rankings["queries"])
    reached = verified_right(positions, rankings, radius, k)
    out = []
    for row, q in enumerate(queries):
        if not np.isfinite(distance[q]) or reached[row]:
            continue
        d = np.linalg.norm(positions[: q - exclude] - positions[q], axis=1)
        j = int(np.argmin(d))
        out.append(
            dict(
                query=int(q),
                nearest=j,
                back=int(q - j),
                metres=float(d[j]),
                turn=float(turn[q]),
                positives=int(np.sum(d < radius)),
            )
        )
    return out


def format_candidate_misses(name: str, misses: list[dict]) -> list[str]:
    return [
        f"{name} query {m['query']}: nearest database scan {m['nearest']} ({m['back']} scans "
        f"back), {m['metres']:.1f} m, turned {m['turn']:.0f} deg, {m['positives']} positives"
        for m in misses
    ]


def format_misses(distances: np.ndarray) -> str:
    edges = (*MISS_BANDS, np.inf)
    bands = [
        f"{lo:g}-{hi:g} m: {int(np.sum((distances >= lo) & (distances < hi)))}"
        for lo, hi in zip(edges[:-1], edges[1:])
    ]
    return (
        f"verification misses (right place among the candidates, not first): {len(distances)}; "
        + ", ".join(bands)
    )


def run_sequence(folder: Path):
    """``(sequence, eval config)``: the scans a run folder evaluated (strided as it ran) and its
    ``eval`` settings as written to ``config.json``."""
    from c2f_jax.evaluation import EvalConfig, load_sequence

    saved = json.loads((folder / "config.json").read_text())["eval"]
    names = {f.name for f in dataclasses.fields(EvalConfig)}
    config = EvalConfig(**{k: v for k, v in saved.items() if k in names}).resolved()
    return load_sequence(config), saved


def verified_columns(taus: np.ndarray, k: int) -> np.ndarray:
    """``[Q, k]`` the columns of ``taus`` ``[Q, R]`` holding a tau (the verified candidates,
    the first ``k`` or those ``select_context_extra`` chose), in order; ``-1`` pads a row with
    fewer."""
    out = np.full((len(taus), k), -1)
    for row, verified in enumerate(~np.isnan(taus)):
        columns = np.flatnonzero(verified)[:k]
        out[row, : len(columns)] = columns
    return out


def first_k_verified(folder: Path, saved: dict) -> None:
    """Refuse a run whose verified candidates are not its first ``k`` (``select_context_extra``),
    for the tools that re-rank those columns."""
    if saved.get("select_context_extra") and saved.get("mode", "cf") == "cf":
        raise SystemExit(
            f"{folder}: its candidates were re-ranked with Scan Context before verification "
            f"(select_context_extra={saved['select_context_extra']}), so its verified ones are "
            f"not the first k={saved['k']} this tool reads; use a run with --select-context-extra 0"
        )


def run_positions(folder: Path) -> tuple[np.ndarray, dict]:
    """2-D positions of the scans a run folder evaluated, and its ``eval`` config."""
    sequence, saved = run_sequence(folder)
    positions = sequence.positions_2d
    if positions is None:
        raise SystemExit(f"{folder}: the sequence has no poses, so revisits are unknown")
    return np.asarray(positions), saved


def format_rows(name: str, hits: dict) -> list[str]:
    rows = []
    for kind in KINDS:
        for reach in ("near", "far"):
            h = hits.get(f"{kind} {reach}")
            if h:
                cells = " | ".join(f"{100 * np.mean(v):.1f}" for v in h.values())
                rows.append(f"| {name} | {kind}, {reach} | {len(h['AD'])} | {cells} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (evaluate.py, mode cf)")
    parser.add_argument("--far", type=float, default=6.0, help="metres: near / far revisits")
    parser.add_argument(
        "--list-misses",
        action="store_true",
        help="also list each query none of whose candidates is right, with its nearest scan",
    )
    args = parser.parse_args()
    lines = ["| run | revisit | queries | AD | top-K | CF |", "|---|---|---|---|---|---|"]
    pooled: dict[str, dict[str, list[bool]]] = {}
    misses, listed = [], []
    for folder in args.runs:
        positions, saved = run_positions(folder)
        with np.load(folder / "rankings.npz") as f:
            rankings = {key: f[key] for key in f.files}
        hits = split_hits(
            positions, rankings, saved["exclude"], saved["radius"], saved["k"], args.far
        )
        lines += format_rows(folder.name, hits)
        misses.append(verification_misses(positions, rankings, saved["radius"], saved["k"]))
        if args.list_misses:
            found = candidate_misses(
                positions, rankings, saved["exclude"], saved["radius"], saved["k"]
            )
            listed += format_candidate_misses(folder.name, found)
        for label, h in hits.items():
            for method, v in h.items():
                pooled.setdefault(label, {}).setdefault(method, []).extend(v)
    if len(args.runs) > 1:
        lines += format_rows("all runs", pooled)
    print("\n".join(lines))
    print(format_misses(np.concatenate(misses)))
    if args.list_misses:
        print(f"candidate misses (no right place among the candidates): {len(listed)}")
        print("\n".join(listed))


if __name__ == "__main__":
    main()
