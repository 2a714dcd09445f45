"""Per-module latency, FLOPs, parameters and database bytes of the coarse-to-fine pipeline.

    python bench/bench_modules.py --configs paper small --json results/bench_modules.json

Medians after compile, batch 1, on whatever this machine is (the load average is printed: on
a shared machine rerun when it is idle). Scans are synthetic (a 64-beam sensor in a random
walled street), so the occupancy of the BEV resembles a real one; the parameters are random
unless ``--params`` names a checkpoint directory readable by ``c2f_jax.load_pretrained``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax import compact
from c2f_jax.config import get_config
from c2f_jax.model import Network
from c2f_jax.pipeline import RecognizerConfig
from c2f_jax.retrieval import select_candidates
from c2f_jax.voxelize import pad_points, voxelize

DB_SIZE = 4541  # KITTI 00
DEFAULTS = RecognizerConfig()  # the pipeline's verify_turns / describe_turns
VIEWS = max(DEFAULTS.verify_turns, DEFAULTS.describe_turns)


def synthetic_scan(rng: np.random.Generator, beams: int = 64, azimuths: int = 1800) -> np.ndarray:
    """``[beams*azimuths, 3]`` points: ground at -1.73 m and walls at a random smooth distance."""
    elev = np.deg2rad(np.linspace(-24.9, 2.0, beams))[:, None]
    az = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)[None]
    harmonics = rng.normal(size=(2, 6)) / np.arange(1, 7)
    wall = 25 + 12 * np.sum(
        harmonics[0] * np.cos(np.arange(1, 7) * az.T)
        + harmonics[1] * np.sin(np.arange(1, 7) * az.T),
        1,
    )
    wall = np.clip(wall, 4.0, 80.0)[None] * (1 + 0.3 * (rng.random(azimuths) < 0.2))[None]
    ground = np.where(elev < 0, 1.73 / np.tan(-np.minimum(elev, -1e-3)), np.inf)
    rng_m = np.minimum(ground, wall / np.cos(elev)) + rng.normal(0, 0.02, (beams, azimuths))
    pts = np.stack(
        [
            rng_m * np.cos(elev) * np.cos(az),
            rng_m * np.cos(elev) * np.sin(az),
            rng_m * np.sin(elev),
        ],
        -1,
    )
    pts = pts.reshape(-1, 3)
    return pts[np.isfinite(pts).all(1) & (np.linalg.norm(pts, axis=1) < 120)].astype(np.float32)


def timed(fn, *args, repeats: int) -> tuple[float, float]:
    """Median ``(wall, process CPU)`` time in ms of ``fn(*args)`` after one warm-up call.

    CPU time sums all threads of this process; on a crowded machine it is the steadier figure.
    """
    jax.block_until_ready(fn(*args))
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def gflops(fn, *args) -> float | None:
    cost = fn.lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    return None if not cost or "flops" not in cost else cost["flops"] / 1e9


def bench_config(name: str, repeats: int, params_dir: str | None) -> dict:
    cfg = get_config(name)
    if params_dir:
        try:
            from c2f_jax import load_pretrained
        except ImportError:  # before the package re-exports it
            from c2f_jax.training.checkpointing import load_pretrained

        cfg, params = load_pretrained(params_dir)
        net = Network(cfg)
    else:
        net = Network(cfg)
        params = net.init(jax.random.key(0))
    dense = Network(cfg.replace(encoder=dataclasses.replace(cfg.encoder, submanifold=False)))
    rng = np.random.default_rng(0)
    k = cfg.top_k
    scans = [synthetic_scan(rng) for _ in range(k + 1)]
    padded = [pad_points(s, bucket=1 << 17) for s in scans]
    bevs = np.stack([np.asarray(voxelize(p.points, p.mask, cfg.voxel)) for p in padded])
    feats = jnp.concatenate([net.encode(params, bevs[i : i + 1]) for i in range(k + 1)])
    query, cands = feats[0], feats[1:]
    entries = net.prepare_candidate(params, cands)
    db = jax.random.normal(jax.random.key(1), (DB_SIZE, cfg.descriptor.output_dim))
    db = db / jnp.linalg.norm(db, axis=1, keepdims=True)
    views = net.encode_turns(params, bevs[:1])  # the descriptor's turned views (1 unless turns > 1)
    desc = net.describe(params, views)[0]
    turned = net.encode_turns(params, bevs[:1], VIEWS)  # the pipeline's views of the query
    verified = turned[0, :: VIEWS // DEFAULTS.verify_turns]
    describe_turns = DEFAULTS.describe_turns if cfg.descriptor.turns == 1 else 1
    singles = [jax.tree.map(lambda x, i=i: x[i : i + 1], entries) for i in range(k)]

    def loop(q):
        return [net.verify(params, q, s)[0] for s in singles]

    select = jax.jit(lambda q, d: select_candidates(q, d, k))
    p0 = padded[0]
    both = {
        "voxelize": timed(voxelize, p0.points, p0.mask, cfg.voxel, repeats=repeats),
        "encode": timed(net.encode_turns, params, bevs[:1], repeats=repeats),
        "encode_dense": timed(dense.encode, params, bevs[:1], repeats=repeats),
        "describe": timed(net.describe, params, views, repeats=repeats),
        "select": timed(select, desc, db, repeats=repeats),
        "verify_vmap": timed(net.verify, params, query, entries, repeats=repeats),
        "verify_raw_vmap": timed(net.verify, params, query, cands, repeats=repeats),
        "verify_loop": timed(loop, query, repeats=max(1, repeats // 2)),
        "insert": timed(net.prepare_candidate, params, query, repeats=repeats),
        "encode_turned": timed(net.encode_turns, params, bevs[:1], VIEWS, repeats=repeats),
        "describe_turned": timed(
            net.describe_turned, params, turned, describe_turns, repeats=repeats
        ),
        "verify_turned_vmap": timed(net.verify_turned, params, verified, entries, repeats=repeats),
    }
    ms = {key: wall for key, (wall, _) in both.items()}
    cpu_ms = {key: cpu for key, (_, cpu) in both.items()}
    for d in (ms, cpu_ms):
        d["query_total"] = (
            d["voxelize"] + d["encode"] + d["describe"] + d["select"] + d["verify_vmap"]
        )
        d["per_scan_with_insert"] = d["query_total"] + d["insert"]
        d["query_total_turned"] = (  # the pipeline defaults
            d["voxelize"] + d["encode_turned"] + d["describe_turned"] + d["select"]
        ) + d["verify_turned_vmap"]
    flops = {
        "encode": gflops(net.encode_turns, params, bevs[:1]),
        "describe": gflops(net.describe, params, views),
        "verify_vmap": gflops(net.verify, params, query, entries),
        "verify_raw_vmap": gflops(net.verify, params, query, cands),
        "insert": gflops(net.prepare_candidate, params, query),
    }
    return {
        "config": name,
        "ms": ms,
        "cpu_ms": cpu_ms,
        "loop_over_vmap": ms["verify_loop"] / ms["verify_vmap"],
        "cpu_loop_over_vmap": cpu_ms["verify_loop"] / cpu_ms["verify_vmap"],
        "gflops": flops,
        "params": net.param_counts(params),
        "occupied_fraction": float(jnp.mean(net.feature_mask(feats))),
        "storage": storage(net, params, query, cands, entries),
    }


def storage(net: Network, params, query, cands, entries) -> dict:
    """Bytes per database scan and max |tau - tau_float32| over the K candidates per format.

    ``tau_std`` (the spread of the float32 taus over the candidates) puts the errors in scale.
    """
    ref = np.asarray(net.verify(params, query, entries)[0])
    one = jax.tree.map(lambda x: x[0], entries)
    out = {
        "feature_float32": {
            "bytes": int(cands[0].size * 4),
            "dtau": 0.0,
            "tau_std": float(ref.std()),
        },
        "feature_bfloat16": {
            "bytes": int(cands[0].size * 2),
            "dtau": float(
                np.max(
                    np.abs(
                        np.asarray(net.verify(params, query, cands.astype(jnp.bfloat16))[0]) - ref
                    )
                )
            ),
        },
    }
    for fmt in compact.FORMATS:
        small = compact.compress(entries, fmt)
        dtau = float(np.max(np.abs(np.asarray(net.verify(params, query, small)[0]) - ref)))
        packed = compact.pack_occupied(compact.compress(one, fmt))
        out[f"entry_{fmt}"] = {"bytes": compact.nbytes(compact.compress(one, fmt)), "dtau": dtau}
        out[f"entry_{fmt}_occupied"] = {
            "bytes": int(sum(v.nbytes for v in packed.values())),
            "dtau": dtau,
        }
    return out


def markdown(results: list[dict]) -> str:
    rows = [
        ("voxelize", "voxelize"),
        ("encode (BEV feature)", "encode"),
        ("encode without submanifold masking", "encode_dense"),
        ("describe", "describe"),
        (f"select top-K of {DB_SIZE}", "select"),
        ("verify K (vmap, prepared entries)", "verify_vmap"),
        ("verify K (vmap, raw features)", "verify_raw_vmap"),
        ("verify K (Python loop of K calls)", "verify_loop"),
        ("**whole query**", "query_total"),
        (f"encode, {VIEWS} views of the query (quarter_turns)", "encode_turned"),
        (f"describe, summed over describe_turns={DEFAULTS.describe_turns}", "describe_turned"),
        (f"verify K, verify_turns={DEFAULTS.verify_turns} query views", "verify_turned_vmap"),
        (
            f"**whole query, pipeline defaults (verify_turns={DEFAULTS.verify_turns}, "
            f"describe_turns={DEFAULTS.describe_turns})**",
            "query_total_turned",
        ),
        ("insert (prepare entry, once per scan)", "insert"),
        ("per scan incl. insert", "per_scan_with_insert"),
    ]
    names = [r["config"] for r in results]
    head = " | ".join(f"{n} wall | {n} CPU" for n in names)
    lines = [f"| module (ms) | {head} |", "|---|" + "---|" * 2 * len(names)]
    for label, key in rows:
        cells = " | ".join(f"{r['ms'][key]:.1f} | {r['cpu_ms'][key]:.1f}" for r in results)
        lines.append(f"| {label} | {cells} |")
    ratio = " | ".join(
        f"{r['loop_over_vmap']:.2f}x | {r['cpu_loop_over_vmap']:.2f}x" for r in results
    )
    lines.append(f"| loop / vmap | {ratio} |")
    lines += ["", "| GFLOP (XLA) | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in results[0]["gflops"]:
        vals = [r["gflops"][key] for r in results]
        lines.append(
            f"| {key} | " + " | ".join("-" if v is None else f"{v:.2f}" for v in vals) + " |"
        )
    lines += ["", "| parameters | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in results[0]["params"]:
        lines.append(f"| {key} | " + " | ".join(f"{r['params'][key]:,}" for r in results) + " |")
    lines.append(
        "| occupied cells | " + " | ".join(f"{r['occupied_fraction']:.0%}" for r in results) + " |"
    )
    lines += [
        "",
        "| bytes per database scan (max abs d tau) | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for key in results[0]["storage"]:
        cells = [
            f"{r['storage'][key]['bytes'] / 1024:.0f} KiB ({r['storage'][key]['dtau']:.1e})"
            for r in results
        ]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    spread = " | ".join(f"{r['storage']['feature_float32']['tau_std']:.1e}" for r in results)
    lines.append(f"| (std of tau over the K candidates) | {spread} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=["paper", "small"])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--params", default=None, help="checkpoint name/dir for load_pretrained")
    parser.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = parser.parse_args()
    load0 = os.getloadavg()
    results = [bench_config(n, args.repeats, args.params) for n in args.configs]
    load1 = os.getloadavg()
    print(
        f"device: {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs, load average {load0[0]:.1f} -> {load1[0]:.1f}"
    )
    print(markdown(results))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(
                {
                    "device": jax.devices()[0].device_kind,
                    "load": [load0, load1],
                    "results": results,
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
