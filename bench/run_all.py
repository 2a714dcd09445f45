"""One-command benchmark: every evaluation sequence, AD / CF / Scan Context, paper Tables I-IV.

Renders (first run) or reuses (the project cache) the simulator's evaluation split -- the
shipped KITTI trajectories 00 02 05 06 07 08 -- streams each through the online recognizer
(:func:`c2f_jax.evaluation.evaluate`, mode ``cf``: AD metrics come from the same pass), runs
the Scan Context baseline, and writes ``<out>/run_all.json`` plus ``<out>/run_all.md`` with

* Table I   Recall@1 / Recall@1% per sequence (Scan Context, Ours-AD, Ours-CF)
* Table II  AD Recall@1, 10, 15, 20, 25, 1% (candidate selection ability)
* Table III CF-K Recall@1 for K = 1, 10, 15, 20, 25, 1%
* Table IV  per-module runtime (ms)
* the paper's runtime contrast: CF with K=25 vs exhaustive overlap (BEVNet-style) on one
  sequence; the exhaustive time is extrapolated from a measured subset (stated in the output).

    python bench/run_all.py --quick        # 2 sequences, every 10th scan (~10 min here)
    python bench/run_all.py                # every sequence, every scan (about an hour or more here)

Each finished sequence is saved to ``<out>/done/<seq>.json`` with the settings and a fingerprint
of the weights; an interrupted run, started again with the same arguments, reuses them.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import platform
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from c2f_jax import metrics
from c2f_jax.config import TURNS
from c2f_jax.evaluation import EvalConfig, evaluate, prerender_sim
from c2f_jax.paths import cache_dir
from c2f_jax.pipeline import RecognizerConfig
from c2f_jax.recognizer_config import PAPER
from c2f_jax.report import jsonable

SEQUENCES = ("00", "02", "05", "06", "07", "08")
QUICK_SEQUENCES = ("00", "07")
AD_NS = (1, 10, 15, 20, 25)
CF_KS = ("1", "10", "15", "20", "25", "1%")
MODULES = (
    ("Voxelization", "Voxelization"),
    ("BEV Feature Extraction", "BEV feature extraction"),
    ("Attention-guided Descriptor Generation", "Attention-guided descriptor generation"),
    ("Affinity-based Candidate Selection", "Affinity-based candidate selection"),
    ("Pairwise Overlap Estimation (per pair)", "Pairwise overlap estimation (per pair)"),
    ("Pairwise Overlap Estimation (K pairs, per query)", "Pairwise overlap estimation (per query)"),
    ("Structure alignment of near ties (ours)", "Structure alignment of near ties (per query)"),
    (
        "Scan Context in the selection and ranking (ours)",
        "Scan Context in the selection and ranking (per query)",
    ),
    ("Total per scan (without loading)", "Total per scan (without loading)"),
)


TURN_OPTIONS = {
    "verify_turns": "query views the overlap head verifies (1: the paper; 2: also turned 180 deg; "
    "4: every quarter turn)",
    "describe_turns": "views whose descriptors are summed into each scan's (1: the paper; 2: also "
    "turned 180 deg; 4: every quarter turn)",
    "union_turns": "also verify the top K of the descriptor summed over this many turned views "
    "(1: off)",
    "select_turns": "query views whose nearest descriptor distance selects the K candidates "
    "(1: the paper; 2: also turned 180 deg; 4: every quarter turn)",
    "turn_penalty": "added to the descriptor distance of a turned query view (--select-turns > 1)",
    "verify_penalty": "subtracted from the tau of a verified query view turned across its road "
    "(90 and 270 deg, oblique views; 0: off)",
    "shifts": "metres the query's sensor is moved along its x axis for more views, selected "
    "and verified (none: the paper; write --shifts=-4,4)",
    "verify_shifts": "more such metres, for views the overlap head verifies but the selection "
    "does not use (none, the default and the paper; write --verify-shifts=8)",
    "oblique": "degrees the query is also turned by (its points rotated) for more verified views "
    "(none: the paper; write --oblique=45,135,225,315)",
    "select_oblique": "the oblique views' descriptors also select the K candidates (true/false)",
    "tie_margin": "near ties of tau within this margin are broken by structure alignment (0: off, "
    "the paper)",
    "tie_radius": "metres within which --tie-margin's alignment must place a candidate",
    "tie_peak_weight": "the aligned near ties are ordered by tau + this weight x their "
    "phase-correlation peak (0: by tau)",
    "align_yaws": "degrees the query is also turned by for the tie-break's structure views alone "
    "(default: every 15 deg that is not a multiple of 45; none: off; write --align-yaws=none)",
    "context_weight": "rank the verified candidates by tau minus this weight x their Scan Context "
    "distance to the query (0: by tau, the paper)",
    "verify_views": "verify each candidate against only this many query views, those whose "
    "headings are nearest its Scan Context heading (0: every view)",
    "select_context_extra": "the descriptor's first K and this many more ordered by descriptor "
    "distance + --select-context-weight x Scan Context distance, the first K of that verified "
    "(0: off, the paper)",
    "select_context_weight": "the Scan Context distance's weight in --select-context-extra",
    "pose_yaws": "degrees searched about the match's heading for its relative pose (default: -9 "
    "to 9 in steps of 1.5; none: off)",
    "nearest_scans": "a match farther than --nearest-beyond metres is replaced by the nearest of "
    "the database scans this many indices around it (0: off)",
    "nearest_beyond": "metres for --nearest-scans",
    "nearest_steps": "steps of --nearest-scans at most, each from the last one's match (1: one)",
    "aligned_weight": "blend each verified tau with the tau of the query voxelized from the "
    "candidate's aligned pose: (1 - w) tau + w tau_aligned (0: off, the paper)",
    "aligned_top": "--aligned-weight re-verifies only this many candidates, the first by the "
    "ranking score (0: all)",
}


def numbers(text: str) -> tuple[float, ...]:
    """``"-4,4"`` -> ``(-4.0, 4.0)``; ``""`` or ``"none"`` -> ``()`` (metres, degrees)."""
    if text.strip().lower() in ("", "none"):
        return ()
    try:
        return tuple(float(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def yes_no(text: str) -> bool:
    """``"true"`` / ``"false"`` (also yes/no, 1/0, on/off) -> bool."""
    value = text.strip().lower()
    if value in ("true", "yes", "1", "on"):
        return True
    if value in ("false", "no", "0", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def add_turn_options(parser: argparse.ArgumentParser) -> None:
    """``--verify-turns``, ``--describe-turns``, ... (RecognizerConfig's defaults) and
    ``--paper`` (parse with :func:`parse_turn_options`)."""
    parser.add_argument(
        "--paper",
        action="store_true",
        help="the paper's recognizer: every addition of this project off (RecognizerConfig."
        "paper); the recognizer options given beside it apply on top",
    )
    for name, text in TURN_OPTIONS.items():
        flag = "--" + name.replace("_", "-")
        default = getattr(RecognizerConfig, name)
        if isinstance(default, tuple):
            parser.add_argument(flag, type=numbers, default=default, help=text)
        elif isinstance(default, bool):
            parser.add_argument(flag, type=yes_no, default=default, help=text)
        elif isinstance(default, float):
            parser.add_argument(flag, type=float, default=default, help=text)
        else:
            choices = TURNS if name.endswith("_turns") else None
            parser.add_argument(flag, type=int, default=default, choices=choices, help=text)


def parse_turn_options(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """``parser``'s arguments; with ``--paper``, :data:`~c2f_jax.recognizer_config.PAPER` in
    place of the defaults of :func:`add_turn_options`'s options (those given still win)."""
    args = parser.parse_args(argv)
    if args.paper:
        defaults = {name: parser.get_default(name) for name in PAPER}
        parser.set_defaults(**PAPER)
        try:
            args = parser.parse_args(argv)
        finally:
            parser.set_defaults(**defaults)
    return args


def turn_settings(args) -> dict[str, Any]:
    """The :data:`TURN_OPTIONS` values of parsed ``args``."""
    return {name: getattr(args, name) for name in TURN_OPTIONS}


def parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="2 sequences, stride 10, smaller exhaustive subset"
    )
    parser.add_argument("--sequences", nargs="+", default=None)
    parser.add_argument(
        "--stride", type=int, default=None, help="every n-th scan (quick: 10, full: 1)"
    )
    parser.add_argument(
        "--limit", type=int, default=None, help="at most this many scans per sequence"
    )
    parser.add_argument(
        "--checkpoint", default="small", help="shipped weights; falls back to 'random' if missing"
    )
    parser.add_argument(
        "--model", default="small", help="model preset used with --checkpoint random"
    )
    parser.add_argument(
        "--exclude-seconds",
        type=float,
        default=5.0,
        help="exclusion window (paper: 50 scans = 5 s)",
    )
    parser.add_argument("--contrast-sequence", default="00")
    parser.add_argument(
        "--exhaustive-scans", type=int, default=None, help="measured subset (quick: 100, full: 400)"
    )
    parser.add_argument("--out", default=None, help="default: <cache>/run_all")
    parser.add_argument("--no-scan-context", dest="scan_context", action="store_false")
    parser.add_argument(
        "--render-workers", type=int, default=0, help="processes rendering missing scans (0: cores)"
    )
    add_turn_options(parser)
    args = parse_turn_options(parser)
    args.sequences = args.sequences or list(QUICK_SEQUENCES if args.quick else SEQUENCES)
    args.stride = args.stride or (10 if args.quick else 1)
    args.exhaustive_scans = args.exhaustive_scans or (100 if args.quick else 400)
    args.exclude = max(1, round(args.exclude_seconds * 10 / args.stride))
    args.out = Path(args.out) if args.out else cache_dir() / "run_all"
    return args


def resolve_checkpoint(args) -> tuple[str, str | None, str | None]:
    """``(checkpoint, model, note)``: the shipped weights, or random init with a note why."""
    try:
        from c2f_jax.training.checkpointing import load_pretrained

        load_pretrained(args.checkpoint)
        return args.checkpoint, None, None
    except (FileNotFoundError, ImportError) as err:
        note = f"no weights {args.checkpoint!r} ({err}); using RANDOM {args.model} weights: accuracy figures are meaningless"
        warnings.warn(note, stacklevel=2)
        return "random", args.model, note


def weights_fingerprint(checkpoint: str) -> str:
    """SHA-1 of the weights file of ``checkpoint`` (``"random"`` for random init)."""
    if checkpoint == "random":
        return "random"
    from c2f_jax.training.checkpointing import PARAMS_FILE, PRETRAINED_ROOT

    folder = Path(checkpoint) if Path(checkpoint).is_dir() else PRETRAINED_ROOT / checkpoint
    return hashlib.sha1((folder / PARAMS_FILE).read_bytes()).hexdigest()


def run_key(args, checkpoint: str, model: str | None, sequence: str) -> dict[str, Any]:
    """What a finished sequence's result depends on; a saved result is reused only if it matches."""
    return {
        "sequence": sequence,
        "stride": args.stride,
        "limit": args.limit,
        "exclude": args.exclude,
        "scan_context": args.scan_context,
        **turn_settings(args),
        "model": model,
        "weights": weights_fingerprint(checkpoint),
    }


def evaluate_sequence(args, checkpoint: str, model: str | None, seq: str) -> dict[str, Any]:
    """Evaluate one sequence, or reuse ``<out>/done/<seq>.json`` from an interrupted run of the same key."""
    key = run_key(args, checkpoint, model, seq)
    saved = args.out / "done" / f"{seq}.json"
    if saved.exists():
        run = json.loads(saved.read_text())
        if run.get("key") == jsonable(key):
            print(f"{seq}: reusing the finished result in {saved}")
            run["runtime_rows"] = runtime_rows(run["runtime"])
            return run
    t0 = time.perf_counter()
    config = eval_config(args, checkpoint, model, seq)
    prerender_sim(config, args.render_workers)
    folder, result = evaluate(config)
    run = {
        "key": key,
        "folder": str(folder),
        "scans": json.loads((folder / "config.json").read_text())["sequence"]["scans"],
        "wall_s": time.perf_counter() - t0 + result["resumed_s"],
        "resumed_at": result["resumed_at"],
        "metrics": dict(result["metrics"] or {}),
        "runtime": result["runtime"],
    }
    saved.parent.mkdir(parents=True, exist_ok=True)
    tmp = saved.with_suffix(".tmp")
    tmp.write_text(json.dumps(jsonable(run), indent=1))
    tmp.replace(saved)
    run["runtime_rows"] = runtime_rows(result["runtime"])
    print(f"{seq}: {run['scans']} scans in {run['wall_s']:.0f} s; results in {folder}")
    return run


def eval_config(args, checkpoint, model, sequence: str, **changes) -> EvalConfig:
    base = EvalConfig(
        dataset="sim",
        sequence=sequence,
        stride=args.stride,
        limit=args.limit,
        checkpoint=checkpoint,
        model=model,
        mode="cf",
        k=25,
        exclude=args.exclude,
        out=str(args.out / "runs"),
        plots=False,
        scan_context=args.scan_context,
        **turn_settings(args),
    )
    return dataclasses.replace(base, **changes)


def runtime_rows(runtime: list[dict]) -> dict[str, dict]:
    return {row["module"]: row for row in runtime}


def contrast(args, checkpoint, model, cf_run: dict) -> dict[str, Any]:
    """CF (K=25, measured on the whole sequence) vs exhaustive overlap (measured on the first
    ``exhaustive_scans`` scans, extrapolated to the whole sequence by the number of pairs)."""
    cfg = eval_config(
        args,
        checkpoint,
        model,
        args.contrast_sequence,
        mode="exhaustive",
        limit=args.exhaustive_scans,
    )
    t0 = time.perf_counter()
    _, result = evaluate(cfg)
    wall = time.perf_counter() - t0
    rows = runtime_rows(result["runtime"])
    per_pair_ms = rows["Pairwise overlap estimation (per pair)"]["mean_ms"]
    cf_rows = runtime_rows(cf_run["runtime"])
    front_ms = sum(
        cf_rows[m]["mean_ms"]
        for m in (
            "Voxelization",
            "BEV feature extraction",
            "Attention-guided descriptor generation",
        )
        if m in cf_rows
    )
    n = cf_run["scans"]
    m = n - 1 - args.exclude
    pairs = m * (m + 1) // 2
    per_scan_cf_ms = cf_rows["Total per scan (without loading)"]["mean_ms"]
    cf_measured_s = per_scan_cf_ms * n / 1e3
    from c2f_jax.sim.trajectories import get_trajectory

    n_rate = len(get_trajectory(args.contrast_sequence).poses)
    m_rate = n_rate - 1 - 50
    pairs_rate = m_rate * (m_rate + 1) // 2
    return {
        "sequence": args.contrast_sequence,
        "scans": n,
        "exhaustive_measured_subset_scans": args.exhaustive_scans,
        "exhaustive_measured_pairs": rows["Pairwise overlap estimation (per pair)"]["calls"],
        "exhaustive_measured_wall_s": wall,
        "per_pair_ms_exhaustive": per_pair_ms,
        "per_pair_ms_cf": cf_rows.get("Pairwise overlap estimation (per pair)", {}).get("mean_ms"),
        "front_end_ms_per_scan": front_ms,
        "pairs_full_sequence": pairs,
        "cf_measured_s": cf_measured_s,
        "exhaustive_extrapolated_s": (n * front_ms + pairs * per_pair_ms) / 1e3,
        "full_rate_scans": n_rate,
        "full_rate_pairs": pairs_rate,
        "cf_full_rate_extrapolated_s": n_rate * per_scan_cf_ms / 1e3,
        "exhaustive_full_rate_extrapolated_s": (n_rate * front_ms + pairs_rate * per_pair_ms) / 1e3,
        "note": (
            f"exhaustive time EXTRAPOLATED: measured {rows['Pairwise overlap estimation (per pair)']['calls']} "
            f"pairs on the first {args.exhaustive_scans} scans, scaled to all {pairs} pairs of {n} scans"
        ),
    }


def pct(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def mean(values) -> float:
    vals = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def tables(report: dict) -> str:
    seqs = list(report["sequences"])
    head = "| Methods | " + " | ".join(seqs) + " | Mean |\n|---|" + "---|" * (len(seqs) + 1)
    lines = [f"# run_all ({report['mode']})", "", *report["notes"], ""]
    lines += ["## Table I: Recall@1 / Recall@1%", "", head]
    for key, label in (("scan_context", "Scan Context"), ("ad", "Ours-AD"), ("cf", "Ours-CF")):
        r1 = [report["sequences"][s]["metrics"].get(key, {}).get("recall_at_1") for s in seqs]
        rp = [report["sequences"][s]["metrics"].get(key, {}).get("recall_at_1pct") for s in seqs]
        cells = [f"{pct(a)}/{pct(b)}" for a, b in zip(r1, rp)] + [
            f"{pct(mean(r1))}/{pct(mean(rp))}"
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Table II: candidate selection (Ours-AD Recall@N)",
        "",
        head.replace("Methods", ""),
    ]
    for n in AD_NS:
        vals = [report["sequences"][s]["metrics"]["ad"]["recall_at_n"].get(str(n)) for s in seqs]
        lines.append(
            f"| Recall@{n} | " + " | ".join(pct(v) for v in vals) + f" | {pct(mean(vals))} |"
        )
    vals = [report["sequences"][s]["metrics"]["ad"]["recall_at_1pct"] for s in seqs]
    lines.append("| Recall@1% | " + " | ".join(pct(v) for v in vals) + f" | {pct(mean(vals))} |")
    lines += ["", "## Table III: candidate number of Ours-CF (Recall@1)", "", head]
    for k in CF_KS:
        vals = [report["sequences"][s]["metrics"].get("k_ablation", {}).get(k) for s in seqs]
        lines.append(
            f"| Ours-CF-{k} | " + " | ".join(pct(v) for v in vals) + f" | {pct(mean(vals))} |"
        )
    lines += [
        "",
        "## Table IV: runtime of modules (ms, mean over scans of all sequences)",
        "",
        "| Module | Runtime |",
        "|---|---|",
    ]
    for label, ms in report["runtime_ms"].items():
        lines.append(f"| {label} | {ms:.2f} |")
    c = report.get("contrast")
    if c:
        lines += [
            "",
            f"## CF (K=25) vs exhaustive overlap, sequence {c['sequence']} ({c['scans']} scans)",
            "",
            "| | time |",
            "|---|---|",
            f"| Ours-CF, measured | {c['cf_measured_s'] / 60:.1f} min |",
            f"| Exhaustive (BEVNet-style), extrapolated | {c['exhaustive_extrapolated_s'] / 3600:.2f} h |",
        ]
        if c["scans"] != c["full_rate_scans"]:
            lines += [
                f"| Every scan ({c['full_rate_scans']} scans, exclusion 50), Ours-CF, extrapolated | {c['cf_full_rate_extrapolated_s'] / 60:.1f} min |",
                f"| Every scan, exhaustive ({c['full_rate_pairs']} pairs), extrapolated | {c['exhaustive_full_rate_extrapolated_s'] / 3600:.1f} h |",
            ]
        lines += [
            "",
            c["note"]
            + f"; {c['per_pair_ms_exhaustive']:.2f} ms per pair, front end {c['front_end_ms_per_scan']:.1f} ms per scan.",
        ]
    return "\n".join(lines) + "\n"


def pooled_runtime(runs: dict[str, dict]) -> dict[str, float]:
    """Per-module mean over all scans of all sequences (weighted by calls)."""
    out = {}
    for label, module in MODULES:
        rows = [r["runtime_rows"][module] for r in runs.values() if module in r["runtime_rows"]]
        if rows:
            out[label] = sum(r["mean_ms"] * r["calls"] for r in rows) / sum(
                r["calls"] for r in rows
            )
    return out


def main() -> None:
    args = parse()
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    checkpoint, model, note = resolve_checkpoint(args)
    notes = [
        f"Simulated evaluation split (c2f_jax.sim along the shipped KITTI trajectories), stride {args.stride}, "
        f"exclusion {args.exclude} scans ({args.exclude_seconds} s), K=25, radius {metrics.RADIUS} m; weights: {checkpoint}"
        + (f" ({model})" if model else "")
        + f"; machine: {platform.machine()}, 2 shared CPU cores.",
    ]
    if note:
        notes.append(f"WARNING: {note}")
    from c2f_jax.sim.trajectories import available_trajectories

    missing = [s for s in args.sequences if s not in available_trajectories()]
    if missing:
        notes.append(f"SKIPPED: no shipped trajectory for {missing} (c2f_jax/data/kitti/poses).")
    runs: dict[str, dict] = {}
    for seq in (s for s in args.sequences if s not in missing):
        runs[seq] = evaluate_sequence(args, checkpoint, model, seq)
    report = {
        "mode": "quick" if args.quick else "full",
        "args": {k: str(v) for k, v in vars(args).items()},
        "notes": notes,
        "sequences": runs,
        "runtime_ms": pooled_runtime(runs),
    }
    if args.contrast_sequence in runs:
        report["contrast"] = contrast(args, checkpoint, model, runs[args.contrast_sequence])
    report["wall_s"] = time.time() - t_start
    report["sequence_wall_s"] = sum(r["wall_s"] for r in runs.values())
    report["notes"].append(
        f"Wall time of this run: {report['wall_s'] / 60:.1f} min; evaluation of the sequences "
        f"(summed over the runs that produced them, resumes included): {report['sequence_wall_s'] / 60:.1f} min."
    )
    for run in runs.values():
        run.pop("runtime_rows")
    (args.out / "run_all.json").write_text(json.dumps(jsonable(report), indent=1))
    md = tables(json.loads(json.dumps(jsonable(report))))
    (args.out / "run_all.md").write_text(md)
    print(md)
    print(f"wrote {args.out / 'run_all.json'} and {args.out / 'run_all.md'}")


if __name__ == "__main__":
    main()
