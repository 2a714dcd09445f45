"""Structure images of turned views: straight from the points vs through whole BEVs, one run.

    python bench/structure_views.py [--scan velodyne/000300.bin] [--config small] [--repeats 20]

The tie-break turns the query by the 16 ``ALIGN_YAWS`` and the pose search by 26 angles (13
``POSE_YAWS`` about two headings); each view needs only its structure image
(:func:`c2f_jax.alignment.structure_image`). Prints, for both sets, the median latency after
compile of voxelizing the turned BEVs and pooling them (the route before the thirty-seventh
session) and of :func:`c2f_jax.alignment.scan_structure_images` (only the points high enough,
scattered straight into the image), their ratio, and checks that the images are the same.
Without ``--scan`` a synthetic HDL-64E-like cloud of ``--points`` points is used.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from bench_voxelize import kitti_like_cloud

from c2f_jax import alignment
from c2f_jax.config import get_config
from c2f_jax.recognizer_config import ALIGN_YAWS, POSE_YAWS
from c2f_jax.voxelize import voxelize_scan_shifted


def median_ms(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scan", default=None, help="a KITTI .bin scan (default: synthetic)")
    parser.add_argument("--points", type=int, default=120_000)
    parser.add_argument("--config", default="small")
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()

    if args.scan:
        points = np.fromfile(args.scan, np.float32).reshape(-1, 4)[:, :3]
    else:
        points = kitti_like_cloud(args.points)
    voxel = get_config(args.config).voxel
    pose = np.concatenate([np.asarray(POSE_YAWS), np.asarray(POSE_YAWS) + 20.0])
    print(f"{len(points)} points, {args.config} grid {voxel.shape}, medians of {args.repeats}")
    for name, yaws in (("tie-break views", ALIGN_YAWS), ("pose views", pose)):
        moves = np.zeros((len(yaws), 3), np.float32)
        moves[:, 2] = np.radians(np.asarray(yaws, np.float64))

        def through_bevs(moves=moves):
            return alignment.structure_image(voxelize_scan_shifted(points, moves, voxel), voxel)

        def straight(moves=moves):
            return alignment.scan_structure_images(points, moves, voxel)

        same = np.array_equal(np.asarray(through_bevs()), np.asarray(straight()))
        before, after = median_ms(through_bevs, args.repeats), median_ms(straight, args.repeats)
        print(
            f"  {name} ({len(yaws)}): through BEVs {before:.1f} ms, straight {after:.1f} ms, "
            f"ratio {before / after:.1f}x, images equal: {same}"
        )


if __name__ == "__main__":
    main()
