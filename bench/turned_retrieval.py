"""Descriptor retrieval with the query's turned views, on the evaluation split (no verification).

Every scan is described as it is and turned by each quarter turn (``[N, 4, D]``, cached in
``<out>/<sequence>.npz``). Then, per revisit query, three ways to pick the ``k`` candidates:

- ``plain``: the query's view 0 against the database's view 0 (the paper, the default);
- ``min+p``: a database scan's distance is the smallest over the query's four views, plus ``p``
  for a turned one (``p = inf`` is ``plain``): crossings and reverse revisits are seen by a turned
  view of the query, at no extra encoder cost since ``verify_turns = 4`` encodes them anyway;
- ``sum``: the normalized sum of the four views' descriptors on both sides (``describe_turns``).

Prints Recall@1 and top-``k`` (the ceiling of CF) per kind of revisit
(``bench/revisit_kinds.py``'s kinds) and per sequence, in %.

    python bench/turned_retrieval.py --penalties 0 0.05 0.1 0.2
    python bench/turned_retrieval.py --validation      # the validation set, to choose the penalty
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from revisit_kinds import kind_labels

from c2f_jax import metrics
from c2f_jax.descriptor import l2_normalize
from c2f_jax.evaluation import EvalConfig, load_model, load_sequence
from c2f_jax.model import Network
from c2f_jax.paths import cache_dir
from c2f_jax.retrieval import turned_distance
from c2f_jax.training.cache import load_scan_set, parse_sources
from c2f_jax.training.checkpointing import load_pretrained
from c2f_jax.training.evaluate import window_scans
from c2f_jax.voxelize import voxelize_scan

SEQUENCES = ("00", "02", "05", "06", "07")
_turned_distance = jax.jit(turned_distance)  # compiled once per view count and database size
VALIDATION = "sim:proc1900:1900,sim:proc1901:1901,sim:10+revisit:1910"


def view_descriptors(net, params, bev_of, n: int, name: str, batch: int = 8) -> np.ndarray:
    """``[n, 4, D]``: the descriptor of each scan as it is and turned by each quarter turn
    (``bev_of(i)`` the BEV grid of scan ``i``)."""

    @jax.jit
    def describe(bev):
        views = net.apply_encode_turns(params, bev, turns=4)
        flat = views.reshape(-1, 1, *views.shape[2:])
        return net.apply_describe(params, flat).reshape(bev.shape[0], 4, -1)

    out = []
    for start in range(0, n, batch):
        rows = range(start, min(n, start + batch))
        bevs = [np.asarray(bev_of(i)) for i in rows]
        bevs += [bevs[-1]] * (batch - len(bevs))
        out.append(np.asarray(describe(jnp.stack(bevs)))[: len(rows)])
        if start % (batch * 50) == 0:
            print(f"  {name}: {start}/{n}", flush=True)
    return np.concatenate(out).astype(np.float32)


def _scan_bev(scans, voxel, i: int):
    return voxelize_scan(scans[i].points, voxel)


def evaluation_groups(checkpoint: str, sequences, out: Path):
    """``(name, desc [N, 4, D], positions [N, 2], exclude)`` of each evaluation sequence."""
    for seq in sequences:
        path = out / f"{seq}-{Path(checkpoint).name}.npz"
        if not path.exists():
            config = EvalConfig(dataset="sim", sequence=seq, checkpoint=checkpoint).resolved()
            scans = load_sequence(config)
            net, params = load_model(config)
            bev_of = functools.partial(_scan_bev, scans, net.config.voxel)
            desc = view_descriptors(net, params, bev_of, len(scans), seq)
            np.savez(path, desc=desc, positions=np.asarray(scans.positions_2d))
        data = np.load(path)
        yield seq, data["desc"], data["positions"], metrics.EXCLUDE


def validation_groups(checkpoint: str, sources: str, stride: int, out: Path):
    """The same per source of the validation set (every ``stride``-th scan, as heading_split)."""
    config, params = load_pretrained(checkpoint)
    net = Network(config)
    scans = load_scan_set(parse_sources(sources), config.voxel, "hdl64", stride)
    path = out / f"validation-{stride}-{Path(checkpoint).name}.npy"
    if not path.exists():
        np.save(
            path,
            view_descriptors(net, params, lambda i: scans.bev(np.array([i]))[0], len(scans), "val"),
        )
    desc = np.load(path)
    for s in np.unique(scans.seq):
        idx = np.flatnonzero(scans.seq == s)
        exclude = window_scans(scans.frames[idx], metrics.EXCLUDE)
        yield scans.names[s], desc[idx], scans.positions[idx], exclude


def candidates(
    desc: np.ndarray, queries: np.ndarray, exclude: int, k: int, method: str, penalty: float
) -> np.ndarray:
    """``[Q, k]`` database indices per query (older than ``exclude`` scans)."""
    if method == "sum":
        summed = np.asarray(l2_normalize(jnp.asarray(desc.sum(axis=1))))
        q_views, db = summed[:, None], summed
    else:
        q_views = desc if method == "min" else desc[:, :1]
        db = desc[:, 0]
    out = np.full((len(queries), k), -1)
    for row, q in enumerate(queries):
        dist = np.asarray(_turned_distance(q_views[q], db, penalty))[: q - exclude]
        top = np.argsort(dist, kind="stable")[:k]
        out[row, : len(top)] = top
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--checkpoint", default="small")
    parser.add_argument("--sequences", nargs="+", default=list(SEQUENCES))
    parser.add_argument(
        "--validation", action="store_true", help="the validation set instead (heading_split's)"
    )
    parser.add_argument("--sources", default=VALIDATION, help="with --validation")
    parser.add_argument("--stride", type=int, default=5, help="with --validation")
    parser.add_argument("--penalties", nargs="+", type=float, default=[0.0, 0.05, 0.1, 0.2])
    parser.add_argument("--k", type=int, default=25)
    parser.add_argument("--far", type=float, default=6.0)
    parser.add_argument("--out", default=None, help="default: <cache>/turned_retrieval")
    args = parser.parse_args(argv)
    out = Path(args.out) if args.out else cache_dir() / "turned_retrieval"
    out.mkdir(parents=True, exist_ok=True)
    methods = [("plain", "plain", 0.0), ("sum", "sum", 0.0)]
    methods += [(f"min+{p:g}", "min", p) for p in args.penalties]
    if args.validation:
        groups = validation_groups(args.checkpoint, args.sources, args.stride, out)
    else:
        groups = evaluation_groups(args.checkpoint, args.sequences, out)
    pooled: dict[str, dict[str, list]] = {}
    per_group: dict[str, dict[str, tuple[float, float]]] = {}
    for group, desc, pos, exclude in groups:
        queries = np.flatnonzero(metrics.revisits(pos, exclude, metrics.RADIUS))
        distance, turn = metrics.revisit_geometry(pos, exclude, metrics.RADIUS)
        labels = kind_labels(distance, turn, args.far)[queries]
        per_group[group] = {}
        for name, method, penalty in methods:
            cand = candidates(desc, queries, exclude, args.k, method, penalty)
            right = metrics.match_correct(pos, queries, cand, metrics.RADIUS)
            r1, rk = right[:, 0], right.any(axis=1)
            per_group[group][name] = (100 * r1.mean(), 100 * rk.mean())
            for label in np.unique(labels):
                hits = pooled.setdefault(name, {}).setdefault(str(label), [[], []])
                hits[0] += list(r1[labels == label])
                hits[1] += list(rk[labels == label])
    kinds = sorted(next(iter(pooled.values())))
    counts = {kind: len(next(iter(pooled.values()))[kind][0]) for kind in kinds}
    print(f"R@1 / top-{args.k} per kind, pooled (queries: {counts}):")
    print("| method | " + " | ".join(kinds) + " | all |")
    for name, hits in pooled.items():
        cells = [f"{100 * np.mean(hits[k][0]):.1f}/{100 * np.mean(hits[k][1]):.1f}" for k in kinds]
        r1 = np.mean([h for k in kinds for h in hits[k][0]])
        rk = np.mean([h for k in kinds for h in hits[k][1]])
        print(f"| {name} | " + " | ".join(cells) + f" | {100 * r1:.1f}/{100 * rk:.1f} |")
    names = list(per_group)
    print(f"R@1 / top-{args.k} per sequence:")
    print("| method | " + " | ".join(names) + " | mean |")
    for name in pooled:
        vals = [per_group[g][name] for g in names]
        cells = [f"{a:.1f}/{b:.1f}" for a, b in vals]
        mean = np.mean(vals, axis=0)
        print(f"| {name} | " + " | ".join(cells) + f" | {mean[0]:.1f}/{mean[1]:.1f} |")


if __name__ == "__main__":
    main()
