"""Cost of the relative pose stage (the pose search and the nearest scan's walk) per query.

    python bench/pose_stage.py                  # simulated 07, every 4th scan searched
    python bench/pose_stage.py --sequence 00 --every 10 --limit 2000

Every scan is inserted and every ``--every``-th one searched with the defaults (the shipped
weights), so most queries have no revisit, as in a drive. Prints the pose stage's milliseconds
per searched query (median, mean, 95th percentile) and the total per query, the first query
(compiling) left out, and how many queries' matches end beyond ``nearest_beyond``. Run it at
two commits to compare them.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from c2f_jax.evaluation import (
    EvalConfig,
    load_model,
    load_sequence,
    prerender_sim,
    recognizer_config,
    run_sequence,
)
from c2f_jax.pipeline import PlaceRecognizer


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sequence", default="07")
    parser.add_argument("--seed", type=int, default=0, help="simulator world seed")
    parser.add_argument("--every", type=int, default=4, help="search every n-th scan")
    parser.add_argument("--limit", type=int, default=None, help="first scans only")
    parser.add_argument("--checkpoint", default="small")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    return parser.parse_args(argv)


def summary(ms: np.ndarray) -> dict[str, float]:
    if not len(ms):
        return {"queries": 0}
    return {
        "queries": len(ms),
        "median_ms": float(np.median(ms)),
        "mean_ms": float(ms.mean()),
        "p95_ms": float(np.percentile(ms, 95)),
    }


def main(argv=None) -> None:
    args = parse(argv)
    config = EvalConfig(
        dataset="sim", sequence=args.sequence, seed=args.seed, limit=args.limit,
        checkpoint=args.checkpoint,
    ).resolved()  # fmt: skip
    prerender_sim(config)
    sequence = load_sequence(config)
    net, params = load_model(config)
    recognizer = PlaceRecognizer(net, params, recognizer_config(config, len(sequence)))
    searched = np.arange(len(sequence)) % args.every == args.every - 1
    record = run_sequence(recognizer, sequence, args.progress, queries=searched)
    results = [r for r in record.answered[1:] if "pose" in r.timings]
    pose = np.asarray([r.timings["pose"] for r in results]) * 1e3
    total = np.asarray([sum(r.timings.values()) for r in results]) * 1e3
    beyond = recognizer.config.nearest_beyond
    far = sum(bool(np.hypot(*r.translation) > beyond) for r in results)
    out = {"sequence": record.name, "pose": summary(pose), "total": summary(total)}
    out[f"matches ending beyond {beyond} m"] = far
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
