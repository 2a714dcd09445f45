"""What a tie-break among the verified candidates could gain, read back from finished CF runs.

For every revisit query of a run folder (``evaluate.py`` or ``bench/recall_split.py`` output:
``config.json`` + ``rankings.npz``) the K verified candidates and their taus are re-ranked:

* ``tau``: the run's own choice, the highest tau;
* ``oracle D``: among the candidates whose tau is within ``D`` of the highest, the one nearest
  the query by the ground-truth poses: the bound of any tie-break at that margin;
* ``phase D``: the same, nearest by the translation that a phase correlation of the two scans'
  structure (BEV cells above the ground, the best quarter turn of the query) estimates.

Recall@1 (%) per run and on the mean::

    python bench/verification_headroom.py .cache/run_all/runs/sim-0*-cf-*
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from c2f_jax import metrics
from c2f_jax.config import VoxelConfig
from c2f_jax.voxelize import voxelize_numpy

DELTAS = (0.02, 0.05, 0.1)


def structure_image(points: np.ndarray, voxel: VoxelConfig, min_height: float = -1.0):
    """``[X, Y]`` float32: 1 where a BEV column holds a point at least ``min_height`` metres above
    the sensor's z origin (walls, poles, cars; the ground disk would pin any correlation at 0)."""
    grid = voxelize_numpy(points, voxel)
    first = int(np.ceil((min_height - voxel.z_range[0]) / voxel.cell_size[2]))
    return (grid[:, :, max(first, 0) :].max(axis=-1) > 0).astype(np.float32)


def phase_offset(query: np.ndarray, candidate: np.ndarray) -> tuple[float, np.ndarray, int]:
    """``(peak, (di, dj) cells, turn)``: the cyclic shift of ``candidate`` ``[X, Y]`` that best
    matches ``np.rot90(query, turn)`` by phase correlation (zero-padded to twice the size), the
    correlation peak and the quarter turn that gave it."""
    size = tuple(2 * n for n in candidate.shape)
    spectrum = np.fft.rfft2(candidate, s=size)
    best = (-np.inf, np.zeros(2, int), 0)
    for turn in range(4):
        cross = spectrum * np.conj(np.fft.rfft2(np.rot90(query, turn), s=size))
        corr = np.fft.irfft2(cross / (np.abs(cross) + 1e-3), s=size)
        flat = int(np.argmax(corr))
        if corr.flat[flat] > best[0]:
            shift = np.array(np.unravel_index(flat, size))
            shift = (shift + np.array(size) // 2) % np.array(size) - np.array(size) // 2
            best = (float(corr.flat[flat]), shift, turn)
    return best


def tie_break(taus: np.ndarray, key: np.ndarray, delta: float) -> np.ndarray:
    """``[Q]`` column per row of ``taus`` ``[Q, K]`` (``nan``: not verified): among the columns
    within ``delta`` of the row's highest tau, the one with the smallest ``key`` ``[Q, K]``."""
    t = np.where(np.isnan(taus), -np.inf, taus)
    near = t >= t.max(axis=1, keepdims=True) - delta
    return np.argmin(np.where(near, key, np.inf), axis=1)


def run_headroom(folder: Path, deltas=DELTAS, phase: bool = True) -> dict[str, float]:
    """Recall@1 of each re-ranking (see the module doc) over the revisit queries of one run."""
    from revisit_kinds import first_k_verified, run_positions

    positions, saved = run_positions(folder)
    first_k_verified(folder, saved)
    with np.load(folder / "rankings.npz") as f:
        queries, cands, taus = f["queries"], f["candidates"][:, : saved["k"]], f["taus"]
    taus = taus[:, : saved["k"]]
    keep = metrics.revisits(positions, saved["exclude"], saved["radius"])[queries]
    queries, cands, taus = queries[keep], cands[keep], taus[keep]
    taus = np.where(cands >= 0, taus, np.nan)
    true = np.linalg.norm(positions[np.maximum(cands, 0)] - positions[queries, None], axis=2)
    right = true < saved["radius"]
    rows = np.arange(len(queries))
    out = {
        "queries": float(len(queries)),
        "tau": 100 * right[rows, tie_break(taus, true, 0)].mean(),
    }
    out["top-K"] = 100 * (right & (cands >= 0)).any(axis=1).mean()
    for d in deltas:
        out[f"oracle {d:g}"] = 100 * right[rows, tie_break(taus, true, d)].mean()
    if phase:
        estimated = phase_distances(folder, queries, cands)
        for d in deltas:
            out[f"phase {d:g}"] = 100 * right[rows, tie_break(taus, estimated, d)].mean()
    return out


def phase_distances(folder: Path, queries, cands) -> np.ndarray:
    """``[Q, K]`` metres between each query and candidate, estimated by :func:`phase_offset`."""
    from revisit_kinds import run_sequence

    from c2f_jax.evaluation import EvalConfig, load_model

    sequence, saved = run_sequence(folder)
    net, _ = load_model(EvalConfig(checkpoint=saved["checkpoint"], model=saved["model"]))
    voxel = net.config.voxel
    cache: dict[int, np.ndarray] = {}

    def image(i: int) -> np.ndarray:
        if i not in cache:
            cache[i] = structure_image(np.asarray(sequence[i].points), voxel)
        return cache[i]

    out = np.full(cands.shape, np.inf)
    for r, q in enumerate(queries):
        for c, j in enumerate(cands[r]):
            if j >= 0:
                _, shift, _ = phase_offset(image(int(q)), image(int(j)))
                out[r, c] = np.hypot(*(shift * np.asarray(voxel.cell_size[:2])))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (mode cf)")
    parser.add_argument("--deltas", nargs="+", type=float, default=list(DELTAS))
    parser.add_argument("--no-phase", dest="phase", action="store_false", help="oracle only")
    args = parser.parse_args()
    results = {f.name: run_headroom(f, args.deltas, args.phase) for f in args.runs}
    cols = [c for c in next(iter(results.values())) if c != "queries"]
    print("| run | queries | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 2) + "|")
    for name, r in results.items():
        print(f"| {name} | {int(r['queries'])} | " + " | ".join(f"{r[c]:.1f}" for c in cols) + " |")
    means = [f"{np.mean([r[c] for r in results.values()]):.1f}" for c in cols]
    print("| mean | | " + " | ".join(means) + " |")


if __name__ == "__main__":
    main()
