"""bench/tie_break_grid.py: the offline tie-break gives back the recognizer's own choices."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from toyseq import ToySequence, toy_eval_config

from c2f_jax.config import get_config

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import recall_split  # noqa: E402
import tie_break_grid  # noqa: E402


@pytest.fixture(scope="module", params=[0.0, 0.5], ids=["tau", "tau-context"])
def toy_run(tmp_path_factory, request):
    """A CF run of random tiny weights (near-flat taus, so many near ties) with oblique views,
    ranked by tau or by tau minus the weighted Scan Context distance."""
    out = tmp_path_factory.mktemp("tie_break")
    seq = ToySequence()
    config = toy_eval_config(
        out,
        verify_turns=4,
        select_turns=1,
        shifts=(),
        verify_shifts=(),
        oblique=(45.0, 315.0),
        tie_margin=0.3,
        tie_peak_weight=5.0,
        context_weight=request.param,
        select_context_extra=0,  # the tool reads the first k candidates
        nearest_scans=0,  # and re-ranks the verified candidates only
        plots=False,
        scan_context=False,
    )
    with pytest.warns(UserWarning, match="untrained"):
        recall_split.sequence_recall(config, sequence=seq, progress=False, run_dir=out / "toy")
    saved = json.loads((out / "toy" / "config.json").read_text())["eval"]
    voxel = get_config("tiny").voxel
    return tie_break_grid.run_arrays(out / "toy", seq, saved, voxel), saved, seq


def test_the_runs_own_setting_gives_back_its_choices(toy_run):
    run, saved, _ = toy_run
    assert len(run["taus"]) > 5
    assert tie_break_grid.reproduced(run) == len(run["taus"])
    ties = [
        (tie_break_grid.alignment.near_ties(t, saved["tie_margin"]).sum() > 1) for t in run["taus"]
    ]
    assert any(ties)  # the tie-break had something to decide
    own = (saved["tie_margin"], saved["tie_peak_weight"])
    counts = tie_break_grid.grid([run], [own[0], 0.0], [own[1]])
    right = run["right"][np.arange(len(run["stored"])), run["stored"]].sum()
    assert counts[(*own, None, 0.0)] == right


def test_context_distances_are_the_recognizers(toy_run):
    """Computed from the scans they equal what a fused run stored (zeros for a run by tau)."""
    run, saved, seq = toy_run
    computed = tie_break_grid.context_distances(seq, run["queries"], run["cands"])
    assert np.all((computed >= 0) & (computed <= 1))
    if saved["context_weight"]:
        np.testing.assert_allclose(run["context"], computed, atol=1e-6)
        by = {w: tie_break_grid.choices(tie_break_grid.scores(run, w), run["offsets"],
                                        run["peaks"], saved["tie_margin"], 10.0, 5.0)
              for w in (None, 0.0)}  # fmt: skip
        assert np.any(by[None] != by[0.0])  # the fused run ranked some query otherwise
    else:
        assert not run["context"].any()


def test_margin_zero_ranks_by_tau_alone(toy_run):
    run, _, _ = toy_run
    first = tie_break_grid.choices(run["taus"], run["offsets"], run["peaks"], 0.0, 10.0, 5.0)
    np.testing.assert_array_equal(first, np.nanargmax(run["taus"], axis=1))


def test_a_heavy_descriptor_weight_ranks_by_descriptor_distance(toy_run):
    run, _, _ = toy_run
    scores = tie_break_grid.scores(run, 0.0, 1e6)
    first = tie_break_grid.choices(scores, run["offsets"], run["peaks"], 0.0, 10.0, 5.0)
    np.testing.assert_array_equal(first, np.nanargmin(run["descriptor"], axis=1))
    assert np.any(first != np.nanargmax(run["taus"], axis=1))


def _toy_view_run(out, seq, verify_shifts):
    """A toy CF run whose selection Scan Context re-ranks (its verified candidates are not
    the first ``k``), with ``verify_shifts`` views that verify only."""
    config = toy_eval_config(
        out,
        verify_turns=4,
        select_turns=1,
        shifts=(),
        verify_shifts=verify_shifts,
        oblique=(45.0,),
        tie_margin=0.3,
        context_weight=0.5,
        select_context_extra=3,
        aligned_weight=0.0,  # each candidate's tau its best view's, as the tool reads it
        plots=False,
        scan_context=False,
    )
    name = f"views{len(verify_shifts)}"
    with pytest.warns(UserWarning, match="untrained"):
        recall_split.sequence_recall(config, sequence=seq, progress=False, run_dir=out / name)
    saved = json.loads((out / name / "config.json").read_text())["eval"]
    return tie_break_grid.run_arrays(out / name, seq, saved, get_config("tiny").voxel)


def test_dropping_a_verify_only_view_gives_the_run_without_it(tmp_path):
    """Offline, a run less its ``verify_shifts`` view (index 4: after the four quarter turns)
    ranks every query as the recognizer without that view did; the re-ranked selection's
    verified candidates are read where their taus are."""
    seq = ToySequence()
    with_view = _toy_view_run(tmp_path, seq, (3.0,))
    without = _toy_view_run(tmp_path, seq, ())
    np.testing.assert_array_equal(with_view["cands"], without["cands"])
    assert with_view["views"].shape[-1] == without["views"].shape[-1] + 1 == 6
    assert tie_break_grid.reproduced(with_view) == len(with_view["taus"])
    names = tie_break_grid.view_names(with_view["saved"])
    assert len(names) == 6 and names[4] == "shifted +3 m, verified only"
    assert names[0].endswith("(selects)") and not names[1].endswith("(selects)")  # select_turns 1
    dropped = tie_break_grid.without_views(with_view, [4])
    np.testing.assert_allclose(dropped["taus"], without["taus"], atol=1e-6)
    s = without["saved"]
    first = tie_break_grid.choices(
        tie_break_grid.scores(dropped), dropped["offsets"], dropped["peaks"], s["tie_margin"],
        s["tie_radius"], s["tie_peak_weight"],
    )  # fmt: skip
    np.testing.assert_array_equal(first, without["stored"])
    assert np.any(with_view["views"][..., 4] > without["taus"])  # the view did verify
    with np.load(tmp_path / "views1" / "rankings.npz") as f:
        k = with_view["saved"]["k"]
        assert np.isnan(f["taus"][:, :k]).any()  # some verified candidate lay beyond the k-th
    with pytest.raises(SystemExit, match="verified 6 views"):
        tie_break_grid.without_views(with_view, [6])
    realigned = {**with_view, "saved": {**with_view["saved"], "aligned_weight": 0.5}}
    with pytest.raises(SystemExit, match="aligned_weight"):
        tie_break_grid.without_views(realigned, [4])
