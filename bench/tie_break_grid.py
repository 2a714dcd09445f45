"""The structure tie-break re-run offline on finished CF runs, over a grid of its settings.

For every revisit query of a run folder (``config.json`` + ``rankings.npz``, as
``bench/recall_split.py`` and ``evaluate.py`` write them) the phase-correlation peak and offset
of each of its K verified candidates (:mod:`c2f_jax.alignment`) are computed once, against the
query's structure views: its four quarter turns and its views voxelized turned by each of
``--yaws`` degrees (default: the run's ``oblique`` and ``align_yaws``, as the recognizer
uses them). The stored taus (minus the run's weighted Scan Context distances, with
``context_weight``) are then re-ranked by :func:`c2f_jax.alignment.tie_break` at every margin x
peak weight, the pipeline's rule (at most eight near ties aligned). With the default yaws the
run's own setting must give back the run's stored choice: the table says for how many queries it
does.

    python bench/tie_break_grid.py .cache/recall_split/runs/* --margins 0.05 0.1 0.15
    python bench/tie_break_grid.py .cache/recall_split/runs/06 --yaws $(seq 15 15 345)

``--drop-views`` first ranks each candidate by its best tau over the verified views but those
(indices in the order of the run's ``view_taus``): the run as if the recognizer had not
verified them, exact for views that do not select (``verify_shifts``; it prints the names of
the views it drops). In a run made with ``--verify-shifts=8`` view 6 is that view:

    python bench/tie_break_grid.py .cache/recall_split/runs/07 --weights 5 --drop-views 6

``--descriptor-weights`` ranks by tau minus that weight x each candidate's stored descriptor
distance (the selection's, over its turned views), the descriptor fused into the ranking.

Prints, per margin and weight, the queries ranked right (summed over the runs) and the mean
Recall@1 (%). A run whose selection was re-ranked with Scan Context (``select_context_extra``)
is read at the candidates it verified. The tool ranks the verified candidates only: a run's
choice is the first of them in its ranking, so for a run with ``nearest_scans`` the
candidate before the nearest scan of its place replaced it, and its counts are without that
step.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax import alignment, metrics
from c2f_jax.config import VoxelConfig

MARGINS = (0.05, 0.1, 0.15)
WEIGHTS = (0.0, 2.0, 5.0, 10.0)


def query_spectra(points: np.ndarray, yaws, voxel: VoxelConfig) -> jax.Array:
    """``[4 + Y, 2S, S + 1]``: the spectra of a scan's structure image under its four quarter
    turns and voxelized turned by each of ``yaws`` (degrees), as the recognizer builds them."""
    moves = np.array([(0.0, 0.0, np.radians(a)) for a in (0.0, *yaws)], np.float32)
    images = alignment.scan_structure_images(points, moves, voxel)
    return alignment.view_spectra(alignment.query_views(images))


def candidate_alignment(sequence, queries, cands, yaws, voxel: VoxelConfig):
    """``(offsets [Q, K] m, peaks [Q, K])`` of every query against each of its candidates
    (``-1``: ``inf`` and ``nan``)."""
    packed: dict[int, jax.Array] = {}

    def structure(i: int) -> jax.Array:
        if i not in packed:
            image = alignment.scan_structure_images(sequence[i].points, np.zeros((1, 3)), voxel)
            packed[i] = alignment.pack(image)[0]
        return packed[i]

    offsets, peaks = np.full(cands.shape, np.inf), np.full(cands.shape, np.nan)
    for r, q in enumerate(queries):
        valid = cands[r] >= 0
        if not valid.any():
            continue
        spectra = query_spectra(sequence[int(q)].points, yaws, voxel)
        rows = jnp.stack([structure(int(j)) for j in cands[r][valid]])
        shift, peak = alignment.phase_offsets(spectra, rows)
        offsets[r, valid] = alignment.offset_metres(np.asarray(shift), voxel, rows.shape[-2])
        peaks[r, valid] = np.asarray(peak)
    return offsets, peaks


def choices(taus, offsets, peaks, margin: float, radius: float, weight: float) -> np.ndarray:
    """``[Q]`` column ranked first per query by the recognizer's rule (:func:`alignment.tie_break`
    reads the offsets and peaks of the near ties only)."""
    rows = zip(taus, offsets, peaks)
    return np.array([alignment.tie_break(t, o, margin, radius, p, weight)[0] for t, o, p in rows])


def load_run(folder: Path, yaws=None, context: bool = False):
    """A run folder's revisit queries: ``dict`` with ``queries`` ``[Q]``, ``cands``, ``right``
    ``[Q, K]``, ``taus``, ``context`` (Scan Context distances; zeros unless the run stored them
    or ``context`` asks to compute them), ``offsets``, ``peaks``, the stored first column
    ``stored`` ``[Q]`` and the run's ``eval`` settings."""
    from revisit_kinds import run_sequence

    from c2f_jax.evaluation import EvalConfig, load_model

    sequence, saved = run_sequence(folder)
    if saved["mode"] != "cf":
        raise SystemExit(f"{folder}: a {saved['mode']!r} run; the tie-break needs mode 'cf'")
    net, _ = load_model(EvalConfig(checkpoint=saved["checkpoint"], model=saved["model"]))
    return run_arrays(folder, sequence, saved, net.config.voxel, yaws, context)


def context_distances(sequence, queries, cands) -> np.ndarray:
    """``[Q, K]`` Scan Context distance of every query to each of its candidates (``-1``:
    ``nan``), as the recognizer's ``context_weight`` computes them."""
    from c2f_jax.baselines import scan_context

    contexts: dict[int, np.ndarray] = {}

    def of(i: int) -> np.ndarray:
        if i not in contexts:
            contexts[i] = scan_context.scan_context(sequence[i].points)
        return contexts[i]

    out = np.full(cands.shape, np.nan)
    for r, q in enumerate(queries):
        valid = cands[r] >= 0
        if valid.any():
            rows = np.stack([of(int(j)) for j in cands[r][valid]])
            out[r, valid] = scan_context.column_shift_distance(of(int(q)), rows)[0]
    return out


def run_arrays(
    folder: Path, sequence, saved: dict, voxel: VoxelConfig, yaws=None, context: bool = False
) -> dict:
    """:func:`load_run` of a run over ``sequence`` (given, e.g. one not in the registry). Its
    ``k`` verified candidates are the columns holding a tau (the first ``k``, or those a
    selection re-ranked with ``select_context_extra`` chose); ``views`` ``[Q, K, T]`` are their
    per-view taus where the run stored them (else ``None``)."""
    from revisit_kinds import verified_columns

    with np.load(folder / "rankings.npz") as f:
        queries, cands, taus, ranking, descriptor = (
            f[n] for n in ("queries", "candidates", "taus", "ranking", "distances")
        )
        stored_context, views = f.get("context_distances"), f.get("view_taus")
    positions = np.asarray(sequence.positions_2d)
    keep = metrics.revisits(positions, saved["exclude"], saved["radius"])[queries]
    columns = verified_columns(taus[keep], saved["k"])
    valid = columns >= 0

    def verified(array: np.ndarray, fill) -> np.ndarray:
        at = np.maximum(columns, 0).reshape(*columns.shape, *(1,) * (array.ndim - 2))
        mask = valid.reshape(at.shape)
        return np.where(mask, np.take_along_axis(array[keep], at, axis=1), fill)

    queries, cands, taus = queries[keep], verified(cands, -1), verified(taus, np.nan)
    descriptor = verified(descriptor, np.nan)
    views = None if views is None else verified(views, np.nan)
    if stored_context is not None:
        distances = verified(stored_context, np.nan)
    elif context:
        distances = context_distances(sequence, queries, cands)
    else:
        distances = np.zeros_like(taus)
    ranked = ranking[keep]
    member = ranked[:, :, None] == cands[:, None, :]  # [Q, R, K]
    first = np.argmax(member.any(axis=2), axis=1)  # before the nearest scan of its place
    stored = np.argmax(member[np.arange(len(ranked)), first], axis=1)
    own = (*(saved.get("oblique") or ()), *(saved.get("align_yaws") or ()))
    yaws = own if yaws is None else tuple(yaws)
    offsets, peaks = candidate_alignment(sequence, queries, cands, yaws, voxel)
    right = metrics.match_correct(positions, queries, cands, saved["radius"])
    return dict(
        right=right, queries=queries, cands=cands, taus=taus, context=distances,
        descriptor=descriptor,
        offsets=offsets, peaks=peaks, stored=stored, saved=saved, views=views,
        own_views=tuple(yaws) == tuple(own),
    )  # fmt: skip


def view_names(saved: dict) -> list[str]:
    """The name of each verified view of a run, in the order of ``view_taus``; those that also
    selected the candidates end in ``(selects)``."""
    turns = saved.get("verify_turns", 1)
    select_turns = saved.get("select_turns", 1)
    step = turns // max(1, min(turns, select_turns))
    names = [f"turned {360 * t // turns} deg" + (" (selects)" if t % step == 0 else "")
             for t in range(turns)]  # fmt: skip
    names += [f"shifted {s:+g} m (selects)" for s in saved.get("shifts") or ()]
    names += [f"shifted {s:+g} m, verified only" for s in saved.get("verify_shifts") or ()]
    selects = " (selects)" if saved.get("select_oblique") else ""
    return names + [f"oblique {a:g} deg{selects}" for a in saved.get("oblique") or ()]


def without_views(run: dict, drop) -> dict:
    """``run`` with each candidate's tau the best over its verified views but those at the
    indices ``drop`` (the order of ``view_taus``: the quarter turns, ``shifts``,
    ``verify_shifts``, ``oblique``): the ranking as if the recognizer had not verified them.
    Exact for views that do not select (``verify_shifts``, the oblique views without
    ``select_oblique``) in a run whose taus were not re-verified aligned (``aligned_weight``)."""
    views = run["views"]
    if views is None:
        raise SystemExit("the run stored no per-view taus (view_taus); rerun it to drop views")
    if run["saved"].get("verify_penalty"):
        raise SystemExit("the run penalised some views (verify_penalty); views cannot be dropped")
    if run["saved"].get("aligned_weight"):
        raise SystemExit(
            "the run blended each tau with an aligned re-verification (aligned_weight): views "
            "cannot be dropped; rerun it with --aligned-weight 0"
        )
    drop = sorted({int(i) for i in drop})
    if drop and not 0 <= drop[0] <= drop[-1] < views.shape[-1]:
        raise SystemExit(f"views {drop}: the run verified {views.shape[-1]} views, 0-based")
    kept = np.delete(views, drop, axis=-1)
    unverified = np.isnan(kept).all(axis=-1)
    best = np.where(unverified, np.nan, np.nanmax(np.where(unverified[..., None], 0.0, kept), -1))
    return {**run, "taus": best, "own_views": False}


def scores(
    run: dict, context_weight: float | None = None, descriptor_weight: float = 0.0
) -> np.ndarray:
    """``[Q, K]`` what ranks: tau minus ``context_weight`` (default: the run's) x the Scan
    Context distance, minus ``descriptor_weight`` x the descriptor distance."""
    weight = run["saved"].get("context_weight", 0.0) if context_weight is None else context_weight
    out = run["taus"] - weight * run["context"] if weight else run["taus"]
    return out - descriptor_weight * run["descriptor"] if descriptor_weight else out


def grid(
    runs: list[dict], margins, weights, context_weights=(None,), descriptor_weights=(0.0,)
) -> dict[tuple[float, float, float | None, float], int]:
    """Queries ranked right, summed over ``runs``, per ``(margin, weight, context weight,
    descriptor weight)`` (the runs' own ``tie_radius``; context weight ``None``: each run's
    own)."""
    out = {}
    settings = itertools.product(margins, weights, context_weights, descriptor_weights)
    for margin, weight, fused, by_descriptor in settings:
        key = (margin, weight, fused, by_descriptor)
        out[key] = 0
        for run in runs:
            radius = run["saved"]["tie_radius"]
            taus = scores(run, fused, by_descriptor)
            first = choices(taus, run["offsets"], run["peaks"], margin, radius, weight)
            out[key] += int(run["right"][np.arange(len(first)), first].sum())
    return out


def reproduced(run: dict) -> int:
    """How many of a run's queries its own tie-break setting ranks as the run did."""
    s = run["saved"]
    first = choices(
        scores(run), run["offsets"], run["peaks"], s["tie_margin"], s["tie_radius"],
        s["tie_peak_weight"],
    )  # fmt: skip
    return int((first == run["stored"]).sum())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (mode cf)")
    parser.add_argument("--margins", nargs="+", type=float, default=list(MARGINS))
    parser.add_argument("--weights", nargs="+", type=float, default=list(WEIGHTS))
    parser.add_argument(
        "--yaws", nargs="*", type=float, default=None, help="degrees; default: the run's oblique"
    )
    parser.add_argument(
        "--context-weights",
        nargs="+",
        type=float,
        default=None,
        help="also grid context_weight (tau minus this x the Scan Context distance; computed "
        "from the scans unless the run stored them); default: each run's own",
    )
    parser.add_argument(
        "--drop-views",
        nargs="*",
        type=int,
        default=[],
        help="rank each candidate by its best tau without these verified views (0-based, the "
        "order of view_taus: the quarter turns, shifts, verify_shifts, oblique)",
    )
    parser.add_argument(
        "--descriptor-weights",
        nargs="+",
        type=float,
        default=[0.0],
        help="also grid ranking by tau minus this x the stored descriptor distance",
    )
    args = parser.parse_args()
    fused = args.context_weights is not None
    runs = []
    for folder in args.runs:
        r = load_run(folder, args.yaws, context=fused)
        if args.drop_views:
            r = without_views(r, args.drop_views)
            names = view_names(r["saved"])
            dropped = [names[i] if i < len(names) else f"view {i}" for i in args.drop_views]
            exact = (
                ""
                if all("selects" not in n for n in dropped)
                else ("; not exact: a view that selected changes the candidates too")
            )
            print(f"{folder}: dropped {', '.join(dropped)}{exact}")
        runs.append(r)
        check = (
            f"; its own setting gives back its choice for {reproduced(r)}"
            if r["own_views"]
            else " (other views than the run's)"
        )
        print(
            f"{folder}: {len(r['taus'])} queries, the right place among the candidates for "
            f"{int(r['right'].any(axis=1).sum())}, ranked right by the run "
            f"{int(r['right'][np.arange(len(r['stored'])), r['stored']].sum())}{check}",
            flush=True,
        )
    total = sum(len(r["taus"]) for r in runs)
    context_weights = args.context_weights if fused else [None]
    counts = grid(runs, args.margins, args.weights, context_weights, args.descriptor_weights)
    for c, d in itertools.product(context_weights, args.descriptor_weights):
        own = "each run's own" if c is None else f"{c:g}"
        print(f"\nqueries ranked right of {total} (Recall@1 %), margin x peak weight, "
              f"context weight {own}, descriptor weight {d:g}")  # fmt: skip
        print("| margin | " + " | ".join(f"weight {w:g}" for w in args.weights) + " |")
        print("|---" * (len(args.weights) + 1) + "|")
        for m in args.margins:
            cells = [
                f"{counts[m, w, c, d]} ({100 * counts[m, w, c, d] / total:.1f})"
                for w in args.weights
            ]
            print(f"| {m:g} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
