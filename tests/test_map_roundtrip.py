"""bench/map_roundtrip.py: a toy map round trip answers every query alike and counts them."""

import sys
from pathlib import Path

from toyseq import ToySequence, tiny_network

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import map_roundtrip  # noqa: E402

from c2f_jax.pipeline import RecognizerConfig  # noqa: E402


def test_a_toy_round_trip_answers_every_later_lap_query_alike():
    net, params = tiny_network()
    seq = ToySequence(laps=2, per_lap=20)
    config = RecognizerConfig(k=4, num_ranked=6, exclude=0, tie_margin=0.0, context_weight=0.0)
    out = map_roundtrip.roundtrip(net, params, seq, 20, config, repeats=2)
    assert out["queries"] == 20  # the second lap passes within 2 m of the first
    assert out["same"] == 20 and 0 <= out["right"] <= 20
    assert out["megabytes"] > 0 and out["save_s"] > 0 and out["load_s"] > 0
