"""bench/heading_split.py: every revisit query is counted once, and CF never beats its top-K."""

import sys
from pathlib import Path

import numpy as np
from toyseq import tiny_network

from c2f_jax import metrics
from c2f_jax.training.cache import load_scan_set

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import heading_split  # noqa: E402


def test_split_counts_each_query_once_and_respects_the_top_k(tmp_path):
    net, params = tiny_network()
    scans = load_scan_set(["synthetic:3:60"], net.config.voxel, root=tmp_path)
    result = heading_split.split_by_heading(
        net, params, scans, k=3, exclude_frames=5, fusion=(0.0, 1e6)
    )
    hits = result[scans.names[0]]
    queries = metrics.revisits(scans.positions, exclude=5, radius=metrics.RADIUS).sum()
    assert len(hits["AD"]["same"]) + len(hits["AD"]["reverse"]) == queries > 0
    for kind in ("same", "reverse"):
        top = np.asarray(hits["top-K"][kind], bool)
        for method in ("AD", "CF", "CF-turned", "CF-4turns"):
            assert not np.any(np.asarray(hits[method][kind], bool) & ~top)
    assert "| direction |" in heading_split.format_table(result)
    assert hits["CF-turned+0"] == hits["CF-turned"]  # weight 0 is the plain turned ranking
    assert hits["CF-turned+1e+06"] == hits["AD"]  # a huge weight ranks by the descriptor alone
    pooled = heading_split.pooled(result)
    assert pooled["AD"] <= pooled["top-K"]
