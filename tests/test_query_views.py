"""bench/query_views.py: every setting's recognizer runs and reports the stages it ran."""

import sys
from pathlib import Path

from toyseq import ToySequence, tiny_network

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import query_views  # noqa: E402


def test_each_setting_times_the_stages_it_runs():
    net, params = tiny_network()
    seq = ToySequence()
    scans = [seq[i] for i in range(14)]
    rows = {
        name: query_views.time_queries(net, params, scans[:10], scans[10:], changes, k=4)
        for name, changes in query_views.SETTINGS.items()
    }
    assert set(rows) == set(query_views.SETTINGS)
    for row in rows.values():
        assert row["ms"] > 0 and {"encode", "select", "verify"} <= set(row["stages"])
    assert "context" in rows["defaults"]["stages"]
    assert "context" not in rows["no Scan Context (before)"]["stages"]
    assert "context" in rows["Scan Context in the ranking only (before)"]["stages"]
    assert (
        "align"
        not in rows["no structure alignment (no tie-break, not re-verified aligned)"]["stages"]
    )
    for name in ("defaults", "the first 8 re-verified aligned (aligned_top 8)"):
        assert rows[name]["stages"]["encode"] > 0 and "align" in rows[name]["stages"]
