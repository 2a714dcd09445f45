"""How much do simulated scans look like KITTI, and how hard is place recognition on them?

    python bench/sim_fidelity.py --trajectory 00 --seed 0 --out .cache/fidelity [--sc-stride 1]

Prints and writes ``fidelity.json`` + PNGs into ``--out``: points per scan, ground fraction,
BEV occupancy of the 256x256x32 grid, range histogram, revisit difficulty (occupancy IoU after
ground-truth alignment, near pairs on different visits vs. far pairs), Scan Context Recall@1
with the paper's protocol, render speed (scans/s after compile) and peak memory.
``--sc-stride S`` renders every S-th scan for Scan Context (the exclusion window becomes
ceil(50 / S) scans, the same 5 s); ``--sc-stride 0`` skips it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from c2f_jax.baselines.scan_context import ScanContextConfig, evaluate_descriptors, scan_context
from c2f_jax.config import VoxelConfig
from c2f_jax.sim import SimSequence
from c2f_jax.sim.world import BOX, DISTRICTS, ELLIPSOID
from c2f_jax.voxelize import voxelize_numpy

RANGE_BINS = (0, 10, 20, 30, 40, 60, 80, 120)


def _transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def scan_stats(seq: SimSequence, indices, voxel: VoxelConfig) -> dict:
    """Points, ground share, BEV occupancy and range histogram over scans ``indices``."""
    counts, ground, occ3, occ2, ranges = [], [], [], [], []
    for i in tqdm(indices, desc="scan stats"):
        scan = seq.render(int(i))
        counts.append(len(scan.points))
        ground.append(float(np.mean(scan.kind == 1)))
        grid = voxelize_numpy(scan.points, voxel)
        occ3.append(float(grid.mean()))
        occ2.append(float(grid.any(-1).mean()))
        ranges.append(np.linalg.norm(scan.points, axis=1))
    hist, _ = np.histogram(np.concatenate(ranges), bins=RANGE_BINS)
    return {
        "scans": len(indices),
        "points_per_scan_mean": float(np.mean(counts)),
        "points_per_scan_min": int(np.min(counts)),
        "points_per_scan_max": int(np.max(counts)),
        "ground_fraction": float(np.mean(ground)),
        "voxel_occupancy": float(np.mean(occ3)),
        "bev_cell_occupancy": float(np.mean(occ2)),
        "range_histogram": {
            f"{lo}-{hi} m": float(h / hist.sum())
            for lo, hi, h in zip(RANGE_BINS[:-1], RANGE_BINS[1:], hist)
        },
    }


def pick_pairs(seq: SimSequence, near: bool, count: int, rng: np.random.Generator):
    """Scan pairs 0-10 m apart and > 30 s apart in time (``near``), or > 50 m apart."""
    pos, t = seq.positions_2d, seq.timestamps
    pairs = []
    for _ in range(200000):
        i, j = rng.integers(len(seq), size=2)
        d = np.linalg.norm(pos[i] - pos[j])
        if (near and d < 10 and abs(t[i] - t[j]) > 30) or (not near and d > 50):
            pairs.append((int(i), int(j)))
            if len(pairs) == count:
                break
    return pairs


def aligned_iou(seq: SimSequence, i: int, j: int, voxel: VoxelConfig) -> tuple[float, float]:
    """Voxel and BEV-cell IoU of scan ``j`` brought into scan ``i``'s frame by the GT poses."""
    a, b = seq.render(i).points, seq.render(j).points
    rel = np.linalg.inv(seq.poses[i]) @ seq.poses[j]
    ga, gb = (
        voxelize_numpy(a, voxel).astype(bool),
        voxelize_numpy(_transform(b, rel), voxel).astype(bool),
    )
    iou3 = (ga & gb).sum() / max((ga | gb).sum(), 1)
    ba, bb = ga.any(-1), gb.any(-1)
    return float(iou3), float((ba & bb).sum() / max((ba | bb).sum(), 1))


def speed(seq: SimSequence, start: int, count: int) -> dict:
    """Render ``count`` scans after a warm-up: scans/s (wall) and CPU ms per scan (load-free)."""
    for i in range(start, start + 10):  # compile the buckets this stretch needs
        seq.render(i % len(seq))
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(start, start + count):
        seq.render(i % len(seq))
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"scans_per_s": count / wall, "cpu_ms_per_scan": 1000 * cpu / count, "scans": count}


def plot_world(seq: SimSequence, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle, Polygon

    w = seq.world
    colors = {2: "0.45", 3: "tab:blue", 4: "tab:red"}
    patches, facecolors = [], []
    for p in w.prims:
        if p[0] == BOX:
            u = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * p[4:6]
            xy = np.c_[
                p[1] + p[7] * u[:, 0] - p[8] * u[:, 1], p[2] + p[8] * u[:, 0] + p[7] * u[:, 1]
            ]
            patches.append(Polygon(xy))
            facecolors.append(colors[int(p[10])])
        elif p[0] == ELLIPSOID:
            patches.append(Circle((p[1], p[2]), p[4]))
            facecolors.append("tab:green")
    fig, axes = plt.subplots(1, 2, figsize=(20, 10))
    for ax, zoom in zip(axes, (False, True)):
        ax.add_collection(
            PatchCollection(patches, facecolors=facecolors, edgecolors="none", alpha=0.8)
        )
        ax.plot(w.path[:, 0], w.path[:, 1], "k-", lw=0.6)
        ax.set_aspect("equal")
        lo, hi = w.path.min(0) - 40, w.path.max(0) + 40
        if zoom:
            c = w.path[len(w.path) // 3]
            lo, hi = c - 120, c + 120
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_xlabel("camera x [m]")
        ax.set_ylabel("camera z [m]")
    share = np.bincount(w.district(w.path), minlength=3) / len(w.path)
    axes[0].set_title(
        f"{seq.name}: world and trajectory ("
        + ", ".join(f"{n} {s:.0%}" for n, s in zip(DISTRICTS, share))
        + ")"
    )
    axes[1].set_title(
        "detail: buildings/walls grey, parked cars blue, pedestrians red, trees green"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def plot_scans(seq: SimSequence, indices, voxel: VoxelConfig, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(indices), figsize=(5 * len(indices), 10))
    for col, i in enumerate(indices):
        scan = seq.render(int(i))
        pts = scan.points
        ax = axes[0, col]
        order = np.argsort(pts[:, 2])
        ax.scatter(
            pts[order, 0], pts[order, 1], s=0.05, c=pts[order, 2], cmap="viridis", vmin=-2, vmax=4
        )
        ax.set_xlim(-50, 50)
        ax.set_ylim(-50, 50)
        ax.set_aspect("equal")
        ax.set_title(f"scan {i}: {len(pts)} points (colour: height)")
        grid = voxelize_numpy(pts, voxel)
        axes[1, col].imshow(grid.sum(-1).T, origin="lower", cmap="magma", extent=(-50, 50, -50, 50))
        axes[1, col].set_title("BEV 256x256x32: occupied layers per cell")
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def scan_context_recall(seq_args: dict, stride: int, out: Path) -> dict:
    seq = SimSequence(stride=stride, **seq_args)
    cache = out / f"scan_context_{seq.name}_stride{stride}.npy"
    if cache.is_file():
        descs = np.load(cache)
    else:
        descs = np.stack(
            [scan_context(seq.render(i).points) for i in tqdm(range(len(seq)), desc="scan context")]
        )
        np.save(cache, descs)
    config = ScanContextConfig(exclude=int(np.ceil(50 / stride)))
    result = evaluate_descriptors(descs, seq.positions_2d, config)
    result["stride"] = stride
    result["exclude_scans"] = config.exclude
    chance = np.mean(
        [
            np.mean(
                np.linalg.norm(
                    seq.positions_2d[: max(i - config.exclude, 1)] - seq.positions_2d[i], axis=1
                )
                < 10
            )
            for i in range(config.exclude + 1, len(seq), 7)
        ]
    )
    result["chance_recall_at_1"] = float(chance)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trajectory", default="00")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument("--out", default=".cache/fidelity")
    parser.add_argument(
        "--stats-every", type=int, default=100, help="scan stats on every N-th scan"
    )
    parser.add_argument("--pairs", type=int, default=25)
    parser.add_argument("--speed-scans", type=int, default=60)
    parser.add_argument("--sc-stride", type=int, default=1)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seq_args = dict(trajectory=args.trajectory, seed=args.seed, sensor=args.sensor)
    seq = SimSequence(**seq_args)
    voxel = VoxelConfig()
    report = {"sequence": seq.name, "scans": len(seq), "load_average_start": os.getloadavg()}

    report["speed"] = speed(seq, len(seq) // 5, args.speed_scans)
    report["load_average_after_speed"] = os.getloadavg()
    report["stats"] = scan_stats(seq, range(0, len(seq), args.stats_every), voxel)
    rng = np.random.default_rng(0)
    near = [
        aligned_iou(seq, i, j, voxel)
        for i, j in tqdm(pick_pairs(seq, True, args.pairs, rng), desc="near pairs")
    ]
    far = [
        aligned_iou(seq, i, j, voxel)
        for i, j in tqdm(pick_pairs(seq, False, args.pairs, rng), desc="far pairs")
    ]
    report["revisit_iou"] = {
        "near_pairs": len(near),
        "near_voxel_iou": float(np.mean([a for a, _ in near])) if near else None,
        "near_bev_iou": float(np.mean([b for _, b in near])) if near else None,
        "far_pairs": len(far),
        "far_voxel_iou": float(np.mean([a for a, _ in far])),
        "far_bev_iou": float(np.mean([b for _, b in far])),
    }
    plot_world(seq, out / "world.png")
    plot_scans(seq, np.linspace(0, len(seq) - 1, 4).astype(int), voxel, out / "scans_bev.png")
    if args.sc_stride > 0:
        report["scan_context"] = scan_context_recall(seq_args, args.sc_stride, out)
    report["peak_memory_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    report["load_average_end"] = os.getloadavg()
    (out / "fidelity.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
