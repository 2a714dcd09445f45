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
from query_views import add_sequence_options, weights_and_sequence
from tqdm import tqdm

from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig


def same_answer(a, b) -> bool:
    pairs = [(a.ranking, b.ranking), (a.taus, b.taus), (a.ranking_scores, b.ranking_scores)]
    return all(np.array_equal(x, y, equal_nan=True) for x, y in pairs)


def roundtrip(
    net, params, seq, database: int, config: RecognizerConfig, repeats: int = 1, radius=10.0
) -> dict:
    """The map of ``seq``'s first ``database`` scans saved and loaded ``repeats`` times:
    ``{"megabytes", "save_s", "load_s"}`` (medians), and over the later scans with a place of
    the map within ``radius`` m, ``"queries"``, ``"same"`` (answered alike by both) and
    ``"right"`` (the loaded map's first match within ``radius``)."""
    pos = np.asarray(seq.positions_2d)
    later = np.arange(database, len(seq))
    gaps = np.linalg.norm(pos[later, None] - pos[None, :database], axis=-1).min(axis=1)
    queries = later[gaps < radius]
    built = PlaceRecognizer(net, params, config)
    for i in tqdm(range(database), desc="map", unit="scan"):
        built.add(seq[i])
    saves, loads = [], []
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "map.npz"
        for _ in range(repeats):
            start = time.perf_counter()
            built.save(path)
            saves.append(time.perf_counter() - start)
            start = time.perf_counter()
            loaded = PlaceRecognizer.load(path, net, params)
            loads.append(time.perf_counter() - start)
        megabytes = path.stat().st_size / 1e6
    same = right = 0
    for i in tqdm(queries, desc="queries", unit="scan"):
        a, b = built.query(seq[int(i)], exclude=0), loaded.query(seq[int(i)], exclude=0)
        same += same_answer(a, b)
        right += bool(np.linalg.norm(pos[b.match] - pos[i]) < radius)
    return {
        "megabytes": megabytes,
        "save_s": float(np.median(saves)),
        "load_s": float(np.median(loads)),
        "queries": len(queries),
        "same": same,
        "right": right,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_sequence_options(parser, database=700)
    parser.add_argument("--storage", default=RecognizerConfig.storage)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--radius", type=float, default=10.0)
    args = parser.parse_args()
    net, params, seq = weights_and_sequence(args)
    config = dataclasses.replace(RecognizerConfig(), storage=args.storage)
    out = roundtrip(net, params, seq, args.database, config, args.repeats, args.radius)
    n = out["queries"]
    print(f"{seq.name}: map of {args.database} scans, storage {args.storage}")
    print(
        f"file {out['megabytes']:.1f} MB ({1e3 * out['megabytes'] / args.database:.1f} kB per scan)"
    )
    print(f"save {out['save_s']:.2f} s, load {out['load_s']:.2f} s (median of {args.repeats})")
    print(f"same answer from the loaded map for {out['same']} of {n} queries")
    print(
        f"Recall@1 of the loaded map: {out['right']} of {n} ({100 * out['right'] / max(1, n):.1f} %)"
    )


if __name__ == "__main__":
    main()
