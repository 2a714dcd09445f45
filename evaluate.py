"""Loop-closure evaluation by the paper's protocol; with no flags, the built-in demo.

    python evaluate.py                                   # simulated KITTI 07, shipped small weights
    python evaluate.py --dataset=kitti --root=/data/kitti --sequence=00
    python evaluate.py --mode=ad                         # descriptor only
    python evaluate.py --mode=exhaustive --limit=300     # overlap against every database scan

Writes ``<out>/<run>/`` (+ ``<out>/latest``): metrics.json, config.json, closures.csv,
runtime.csv, rankings.npz, plots, summary.txt; prints the summary table. A long run keeps a
journal in ``<out>/.journal/`` every ``--journal_every`` seconds: stopped, the same command
goes on from its last save.
"""

import dataclasses
import sys

from absl import app, flags, logging

_F = flags.FLAGS
flags.DEFINE_enum("dataset", "sim", ["sim", "kitti", "kitti360", "folder"], "Dataset loader.")
flags.DEFINE_string("root", None, "Dataset root folder; for sim, where renders are cached.")
flags.DEFINE_string(
    "sequence",
    None,
    "Sequence id (default sim: 07, the demo; kitti: 00; kitti360: 0009). For sim, the shipped "
    "KITTI trajectory to drive; for folder, an optional subfolder of --root.",
)
flags.DEFINE_integer("stride", None, "Use every stride-th scan (default: 1).")
flags.DEFINE_integer("limit", None, "Use at most this many scans.")
flags.DEFINE_string("checkpoint", "small", "Shipped weights name, a weights folder, or 'random'.")
flags.DEFINE_string("model", None, "Model preset (paper/small/tiny); must match the checkpoint.")
flags.DEFINE_enum(
    "mode",
    "cf",
    ["ad", "cf", "exhaustive"],
    "Descriptor only, coarse-to-fine, or exhaustive overlap.",
)
flags.DEFINE_integer("k", 25, "Candidates verified by the overlap head (cf).")
flags.DEFINE_integer("exclude", 50, "Exclusion window: the newest scans a query may not match.")
flags.DEFINE_float("radius", 10.0, "True-match radius in metres (2-D).")
flags.DEFINE_float(
    "threshold",
    0.5,
    "Accept a loop closure when its score (cf: tau minus context_weight x the Scan Context "
    "distance) reaches this.",
)
flags.DEFINE_bool(
    "paper",
    False,
    "The paper's recognizer: every addition of this project off (RecognizerConfig.paper); the "
    "recognizer options given beside it apply on top.",
)
flags.DEFINE_integer(
    "verify_turns",
    None,
    "Verify the query as it is (1, the paper), also turned by 180 degrees (2: reverse "
    "revisits) or by every quarter turn (4: crossings too); each candidate keeps its best "
    "overlap. Default: RecognizerConfig's (4).",
)
flags.DEFINE_integer(
    "describe_turns",
    None,
    "Describe each scan as it is (1, the paper), or by the normalized sum of its descriptors "
    "as it is and turned by 180 degrees (2) or by every quarter turn (4). Default: "
    "RecognizerConfig's (1).",
)
flags.DEFINE_integer(
    "union_turns",
    None,
    "cf: also verify the top k of the descriptor summed over this many turned views (2 or 4; "
    "up to 2k pairs). Default: RecognizerConfig's (1: off).",
)
flags.DEFINE_integer(
    "select_turns",
    None,
    "Select the k candidates by the nearest of the query's descriptors as it is (1, the paper), "
    "also turned by 180 degrees (2) or by every quarter turn (4: crossings); needs "
    "describe_turns=1. Default: RecognizerConfig's (4).",
)
flags.DEFINE_float(
    "turn_penalty",
    None,
    "Added to the descriptor distance of a turned query view (select_turns > 1). "
    "Default: RecognizerConfig's (0.05).",
)
flags.DEFINE_float(
    "verify_penalty",
    None,
    "Subtracted from the overlap score of a verified query view turned across its road (by 90 "
    "or 270 degrees, the oblique views). Default: RecognizerConfig's (0: off).",
)
flags.DEFINE_list(
    "shifts",
    None,
    "Metres (comma-separated) by which the query's sensor is moved along its x axis for more "
    "views, selected and verified like the turned ones; empty: none (the paper). Default: "
    "RecognizerConfig's (-4,4).",
)
flags.DEFINE_list(
    "verify_shifts",
    None,
    "Metres (comma-separated) by which the query's sensor is also moved along its x axis for "
    "views the overlap head verifies but the selection does not use; empty: none (the paper). "
    "Default: RecognizerConfig's (none).",
)
flags.DEFINE_list(
    "oblique",
    None,
    "Degrees (comma-separated) by which the query is also turned (its points rotated) for more "
    "views the overlap head verifies, e.g. 45,135,225,315; empty: none. Default: "
    "RecognizerConfig's (45,135,225,315).",
)
flags.DEFINE_bool(
    "select_oblique",
    None,
    "The oblique views' descriptors also select the k candidates (turn_penalty added); needs "
    "describe_turns=1. Default: RecognizerConfig's (True).",
)
flags.DEFINE_float(
    "tie_margin",
    None,
    "cf: among the candidates within this much of the best overlap score, those whose structure "
    "aligns with the query's within --tie_radius metres come first; 0: off (the paper). "
    "Default: RecognizerConfig's (0.1).",
)
flags.DEFINE_float(
    "tie_radius", None, "Metres for --tie_margin's alignment. Default: RecognizerConfig's (10)."
)
flags.DEFINE_float(
    "tie_peak_weight",
    None,
    "Order the aligned near ties of --tie_margin by tau + this weight x their phase-correlation "
    "peak; 0: by tau. Default: RecognizerConfig's (5).",
)
flags.DEFINE_list(
    "align_yaws",
    None,
    "Degrees (comma-separated) by which the query is also turned for the tie-break's structure "
    "views alone (beside its quarter turns and oblique views); empty: none. Default: "
    "RecognizerConfig's (every 15 degrees that is not a multiple of 45).",
)
flags.DEFINE_float(
    "context_weight",
    None,
    "cf: rank the verified candidates by tau minus this weight x their Scan Context distance to "
    "the query; 0: by tau alone (the paper). Default: RecognizerConfig's (0.7).",
)
flags.DEFINE_integer(
    "verify_views",
    None,
    "cf: verify each candidate against only this many of the query's views, those whose headings "
    "are nearest its Scan Context heading; 0: every view. Default: RecognizerConfig's (0).",
)
flags.DEFINE_integer(
    "select_context_extra",
    None,
    "cf: the descriptor's first k candidates and this many more are ordered by descriptor "
    "distance + --select_context_weight x Scan Context distance, and the first k of that order "
    "are verified; 0: the descriptor's first k (the paper). Default: RecognizerConfig's (10).",
)
flags.DEFINE_float(
    "select_context_weight",
    None,
    "The Scan Context distance's weight in --select_context_extra. Default: RecognizerConfig's "
    "(2).",
)
flags.DEFINE_list(
    "pose_yaws",
    None,
    "cf with the tie-break: degrees (comma-separated) searched about the match's heading for the "
    "closure's relative pose (heading and translation); empty: off. Default: RecognizerConfig's "
    "(-9 to 9 in steps of 1.5).",
)
flags.DEFINE_integer(
    "nearest_scans",
    None,
    "cf with --pose_yaws: a match whose translation is longer than --nearest_beyond metres is "
    "replaced by the nearest (by its translation) of the database scans this many indices "
    "before and after it; 0: off. Default: RecognizerConfig's (5).",
)
flags.DEFINE_float(
    "nearest_beyond", None, "Metres for --nearest_scans. Default: RecognizerConfig's (7.5)."
)
flags.DEFINE_integer(
    "nearest_steps",
    None,
    "Steps of --nearest_scans at most, each from the last one's match while it is still farther "
    "than --nearest_beyond; 1: one step. Default: RecognizerConfig's (12).",
)
flags.DEFINE_float(
    "aligned_weight",
    None,
    "cf: each verified candidate's overlap score becomes (1 - w) tau + w tau_aligned, tau_aligned "
    "the score of the query voxelized from the candidate's sensor as structure alignment places "
    "it; 0: off (the paper). Default: RecognizerConfig's (0.5).",
)
flags.DEFINE_integer(
    "aligned_top",
    None,
    "--aligned_weight re-verifies only this many candidates, the first by the ranking score; 0: "
    "all. Default: RecognizerConfig's (0).",
)
flags.DEFINE_integer("focus_query", None, "Scan for the descriptor-distance plot.")
flags.DEFINE_integer("seed", 0, "Simulator seed / random-init seed.")
flags.DEFINE_string("out", "results", "Folder receiving the run folders and the 'latest' link.")
flags.DEFINE_bool("plots", True, "Write the PNG figures.")
flags.DEFINE_bool("scan_context", True, "Also run the Scan Context baseline (needs poses).")
flags.DEFINE_bool(
    "save_map", False, "Also save the database as map.npz in the run folder (PlaceRecognizer.load)."
)
flags.DEFINE_float(
    "journal_every",
    600.0,
    "Seconds between saves of the pass to <out>/.journal/: a run stopped and started again with "
    "the same flags goes on from the last save. 0: no journal.",
)


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)  # keep jax's backend probing off the terminal
    from c2f_jax.evaluation import EvalConfig, evaluate
    from c2f_jax.recognizer_config import NUMBER_LISTS
    from c2f_jax.report import summary_table

    fields = (f.name for f in dataclasses.fields(EvalConfig))
    given = {name: getattr(_F, name) for name in fields if name in _F}
    for name, unit in NUMBER_LISTS:
        if given.get(name) is not None:
            try:
                given[name] = tuple(float(s) for s in given[name])
            except ValueError:
                sys.exit(f"evaluate.py: --{name} takes {unit}, got {','.join(given[name])!r}")
    make = EvalConfig.paper if _F.paper else EvalConfig
    config = make(**{k: v for k, v in given.items() if v is not None})
    try:
        folder, result = evaluate(config)
    except (ValueError, FileNotFoundError, ImportError) as err:
        sys.exit(f"evaluate.py: {err}")
    except KeyboardInterrupt:
        resumes = f"; the same command resumes from {config.out}/.journal/"
        sys.exit(f"evaluate.py: stopped{resumes if config.journal_every > 0 else ''}")
    print(summary_table(folder.name, result, result["runtime"]))
    if result["resumed_at"]:
        print(f"resumed from its journal at scan {result['resumed_at']}")
    print(f"results: {folder}")
    if config.save_map:
        print(f"map: {folder / 'map.npz'} (c2f_jax.PlaceRecognizer.load reads it)")


if __name__ == "__main__":
    app.run(main)
