"""End-to-end evaluation on a tiny toy sequence: results folder, metrics, bad inputs."""

import csv
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from toyseq import ToySequence, tiny_network, toy_eval_config

from c2f_jax import evaluation, metrics
from c2f_jax.pipeline import PlaceRecognizer, RecognizerConfig
from c2f_jax.training.checkpointing import export_pretrained

REPO = Path(__file__).resolve().parent.parent


def toy_config(tmp_path, **changes):
    return toy_eval_config(tmp_path / "results", **changes)


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory):
    """One online loop by hand, then evaluate() at the median top-1 score as threshold."""
    seq = ToySequence()
    net, params = tiny_network()
    plain = dict(select_context_extra=0, aligned_weight=0.0)  # Table III: the first k, by tau
    rec = PlaceRecognizer(
        net, params, RecognizerConfig(mode="cf", k=4, num_ranked=25, exclude=10, **plain)
    )
    online = [rec.process(seq[i]) for i in range(len(seq))]
    threshold = float(np.median([r.score for r in online if r.num_database]))
    tmp = tmp_path_factory.mktemp("eval")
    with pytest.warns(UserWarning, match="untrained"):
        folder, result = evaluation.evaluate(
            toy_config(tmp, threshold=threshold, **plain), sequence=seq
        )
    closures = [
        (r.index, r.match, r.score, r.headings[0], tuple(r.translation))
        for r in online
        if r.num_database and r.score >= threshold
    ]
    return seq, folder, result, closures


def test_results_folder_and_latest_link(toy_run):
    _, folder, _, _ = toy_run
    names = {p.name for p in folder.iterdir()}
    expected = {
        "config.json",
        "metrics.json",
        "closures.csv",
        "runtime.csv",
        "rankings.npz",
        "summary.txt",
    }
    expected |= {
        "trajectory_loops.png",
        "descriptor_distance.png",
        "recall_at_n.png",
        "pr_curve.png",
    }
    assert expected <= names
    latest = folder.parent / "latest"
    assert latest.is_symlink() and latest.resolve() == folder.resolve()
    config = json.loads((folder / "config.json").read_text())
    assert config["eval"]["mode"] == "cf" and config["eval"]["stride"] == 1
    assert config["model"]["name"] == "tiny" and config["recognizer"]["exclude"] == 10


def test_metrics_match_the_rankings_on_disk(toy_run):
    seq, folder, result, _ = toy_run
    m = json.loads((folder / "metrics.json").read_text())["metrics"]
    ranks = np.load(folder / "rankings.npz")
    assert m["ad"]["num_revisits"] == int(metrics.revisits(seq.positions_2d, 10).sum()) > 0
    redo = metrics.place_recognition_metrics(
        seq.positions_2d, ranks["queries"], ranks["ranking"], exclude=10
    )
    assert m["cf"]["recall_at_1"] == pytest.approx(redo["recall_at_1"])
    # Table III reranks the top K by tau alone (the paper's), without the structure tie-break
    by_tau = metrics.rerank(ranks["candidates"], ranks["taus"], 4)
    redo_tau = metrics.place_recognition_metrics(
        seq.positions_2d, ranks["queries"], by_tau, exclude=10
    )
    assert m["k_ablation"]["4"] == pytest.approx(redo_tau["recall_at_1"])
    assert m["ad"]["recall_at_1"] == pytest.approx(m["k_ablation"]["1"])
    assert m["k_ablation"]["10"] is None  # deeper than the K=4 verified: reported as missing
    assert set(m["cf"]["recall_at_n"]) == {str(n) for n in range(1, 26)}
    assert 0.0 <= m["cf"]["f1_max"] <= 1.0
    assert ranks["descriptors"].shape == (len(seq), 32)
    heading = m["heading_error"]  # the revisit queries CF ranks right, each with a heading
    right = metrics.match_correct(seq.positions_2d, ranks["queries"], ranks["ranking"][:, :1])
    revisit = metrics.revisits(seq.positions_2d, 10)[ranks["queries"]]
    assert heading["count"] == int((right[:, 0] & revisit).sum()) > 0
    assert 0.0 <= heading["median_deg"] <= heading["p95_deg"] <= 180.0
    moved = m["translation_error"]  # the same queries, each with a translation
    assert moved["count"] == heading["count"]
    assert moved["median_m"] <= 3.125  # one cell of the tiny grid; a flipped sign: metres off
    assert ranks["translations"].shape == (len(ranks["queries"]), 2)
    views = ranks["view_taus"]  # the recognizer's ten query views, the K verified filled
    assert views.shape == (*ranks["taus"].shape, 10) and views.dtype == np.float32
    np.testing.assert_allclose(views[:, :4].max(-1), ranks["taus"][:, :4], atol=1e-6)
    assert ranks["context_shifts"].shape == ranks["context_distances"].shape
    sc = m["scan_context"]  # the baseline beside ours, same queries and protocol
    assert (
        sc["num_queries"] == m["ad"]["num_queries"]
        and sc["num_revisits"] == m["ad"]["num_revisits"]
    )
    assert 0.0 <= sc["recall_at_1"] <= sc["recall_at_n"]["25"] <= 1.0


def test_closures_csv_equals_the_online_loop(toy_run):
    seq, folder, result, online = toy_run
    with (folder / "closures.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(online) == result["closures"] > 0
    for row, (query, match, tau, heading, translation) in zip(rows, online):
        assert (int(row["query"]), int(row["match"])) == (query, match)
        assert float(row["tau"]) == pytest.approx(tau, abs=1e-6)
        assert float(row["heading"]) == pytest.approx(heading, abs=0.05)
        assert (float(row["x"]), float(row["y"])) == pytest.approx(translation, abs=0.006)
        assert heading / 1.5 == pytest.approx(round(heading / 1.5))  # pose_yaws' steps
        dist = np.linalg.norm(seq.positions_2d[query] - seq.positions_2d[match])
        assert float(row["distance"]) == pytest.approx(dist, abs=1e-3)
        assert int(row["correct"]) == int(dist <= 10.0)


def test_a_run_re_ranked_with_scan_context_has_no_k_ablation(tmp_path):
    """With the default ``select_context_extra`` the verified candidates are not the first K,
    so no K ablation is written; CF's figures are still those of the rankings on disk."""
    seq = ToySequence()
    with pytest.warns(UserWarning, match="untrained"):
        folder, result = evaluation.evaluate(toy_config(tmp_path, plots=False), sequence=seq)
    assert evaluation.EvalConfig().select_context_extra > 0
    assert "k_ablation" not in result["metrics"]
    ranks = np.load(folder / "rankings.npz")
    verified = (~np.isnan(ranks["taus"])).sum(axis=1)
    assert verified.max() == 4 and (~np.isnan(ranks["taus"][:, 4:])).any()  # beyond the first k
    redo = metrics.place_recognition_metrics(
        seq.positions_2d, ranks["queries"], ranks["ranking"], exclude=10
    )
    assert result["metrics"]["cf"]["recall_at_1"] == pytest.approx(redo["recall_at_1"])


def test_runtime_table_and_summary(toy_run):
    _, folder, result, _ = toy_run
    modules = [row["module"] for row in result["runtime"]]
    assert modules[:2] == ["Data loading / rendering", "Voxelization"]
    assert "Pairwise overlap estimation (per pair)" in modules
    assert all(row["mean_ms"] >= 0 for row in result["runtime"])
    summary = (folder / "summary.txt").read_text()
    for row in ("Ours-AD", "Ours-CF", "Scan Context", "CF-K Recall@1"):
        assert row in summary


@pytest.mark.filterwarnings("ignore:checkpoint .random.")
def test_sequence_without_poses_runs_and_says_so(tmp_path):
    seq = ToySequence(with_poses=False)
    with pytest.warns(UserWarning, match="no poses"):
        folder, result = evaluation.evaluate(
            toy_config(tmp_path, mode="ad", threshold=0.0), sequence=seq
        )
    assert result["metrics"] is None and result["closures"] > 0
    with (folder / "closures.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert (
        len(rows) == result["closures"] and rows[0]["distance"] == "" and rows[0]["correct"] == ""
    )
    assert "no metrics" in (folder / "summary.txt").read_text()
    assert not (folder / "pr_curve.png").exists()


def test_too_short_for_the_exclusion_window(tmp_path):
    seq = ToySequence(laps=1, per_lap=8)
    with pytest.raises(
        evaluation.EvaluationError, match=r"toy-1x8: 8 scans, too short.*exclusion window of 10"
    ):
        evaluation.evaluate(toy_config(tmp_path), sequence=seq)


def test_k_larger_than_the_database(tmp_path):
    seq = ToySequence(laps=1, per_lap=20)
    with pytest.raises(
        evaluation.EvaluationError, match=r"--k=30 is larger than the largest database \(9 scans"
    ):
        evaluation.evaluate(toy_config(tmp_path, k=30), sequence=seq)


def test_checkpoint_of_another_config(tmp_path):
    net, params = tiny_network()
    ckpt = export_pretrained(tmp_path / "tiny_ckpt", net.config, params)
    with pytest.raises(
        evaluation.EvaluationError, match=r"trained with config 'tiny'.*--model='small'"
    ):
        evaluation.load_model(toy_config(tmp_path, checkpoint=str(ckpt), model="small"))
    loaded_net, loaded = evaluation.load_model(
        toy_config(tmp_path, checkpoint=str(ckpt), model=None)
    )
    assert loaded_net.config == net.config
    np.testing.assert_array_equal(
        np.asarray(loaded["overlap"]["conv2"]), np.asarray(params["overlap"]["conv2"])
    )


def test_subsequence_strides_everything():
    seq = evaluation.Subsequence(ToySequence(), stride=3, limit=5)
    assert len(seq) == 5 and seq[4].index == 12
    np.testing.assert_array_equal(seq.positions_2d, ToySequence().positions_2d[[0, 3, 6, 9, 12]])


def test_cli_reports_bad_input_without_a_traceback(tmp_path):
    missing = tmp_path / "nowhere"
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "evaluate.py"),
            "--dataset=kitti",
            f"--root={missing}",
            "--sequence=00",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode != 0
    assert f"{missing}: KITTI root does not exist" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_demo_sequence_is_sim_07_at_the_demo_stride():
    config = evaluation.EvalConfig(limit=3).resolved()
    assert (config.dataset, config.sequence, config.stride) == ("sim", "07", evaluation.DEMO_STRIDE)
    seq = evaluation.load_sequence(config)  # renders lazily: nothing is rendered here
    kitti = np.loadtxt(REPO / "c2f_jax" / "data" / "kitti" / "poses" / "07.txt")[:, [3, 11]]
    frames = np.arange(3) * evaluation.DEMO_STRIDE
    np.testing.assert_allclose(seq.positions_2d, kitti[frames], atol=1e-6)
    strided = evaluation.load_sequence(dataclasses.replace(config, stride=2))
    np.testing.assert_allclose(strided.positions_2d, kitti[[0, 2, 4]], atol=1e-6)
    assert evaluation.EvalConfig(dataset="kitti").resolved().sequence == "00"
    assert evaluation.EvalConfig(dataset="kitti").resolved().stride == 1


@pytest.mark.skipif(
    not (REPO / "c2f_jax" / "pretrained" / "small" / "params.npz").exists(),
    reason="no shipped weights",
)
def test_shipped_weights_load_for_the_demo():
    net, params = evaluation.load_model(evaluation.EvalConfig())
    assert net.config.name == "small"
    assert set(params) == {"encoder", "descriptor", "overlap"}


def test_every_recognizer_option_of_an_evaluation_reaches_the_recognizer():
    """The view, penalty and tie-break options ``EvalConfig`` shares with ``RecognizerConfig``
    are passed through by ``recognizer_config`` (none silently left at its default)."""
    from c2f_jax.pipeline import RecognizerConfig

    shared = {f.name for f in dataclasses.fields(RecognizerConfig)} & {
        f.name for f in dataclasses.fields(evaluation.EvalConfig)
    }
    changed = {
        "mode": "ad",
        "k": 7,
        "exclude": 3,
        "threshold": 0.7,
        "verify_turns": 2,
        "union_turns": 2,
        "select_turns": 2,
        "turn_penalty": 0.2,
        "verify_penalty": 0.1,
        "shifts": (-2.0,),
        "oblique": (30.0,),
        "select_oblique": False,
        "tie_margin": 0.02,
        "tie_radius": 5.0,
        "tie_peak_weight": 2.0,
    }
    assert set(changed) <= shared
    got = evaluation.recognizer_config(evaluation.EvalConfig(**changed), num_scans=100)
    for name in shared:
        want = changed.get(name, getattr(evaluation.EvalConfig, name))
        assert getattr(got, name) == want, name


def test_a_paper_evaluation_runs_the_papers_recognizer():
    from c2f_jax.pipeline import RecognizerConfig

    got = evaluation.recognizer_config(evaluation.EvalConfig.paper(k=7), num_scans=100)
    assert got == dataclasses.replace(RecognizerConfig.paper(k=7), num_ranked=got.num_ranked)
    assert got != dataclasses.replace(RecognizerConfig(k=7), num_ranked=got.num_ranked)
