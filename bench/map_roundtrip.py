"""A map saved and loaded back: its size on disk, the save and load seconds, and whether the
loaded map answers every query as the recognizer that built it, in one run.

    python bench/map_roundtrip.py                        # shipped weights, simulated 07
    python bench/map_roundtrip.py --database 700 --storage int8

The map is the first ``--database`` scans of the sequence (added, not searched); the queries
are the later scans with a place of the map within 10 m (07: the drive's end, back at its
start), each searched against the whole map (``exclude = 0``) by the recognizer that built it
and by the one loaded from the file. Prints the file's MB (and per scan), the median save and
load seconds of ``--repeats`` round trips, how many queries got the same ranking, taus and
scores from both, and Recall@1 of the loaded map (right: within 10 m).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig


def same_answer(a, b) -> bool:
    pairs = [(a.ranking, b.ranking), (a.taus, b.taus), (a.ranking_scores, b.ranking_scores)]
    return all(np.array_equal(x, y, equal_nan=True) for x, y in pairs)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", default="small")
    parser.add_argument("--sequence", default="07")
    parser.add_argument("--database", type=int, default=700)
    parser.add_argument("--storage", default=RecognizerConfig.storage)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--radius", type=float, default=10.0)
    args = parser.parse_args()
    from c2f_jax.evaluation import EvalConfig, load_model, load_sequence

    config = EvalConfig(checkpoint=args.checkpoint, sequence=args.sequence, stride=1).resolved()
    net, params = load_model(config)
    seq = load_sequence(config)
    pos = np.asarray(seq.positions_2d)
    mapped = pos[: args.database]
    later = np.arange(args.database, len(seq))
    near = np.linalg.norm(pos[later, None] - mapped[None], axis=-1).min(axis=1) < args.radius
    queries = later[near]
    recognizer_config = dataclasses.replace(RecognizerConfig(), storage=args.storage)
    built = PlaceRecognizer(net, params, recognizer_config)
    for i in tqdm(range(args.database), desc="map", unit="scan"):
        built.add(seq[i])
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "map.npz"
        saves, loads = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            built.save(path)
            saves.append(time.perf_counter() - start)
            start = time.perf_counter()
            loaded = PlaceRecognizer.load(path, net, params)
            loads.append(time.perf_counter() - start)
        megabytes = path.stat().st_size / 1e6
    same = right = 0
    for i in tqdm(queries, desc="queries", unit="scan"):
        scan = seq[int(i)]
        a, b = built.query(scan, exclude=0), loaded.query(scan, exclude=0)
        same += same_answer(a, b)
        right += bool(np.linalg.norm(pos[b.match] - pos[i]) < args.radius)
    print(f"{seq.name}: map of {args.database} scans, storage {args.storage}")
    print(f"file {megabytes:.1f} MB ({1e3 * megabytes / args.database:.1f} kB per scan)")
    print(
        f"save {np.median(saves):.2f} s, load {np.median(loads):.2f} s (median of {args.repeats})"
    )
    print(f"same answer from the loaded map for {same} of {len(queries)} queries")
    print(
        f"Recall@1 of the loaded map: {right} of {len(queries)} ({100 * right / max(1, len(queries)):.1f} %)"
    )


if __name__ == "__main__":
    main()
