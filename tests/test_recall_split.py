"""bench/recall_split.py: searching only the revisit queries gives the full run's Recall."""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from toyseq import ToySequence, WatchedSequence, tiny_network, toy_eval_config

from c2f_jax import evaluation, metrics
from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import recall_split  # noqa: E402
import revisit_kinds  # noqa: E402

TURNED = {
    "verify_turns": 4,
    "describe_turns": 2,
    "select_turns": 1,
    "shifts": (),
    "oblique": (),
}  # add(): fewer views


def test_searching_only_revisits_keeps_their_results():
    seq = ToySequence()
    net, params = tiny_network()
    cfg = RecognizerConfig(mode="cf", k=4, num_ranked=8, exclude=10, **TURNED)
    queries = metrics.revisits(seq.positions_2d, 10, metrics.RADIUS)
    assert 0 < queries.sum() < len(seq)
    full = evaluation.run_sequence(PlaceRecognizer(net, params, cfg), seq, progress=False)
    part = evaluation.run_sequence(
        PlaceRecognizer(net, params, cfg), seq, progress=False, queries=queries
    )
    assert [r.index for r in part.results] == list(np.flatnonzero(queries))
    by_index = {r.index: r for r in full.results}
    for r in part.results:
        ref = by_index[r.index]
        np.testing.assert_array_equal(r.candidates, ref.candidates)
        np.testing.assert_array_equal(r.ranking, ref.ranking)
        np.testing.assert_allclose(r.taus, ref.taus, rtol=1e-5)
    np.testing.assert_allclose(part.descriptors, full.descriptors, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("extra", [0, 10])
def test_recall_equals_the_full_evaluation(tmp_path, extra):
    """Also with Scan Context in the selection (``select_context_extra``), which writes no K
    ablation."""
    seq = ToySequence()
    config = toy_eval_config(
        tmp_path, plots=False, scan_context=False, select_context_extra=extra, **TURNED
    )
    with pytest.warns(UserWarning, match="untrained"):
        folder, full = evaluation.evaluate(config, sequence=seq)
        fast = recall_split.sequence_recall(
            config, sequence=seq, progress=False, run_dir=tmp_path / "split" / "toy"
        )
    for mode in ("ad", "cf"):
        for key in ("num_revisits", "recall_at_n", "recall_at_1", "recall_at_1pct"):
            assert fast[mode][key] == full["metrics"][mode][key], (mode, key)
        assert "f1_max" not in fast[mode]
    assert ("k_ablation" in fast) == ("k_ablation" in full["metrics"]) == (extra == 0)
    if extra == 0:
        ablation = full["metrics"]["k_ablation"]
        assert fast["k_ablation"].keys() == ablation.keys()
        np.testing.assert_array_equal(list(fast["k_ablation"].values()), list(ablation.values()))
    assert "operating_point" not in fast
    assert "| mean |" in recall_split.table({"toy": fast})
    assert fast["heading_error"] == full["metrics"]["heading_error"]  # the same right matches
    assert "heading of the right CF matches" in recall_split.table({"toy": fast})

    saved = json.loads((tmp_path / "split" / "toy" / "config.json").read_text())
    assert saved["eval"]["k"] == 4 and saved["recognizer"]["verify_turns"] == 4
    kinds = {}
    for name, where in (("full", folder), ("split", tmp_path / "split" / "toy")):
        with np.load(where / "rankings.npz") as f:
            rankings = {key: f[key] for key in f.files}
        kinds[name] = revisit_kinds.split_hits(
            seq.positions_2d, rankings, 10, metrics.RADIUS, 4, 6.0
        )
    assert kinds["split"] and kinds["split"] == kinds["full"]


def test_the_descriptor_alone_gives_the_same_ad_recall(tmp_path):
    """``--mode ad`` verifies nothing and gives the cf run's AD figures; its table's CF columns
    repeat AD's."""
    seq = ToySequence()
    runs = {}
    for mode in ("cf", "ad"):
        config = toy_eval_config(
            tmp_path / mode, plots=False, scan_context=False, mode=mode, **TURNED
        )
        with pytest.warns(UserWarning, match="untrained"):
            runs[mode] = recall_split.sequence_recall(config, sequence=seq, progress=False)
    assert "cf" not in runs["ad"]
    for key in ("num_revisits", "recall_at_n", "recall_at_1", "recall_at_1pct"):
        assert runs["ad"]["ad"][key] == runs["cf"]["ad"][key], key
    row = recall_split.table({"toy": runs["ad"]}).splitlines()[2].split("|")[3:-1]
    assert row[0] == row[3] and row[2] == row[4]  # AD R@1, R@1% = the "CF" columns
    assert recall_split.parse(["--mode", "ad"]).mode == "ad"


def test_a_stopped_split_resumes_and_a_finished_pass_is_reused(tmp_path):
    config = toy_eval_config(
        tmp_path, plots=False, scan_context=False, journal_every=1e-9, **TURNED
    )
    runs, resume = tmp_path / "runs" / "toy", tmp_path / "split"

    def split(sequence, cfg=config, resume_dir=resume):
        with pytest.warns(UserWarning, match="untrained"):
            return recall_split.sequence_recall(
                cfg, sequence=sequence, progress=False, run_dir=runs, resume_dir=resume_dir
            )

    fresh = split(WatchedSequence(ToySequence()), resume_dir=None)
    with pytest.raises(KeyboardInterrupt):
        split(WatchedSequence(ToySequence(), stop_at=40))
    rest = WatchedSequence(ToySequence())
    resumed = split(rest)
    assert rest.loaded == list(range(40, len(rest)))  # from the journal's last save on
    for key in ("ad", "cf"):
        assert resumed[key] == fresh[key]
    assert not (resume / ".journal").exists()  # the pass's journal, and the emptied folder
    again = WatchedSequence(ToySequence())
    assert recall_split.table({"toy": split(again)}) == recall_split.table({"toy": resumed})
    assert again.loaded == []  # this very pass finished before: its figures, nothing run
    other = WatchedSequence(ToySequence())
    split(other, cfg=dataclasses.replace(config, k=3))
    assert len(other.loaded) == len(other)  # other settings: run afresh
    first = WatchedSequence(ToySequence())
    split(first)
    assert len(first.loaded) == len(first)  # its figures kept, but its rankings written over: again
