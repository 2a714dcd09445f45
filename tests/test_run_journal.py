"""Run journal: an evaluation stopped midway and started again answers as one never stopped; a
save cut short leaves the last whole one; a journal of another run is refused by name."""

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from toyseq import ToySequence, WatchedSequence, tiny_network, toy_eval_config

from c2f_jax import evaluation, run_journal
from c2f_jax.pipeline import PlaceRecognizer

SEQUENCE = ToySequence(laps=2, per_lap=24)


def run(out, sequence=SEQUENCE, **changes):
    config = toy_eval_config(out, **{"plots": False, "journal_every": 1e-9, **changes})
    with pytest.warns(UserWarning, match="untrained"):
        return evaluation.evaluate(config, sequence=sequence)


def journals(out) -> list:
    return sorted((out / ".journal").glob("*")) if (out / ".journal").exists() else []


def drop_timings(tree):
    if isinstance(tree, dict):
        return {k: drop_timings(v) for k, v in tree.items() if not str(k).endswith("_ms")}
    return tree


def assert_same_run(a, b):
    (folder_a, result_a), (folder_b, result_b) = a, b
    with np.load(folder_a / "rankings.npz") as x, np.load(folder_b / "rankings.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for name in x.files:
            np.testing.assert_array_equal(x[name], y[name], err_msg=name)
    untimed = [
        json.dumps(drop_timings(r["metrics"]), sort_keys=True, default=str)
        for r in (result_a, result_b)
    ]
    assert untimed[0] == untimed[1]  # as JSON: nan where no closure was accepted
    assert result_a["closures"] == result_b["closures"]


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    return run(tmp_path_factory.mktemp("whole"), journal_every=0)


def test_a_stopped_evaluation_resumes_from_its_journal(tmp_path, whole):
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, WatchedSequence(SEQUENCE, stop_at=31))
    (journal,) = journals(tmp_path)
    with (journal / run_journal.STATE).open("rb") as f:
        state = pickle.load(f)
    assert state["progress"].next == 31 and state["rows"] == 31
    assert len(state["parts"]) == 31  # one part per save: the rows added since the last
    rest = WatchedSequence(SEQUENCE)
    resumed = run(tmp_path, rest)
    assert rest.loaded == list(range(31, len(SEQUENCE)))  # the scans after the last save
    assert_same_run(whole, resumed)
    assert resumed[1]["resumed_at"] == 31 and whole[1]["resumed_at"] == 0
    assert resumed[1]["pass_s"] > resumed[1]["resumed_s"] > 0
    assert not (tmp_path / ".journal").exists()  # results written, then the journal removed


def test_a_save_cut_short_leaves_the_last_whole_one(tmp_path, whole, monkeypatch):
    import c2f_jax.datasets.io as io

    real_replace, states = io.os.replace, []

    def killed_before_the_twentieth_state_lands(src, dst):
        if Path(dst).name == run_journal.STATE:
            states.append(dst)
            if len(states) == 20:  # its temporary file written whole, not yet renamed
                raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(io.os, "replace", killed_before_the_twentieth_state_lands)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path)
    monkeypatch.setattr(io.os, "replace", real_replace)
    (journal,) = journals(tmp_path)
    assert sorted(p.name for p in journal.iterdir() if not p.name.startswith("rows-")) == [
        run_journal.STATE
    ]  # no temporary file left
    with (journal / run_journal.STATE).open("rb") as f:
        assert pickle.load(f)["progress"].next == 19
    rest = WatchedSequence(SEQUENCE)
    assert_same_run(whole, run(tmp_path, rest))
    assert rest.loaded == list(range(19, len(SEQUENCE)))


def test_a_journal_of_another_run_or_a_damaged_one_is_refused_by_name(tmp_path):
    net, params = tiny_network()
    recognizer = PlaceRecognizer(net, params)
    recognizer.add(SEQUENCE[0])
    journal = run_journal.RunJournal(tmp_path / "j", key="mine")
    journal.save(recognizer, run_journal.Progress(1, [], np.zeros(len(SEQUENCE))))
    empty = PlaceRecognizer(net, params)
    with pytest.raises(run_journal.JournalError, match=r"j/state\.pkl: the journal of another run"):
        run_journal.RunJournal(tmp_path / "j", key="yours").restore(empty)
    assert len(empty) == 0
    with pytest.raises(run_journal.JournalError, match=r"state of 0 observers, this run has 1"):
        run_journal.RunJournal(tmp_path / "j", key="mine").restore(empty, (object(),))
    leftover = tmp_path / "j" / ".rows-0000001-0000002.npz.x1.tmp"  # a save killed midway
    leftover.write_bytes(b"half a part")
    assert run_journal.RunJournal(tmp_path / "j", key="mine").restore(empty).next == 1
    assert len(empty) == 1 and not leftover.exists()
    (tmp_path / "j" / run_journal.STATE).write_bytes(b"\x80not a pickle")
    with pytest.raises(run_journal.JournalError, match=r"j/state\.pkl: not a readable run journal"):
        run_journal.RunJournal(tmp_path / "j", key="mine").restore(PlaceRecognizer(net, params))
    assert run_journal.RunJournal(tmp_path / "none", key="mine").restore(empty) is None
