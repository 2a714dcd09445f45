"""Recall@1 split by revisit direction on held-out training-style sources (not the evaluation split).

For each revisit query (a scan within 10 m of one more than 50 frames earlier) of each source,
the nearest earlier scan tells whether the revisit is *same-direction* or *reverse* (headings
more than 90 degrees apart). Reported per source and direction:

* ``AD``: the nearest descriptor is within 10 m (descriptor only);
* ``top-K``: one of the ``K`` nearest descriptors is (the ceiling of coarse-to-fine);
* ``CF``: the candidate with the highest overlap score tau is (the query as it is);
* ``CF-turned``: the same with each candidate's best tau over the query and the query turned by
  180 degrees (``RecognizerConfig.verify_turns = 2``);
* ``CF-4turns``: the best tau over the query turned by every quarter turn (``verify_turns = 4``,
  the default of the pipeline);
* ``CF-turned+w``: for each ``--fusion-weights`` w, ranked by ``tau + w * (1 - d^2 / 2)`` (d: the
  descriptor distance), pooled over sources and directions (an offline check, not a pipeline mode).

    python bench/heading_split.py --checkpoint small
    python bench/heading_split.py --checkpoint DIR --sources sim:proc1900:1900,sim:10+revisit:1910

Scans come from the bit-packed training cache (built on first use), every ``--stride``-th.
"""

from __future__ import annotations

import argparse

import numpy as np

from c2f_jax import metrics
from c2f_jax.model import Network
from c2f_jax.pipeline import RecognizerConfig
from c2f_jax.training.cache import load_scan_set, parse_sources
from c2f_jax.training.checkpointing import load_pretrained
from c2f_jax.training.evaluate import padded_map, window_scans

METHODS = ("AD", "top-K", "CF", "CF-turned", "CF-4turns")


def split_by_heading(
    net,
    params,
    scans,
    k: int = 25,
    exclude_frames: int = 50,
    fusion: tuple[float, ...] = (),
    describe_turns: int = RecognizerConfig.describe_turns,
) -> dict:
    """``{source: {method: {"same": [hits], "reverse": [hits]}}}`` over the revisit queries
    (methods: :data:`METHODS` and ``CF-turned+w`` for each weight ``w`` of ``fusion``).
    Descriptors as the pipeline makes them with ``RecognizerConfig.describe_turns``."""
    if net.config.descriptor.turns > 1:
        describe_turns = 1  # a pooling descriptor is turn-invariant already
    turns = 4
    views = padded_map(
        lambda i: net.encode_turns(params, scans.bev(i), turns).astype(np.float16),
        np.arange(len(scans)),
        8,
    )
    desc = padded_map(
        lambda v: net.describe_turned(params, v.astype(np.float32), describe_turns), views, 64
    )
    out = {}
    for s in np.unique(scans.seq):
        idx = np.flatnonzero(scans.seq == s)
        pos, d, v = scans.positions[idx], desc[idx], views[idx]
        forward = scans.poses[idx][:, [0, 2], 0]
        heading = np.arctan2(forward[:, 1], forward[:, 0])
        ex = window_scans(scans.frames[idx], exclude_frames)
        hits = {m: {"same": [], "reverse": []} for m in METHODS + fused_names(fusion)}
        for q in np.flatnonzero(metrics.revisits(pos, exclude=ex, radius=metrics.RADIUS)):
            near = np.linalg.norm(pos[: q - ex] - pos[q], axis=1)
            turn = abs(np.angle(np.exp(1j * (heading[q] - heading[np.argmin(near)]))))
            kind = "reverse" if turn > np.pi / 2 else "same"
            dist = np.sum((d[: q - ex] - d[q]) ** 2, axis=1)
            top = np.argsort(dist)[:k]
            ok = near[top] < metrics.RADIUS
            cands = v[top, 0].astype(np.float32)
            taus = [
                np.asarray(net.verify(params, view, cands)[0]) for view in v[q].astype(np.float32)
            ]
            hits["AD"][kind].append(ok[0])
            hits["top-K"][kind].append(ok.any())
            hits["CF"][kind].append(ok[np.argmax(taus[0])])
            hits["CF-turned"][kind].append(ok[np.argmax(np.maximum(taus[0], taus[2]))])
            hits["CF-4turns"][kind].append(ok[np.argmax(np.max(taus, axis=0))])
            for w, name in zip(fusion, fused_names(fusion)):
                score = np.maximum(taus[0], taus[2]) + w * (1.0 - dist[top] / 2.0)
                hits[name][kind].append(ok[np.argmax(score)])
        out[scans.names[s]] = hits
    return out


def fused_names(fusion: tuple[float, ...]) -> tuple[str, ...]:
    return tuple(f"CF-turned+{w:g}" for w in fusion)


def pooled(result: dict) -> dict[str, float]:
    """Recall@1 in % of every method over all sources and directions."""
    methods = next(iter(result.values())).keys()
    return {
        m: 100 * float(np.mean([h for r in result.values() for k in r[m].values() for h in k]))
        for m in methods
    }


def format_table(result: dict) -> str:
    lines = [
        "| source | direction | queries | " + " | ".join(METHODS) + " |",
        "|---|---|---|" + "---|" * len(METHODS),
    ]
    for source, hits in result.items():
        for kind in ("same", "reverse"):
            n = len(hits["AD"][kind])
            cells = [f"{100 * np.mean(hits[m][kind]):.1f}" if n else "-" for m in METHODS]
            lines.append(f"| {source} | {kind} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", default="small", help="shipped name or weights folder")
    parser.add_argument(
        "--sources",
        default="sim:proc1900:1900,sim:proc1901:1901,sim:10+revisit:1910",
        help="comma-separated source specs (held-out worlds; default: the small validation set)",
    )
    parser.add_argument("--stride", type=int, default=5)
    parser.add_argument("--k", type=int, default=25)
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument(
        "--describe-turns",
        type=int,
        default=RecognizerConfig.describe_turns,
        choices=(1, 2, 4),
        help="see RecognizerConfig",
    )
    parser.add_argument(
        "--fusion-weights", type=float, nargs="*", default=[], help="also rank by tau + w * sim"
    )
    args = parser.parse_args()
    config, params = load_pretrained(args.checkpoint)
    net = Network(config)
    scans = load_scan_set(parse_sources(args.sources), config.voxel, args.sensor, args.stride)
    print(
        f"weights: {args.checkpoint}; sources: {args.sources}; every {args.stride}th scan; "
        f"describe_turns {args.describe_turns}"
    )
    result = split_by_heading(
        net,
        params,
        scans,
        args.k,
        fusion=tuple(args.fusion_weights),
        describe_turns=args.describe_turns,
    )
    print(format_table(result))
    print("pooled Recall@1 (%): " + ", ".join(f"{m} {v:.1f}" for m, v in pooled(result).items()))


if __name__ == "__main__":
    main()
