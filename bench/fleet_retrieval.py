"""Retrieval at fleet scale: exact chunked scan vs FAISS, on 10^4 .. 10^6 descriptors.

Data: random unit vectors of dim 256 (the ``small`` config's descriptor size) with, for each
query, ``--planted`` database rows planted at Euclidean distance ~0.3-0.85 from it (random pairs
of unit vectors sit at ~1.41), so the exact top-25 is well defined and recall is meaningful.
The last 50 ids are excluded as "too recent" in every search (as in the pipeline).

Prints, per size and backend: build time, index memory, single-query latency (1 thread) and
Recall@25 against the exact scan. Bar at 10^6: <= 10 ms per query with recall >= 0.95.

    nice -n 19 python bench/fleet_retrieval.py --sizes 10000 100000 1000000 --json out.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import time

import numpy as np
from tqdm import tqdm

from c2f_jax.retrieval_backends import (
    ExactBackend,
    FaissBackend,
    FaissConfig,
    exact_search,
    ivf_lists_for,
)

DIM = 256
K = 25
EXCLUDE_RECENT = 50


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def make_data(n: int, n_queries: int, planted: int, seed: int = 0):
    """``db [n, DIM]``, ``queries [Q, DIM]`` and the planted ids ``[Q, planted]``."""
    rng = np.random.default_rng(seed)
    db = np.empty((n, DIM), np.float32)
    for start in range(0, n, 100_000):
        block = rng.standard_normal((min(100_000, n - start), DIM), dtype=np.float32)
        db[start : start + block.shape[0]] = unit(block)
    queries = unit(rng.standard_normal((n_queries, DIM), dtype=np.float32))
    ids = rng.choice(n - EXCLUDE_RECENT, size=(n_queries, planted), replace=False)
    scale = rng.uniform(0.3, 1.2, size=(n_queries, planted, 1)).astype(np.float32)
    noise = rng.standard_normal((n_queries, planted, DIM), dtype=np.float32) / np.sqrt(DIM)
    db[ids] = unit(queries[:, None, :] + scale * noise)
    return db, queries, ids


def recall(approx: np.ndarray, exact: np.ndarray) -> float:
    """Mean fraction of the exact top-k ids that the approximate top-k contains."""
    return float(
        np.mean(
            [
                len(set(a[a >= 0]) & set(e[e >= 0])) / max(1, (e >= 0).sum())
                for a, e in zip(approx, exact)
            ]
        )
    )


def latency_ms(backend, queries: np.ndarray, valid: np.ndarray) -> float:
    """Median wall time of one single-query search, in ms (after one warm-up)."""
    backend.search(queries[0], K, valid)
    times = []
    for q in queries:
        t0 = time.perf_counter()
        backend.search(q, K, valid)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def index_bytes(backend) -> int:
    if isinstance(backend, ExactBackend):
        return backend.nbytes
    import faiss

    return int(faiss.serialize_index(backend.index).nbytes)


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def cpu_ticks() -> tuple[int, int]:
    """Machine-wide (busy, total) CPU ticks from /proc/stat."""
    with open("/proc/stat") as f:
        vals = [int(v) for v in f.readline().split()[1:]]
    return sum(vals) - vals[3] - vals[4], sum(vals)


def bench_size(n: int, args) -> list[dict]:
    import faiss

    db, queries, planted = make_data(n, args.queries, args.planted)
    valid = np.arange(n) < n - EXCLUDE_RECENT
    t0 = time.perf_counter()
    truth, _ = exact_search(queries, db, K, valid)
    t_truth = time.perf_counter() - t0
    planted_hit = float(np.mean([np.isin(p, t).mean() for p, t in zip(planted, truth)]))
    print(
        f"n={n}: exact batched ground truth {t_truth:.2f} s for {len(queries)} queries; planted in exact top-{K}: {planted_hit:.3f}"
    )

    nlist = min(args.max_nlist, ivf_lists_for(n))
    configs: list[tuple[str, object]] = [("exact", None)]
    configs += [
        (
            f"faiss-ivfpq refine={args.refine} nprobe={p}",
            FaissConfig(
                kind="ivfpq",
                nlist=nlist,
                nprobe=p,
                train_size=min(n, 40 * nlist),
                refine=args.refine,
            ),
        )
        for p in args.nprobe
    ]
    if n <= args.hnsw_max:
        configs.append(("faiss-hnsw", FaissConfig(kind="hnsw", ef_search=args.ef_search)))

    rows, built = [], {}
    for name, config in tqdm(configs, desc=f"n={n}"):
        key = None if config is None else dataclasses.replace(config, nprobe=0)
        faiss.omp_set_num_threads(args.build_threads)
        rss0, t0 = rss_mib(), time.perf_counter()
        if key in built:
            backend, t_build, mem = built[key]
            backend.config = config
        else:
            backend = ExactBackend(DIM) if config is None else FaissBackend(DIM, config)
            backend.add(db)
            t_build = time.perf_counter() - t0
            mem = rss_mib() - rss0
            built = {key: (backend, t_build, mem)}
        faiss.omp_set_num_threads(1)
        idx, _ = backend.search(queries, K, valid)
        assert valid[idx[idx >= 0]].all(), "an excluded id was returned"
        row = {
            "n": n,
            "backend": name,
            "build_s": round(t_build, 3),
            "index_mib": round(index_bytes(backend) / 2**20, 1),
            "rss_delta_mib": round(mem, 1),
            "latency_ms": round(
                latency_ms(
                    backend,
                    queries[
                        : args.exact_latency_queries if config is None else args.latency_queries
                    ],
                    valid,
                ),
                3,
            ),
            "recall_at_25": round(recall(idx, truth), 4),
        }
        if config is not None and config.kind == "ivfpq":
            row["nlist"] = nlist
        rows.append(row)
        print(json.dumps(row))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--latency-queries", type=int, default=100)
    parser.add_argument("--exact-latency-queries", type=int, default=10)
    parser.add_argument("--planted", type=int, default=K)
    parser.add_argument("--nprobe", type=int, nargs="+", default=[16, 32, 64])
    parser.add_argument("--ef-search", type=int, default=128)
    parser.add_argument(
        "--hnsw-max", type=int, default=10_000, help="skip HNSW above this size (slow build)"
    )
    parser.add_argument("--refine", choices=("flat", "sq8"), default="flat")
    parser.add_argument(
        "--max-nlist", type=int, default=1024, help="cap on IVF lists (k-means cost)"
    )
    parser.add_argument("--build-threads", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    t0, (busy0, total0) = time.time(), cpu_ticks()
    rows = [row for n in args.sizes for row in bench_size(n, args)]
    busy1, total1 = cpu_ticks()
    usage = resource.getrusage(resource.RUSAGE_SELF)
    own_ticks = (usage.ru_utime + usage.ru_stime) * os.sysconf("SC_CLK_TCK")
    print("\n| n | backend | build s | index MiB | latency ms/query | Recall@25 vs exact |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['n']:.0e} | {r['backend']} | {r['build_s']} | {r['index_mib']} | {r['latency_ms']} | {r['recall_at_25']} |"
        )
    meta = {
        "dim": DIM,
        "k": K,
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_avg_at_end": os.getloadavg(),
        "machine_cpu_busy_frac": round((busy1 - busy0) / max(1, total1 - total0), 3),
        "others_cpu_busy_frac": round(
            max(0.0, busy1 - busy0 - own_ticks) / max(1, total1 - total0), 3
        ),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "wall_s": round(time.time() - t0, 1),
    }
    print(json.dumps(meta))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
