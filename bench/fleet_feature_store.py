"""Feature store figures: bytes per scan on disk vs in memory, append and read times.

Features are real encoder outputs: simulator scans (``c2f_jax.sim``, trajectory 00) voxelized
and encoded by ``Network(config)``; randomly initialised weights unless ``--pretrained`` names
a shipped checkpoint (compressibility of trained features may differ; say which in reports).
The rendered scans are cycled to reach ``--appends`` stored scans.

    nice -n 19 python bench/fleet_feature_store.py --config small --scans 16 --appends 200
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time

import jax
import numpy as np
from tqdm import tqdm

from c2f_jax.config import get_config
from c2f_jax.feature_store import FeatureStore, bytes_per_scan_in_memory
from c2f_jax.model import Network
from c2f_jax.voxelize import voxelize_scan


def encoded_features(config_name: str, n_scans: int, pretrained: str | None) -> np.ndarray:
    """``[n_scans, h, w, C]`` float32 encoder outputs of simulator scans (stride 10)."""
    from c2f_jax.sim.source import SimSequence

    if pretrained:
        from c2f_jax import load_pretrained

        config, params = load_pretrained(pretrained)
    else:
        config = get_config(config_name)
        params = Network(config).init(jax.random.key(0))
    net = Network(config)
    seq = SimSequence("00", stride=10, limit=n_scans)
    feats = []
    for i in tqdm(range(len(seq)), desc="render+encode"):
        bev = voxelize_scan(seq[i].points, config.voxel)
        feats.append(np.asarray(net.encode(params, np.asarray(bev)[None]))[0])
    return np.stack(feats)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", default="small")
    parser.add_argument("--pretrained", default=None)
    parser.add_argument("--scans", type=int, default=16)
    parser.add_argument("--appends", type=int, default=200)
    parser.add_argument("--k", type=int, default=25)
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float16", "bfloat16"])
    parser.add_argument("--durable", nargs="+", default=["yes", "no"], choices=["yes", "no"])
    parser.add_argument("--dir", default=None, help="parent folder of the temporary stores")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    feats = encoded_features(args.config, args.scans, args.pretrained)
    shape = feats.shape[1:]
    occupied = float(np.mean(np.any(feats != 0, axis=-1)))
    mem = bytes_per_scan_in_memory(shape)
    print(f"feature [h, w, C] = {shape}, occupied cells {occupied:.1%}; in memory {mem}")
    rows = []
    rng = np.random.default_rng(0)
    for dtype in args.dtypes:
        for durable in (d == "yes" for d in args.durable):
            with (
                tempfile.TemporaryDirectory(dir=args.dir) as tmp,
                FeatureStore.create(f"{tmp}/s", shape, dtype=dtype, durable=durable) as store,
            ):
                t0 = time.perf_counter()
                for i in tqdm(
                    range(args.appends), desc=f"append {dtype}", disable=args.appends < 1000
                ):
                    store.append(feats[i % len(feats)])
                t_append = (time.perf_counter() - t0) / args.appends
                per_scan = store.nbytes_on_disk() / args.appends
                reader = FeatureStore.open(f"{tmp}/s")
                ids = rng.choice(args.appends, size=(20, args.k))
                reader.read(ids[0])
                t0 = time.perf_counter()
                for batch in ids:
                    reader.read(batch)
                t_read = (time.perf_counter() - t0) / len(ids)
            row = {
                "dtype": dtype,
                "durable": durable,
                "disk_bytes_per_scan": round(per_scan),
                "vs_float32_memory": round(mem["float32"] / per_scan, 2),
                "append_ms_per_scan": round(1e3 * t_append, 2),
                f"read_{args.k}_ms": round(1e3 * t_read, 2),
                "100k_scans_gib": round(per_scan * 1e5 / 2**30, 2),
                "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
            }
            rows.append(row)
            print(json.dumps(row))
    print(
        f"\nin memory: float32 {mem['float32']} B/scan ({mem['float32'] * 1e5 / 2**30:.1f} GiB per 100k), bfloat16 {mem['bfloat16']} B/scan ({mem['bfloat16'] * 1e5 / 2**30:.1f} GiB per 100k)"
    )
    print(
        f"| dtype on disk | durable | bytes/scan | x smaller than f32 in memory | append ms | read {args.k} ms | 100k scans GiB |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['dtype']} | {r['durable']} | {r['disk_bytes_per_scan']} | {r['vs_float32_memory']} | {r['append_ms_per_scan']} | {r[f'read_{args.k}_ms']} | {r['100k_scans_gib']} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"feature_shape": shape, "occupied": occupied, "in_memory": mem, "rows": rows},
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
