"""``python -m c2f_jax.sim --trajectory 00 --out DIR --seed 0 --sensor hdl64``: render to disk."""

from __future__ import annotations

import argparse
import time

from c2f_jax.sim.lidar import PRESETS
from c2f_jax.sim.trajectories import available_trajectories


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m c2f_jax.sim",
        description="Render a simulated LiDAR sequence (KITTI layout).",
    )
    parser.add_argument("--trajectory", default="00", help=f"one of {available_trajectories()}")
    parser.add_argument("--out", required=True, help="dataset root to write (sequences/, poses/)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (evaluation: < 1000)")
    parser.add_argument("--sensor", default="hdl64", choices=sorted(PRESETS))
    parser.add_argument("--stride", type=int, default=1, help="render every S-th pose")
    parser.add_argument("--limit", type=int, default=None, help="render at most N scans")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)

    from c2f_jax.sim.source import SimSequence
    from c2f_jax.sim.writer import write_sequence

    start = time.perf_counter()
    seq = SimSequence(args.trajectory, args.seed, args.sensor, args.stride, args.limit)
    rendered, skipped = write_sequence(seq, args.out, progress=not args.quiet)
    took = time.perf_counter() - start
    print(
        f"{seq.name}: {rendered} scans rendered, {skipped} already there, into {args.out} "
        f"({took:.1f} s, {rendered / max(took, 1e-9):.1f} scans/s incl. world build and compile)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
