"""Voxelizer latency: the jitted scatter vs the numpy reference, in one run.

    python bench/bench_voxelize.py [--points 120000] [--repeats 200]

Prints median / p90 latency after compile for the paper grid (256x256x32) and the ratio.
The paper reports 34.86 ms for this step; the bar for this project is <= 2 ms on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from c2f_jax.config import VoxelConfig
from c2f_jax.voxelize import pad_points, voxelize, voxelize_numpy


def kitti_like_cloud(n: int, seed: int = 0) -> np.ndarray:
    """``[n, 3]``: a ground ring plus walls, roughly the range/height spread of an HDL-64E scan."""
    rng = np.random.default_rng(seed)
    rng_dist = rng.gamma(2.0, 8.0, n).clip(2.0, 120.0)
    azim = rng.uniform(-np.pi, np.pi, n)
    z = np.where(rng.random(n) < 0.5, -1.73, rng.uniform(-1.7, 4.0, n))
    return np.stack([rng_dist * np.cos(azim), rng_dist * np.sin(azim), z], 1).astype(np.float32)


def timed(fn, repeats: int) -> np.ndarray:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return np.asarray(out) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=120_000)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--json", default=None, help="also write the figures here")
    args = parser.parse_args()

    config = VoxelConfig()
    cloud = kitti_like_cloud(args.points)
    padded = pad_points(cloud)
    points, mask = jnp.asarray(padded.points), jnp.asarray(padded.mask)

    compile_start = time.perf_counter()
    grid = voxelize(points, mask, config).block_until_ready()
    compile_ms = (time.perf_counter() - compile_start) * 1e3
    assert np.array_equal(np.asarray(grid), voxelize_numpy(cloud, config)), "jax != numpy reference"

    jax_ms = timed(lambda: voxelize(points, mask, config).block_until_ready(), args.repeats)
    numpy_ms = timed(lambda: voxelize_numpy(cloud, config), max(10, args.repeats // 10))
    figures = {
        "points": args.points,
        "bucket": len(padded.points),
        "grid": list(config.shape),
        "occupied_cells": int(grid.sum()),
        "compile_ms": round(compile_ms, 1),
        "jax_median_ms": round(float(np.median(jax_ms)), 3),
        "jax_p90_ms": round(float(np.percentile(jax_ms, 90)), 3),
        "numpy_median_ms": round(float(np.median(numpy_ms)), 3),
        "speedup_vs_numpy": round(float(np.median(numpy_ms) / np.median(jax_ms)), 1),
        "paper_ms": 34.86,
        "backend": jax.default_backend(),
    }
    print(f"voxelize {args.points} points -> {config.shape} ({figures['occupied_cells']} occupied)")
    print(
        f"  jax   median {figures['jax_median_ms']:.3f} ms  p90 {figures['jax_p90_ms']:.3f} ms  (compile {compile_ms:.0f} ms)"
    )
    print(f"  numpy median {figures['numpy_median_ms']:.3f} ms")
    print(
        f"  ratio numpy/jax = {figures['speedup_vs_numpy']}x; bar <= 2 ms: {'met' if figures['jax_median_ms'] <= 2 else 'MISSED'}"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)


if __name__ == "__main__":
    main()
