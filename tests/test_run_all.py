"""bench/run_all.py: finished sequences are reused only when their settings and weights match."""

import argparse
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
import run_all  # noqa: E402

from c2f_jax.recognizer_config import PAPER, RecognizerConfig  # noqa: E402


def _args(tmp_path: Path, **changes) -> argparse.Namespace:
    base = dict(
        stride=10,
        limit=None,
        exclude=5,
        scan_context=True,
        verify_turns=2,
        describe_turns=2,
        union_turns=1,
        select_turns=1,
        turn_penalty=0.05,
        verify_penalty=0.0,
        shifts=(),
        verify_shifts=(),
        oblique=(),
        select_oblique=False,
        tie_margin=0.0,
        tie_radius=10.0,
        tie_peak_weight=0.0,
        align_yaws=(),
        context_weight=0.0,
        verify_views=0,
        select_context_extra=0,
        select_context_weight=2.0,
        pose_yaws=(),
        nearest_scans=0,
        nearest_beyond=7.5,
        nearest_steps=12,
        aligned_weight=0.0,
        aligned_top=0,
        render_workers=1,
        out=tmp_path,
    )
    return argparse.Namespace(**{**base, **changes})


def _save(args, run: dict, seq: str = "07") -> None:
    (args.out / "done").mkdir(parents=True, exist_ok=True)
    (args.out / "done" / f"{seq}.json").write_text(json.dumps(run))


class Evaluated(Exception):
    pass


def _refuse(cfg):
    raise Evaluated(cfg.sequence)


def test_finished_sequence_is_reused(tmp_path, monkeypatch):
    args = _args(tmp_path)
    runtime = [{"module": "Voxelization", "mean_ms": 1.0, "calls": 3}]
    _save(args, {"key": run_all.run_key(args, "random", "tiny", "07"), "runtime": runtime})
    monkeypatch.setattr(run_all, "evaluate", _refuse)
    run = run_all.evaluate_sequence(args, "random", "tiny", "07")
    assert run["runtime_rows"]["Voxelization"]["calls"] == 3


@pytest.mark.parametrize(
    "change",
    [
        {"stride": 1},
        {"exclude": 50},
        {"scan_context": False},
        {"verify_turns": 1},
        {"describe_turns": 1},
        {"union_turns": 4},
        {"select_turns": 4},
        {"turn_penalty": 0.1},
        {"verify_penalty": 0.1},
        {"shifts": (-4.0, 4.0)},
        {"oblique": (45.0,)},
        {"tie_margin": 0.05},
        {"tie_peak_weight": 5.0},
        {"select_oblique": True},
        {"pose_yaws": (-3.0, 0.0, 3.0)},
        {"nearest_scans": 5},
    ],
)
def test_changed_settings_are_evaluated_again(tmp_path, monkeypatch, change):
    old = _args(tmp_path)
    _save(old, {"key": run_all.run_key(old, "random", "tiny", "07"), "runtime": []})
    monkeypatch.setattr(run_all, "evaluate", _refuse)
    with pytest.raises(Evaluated, match="07"):
        run_all.evaluate_sequence(_args(tmp_path, **change), "random", "tiny", "07")


def test_weights_fingerprint_follows_the_file(tmp_path):
    folder = tmp_path / "w"
    folder.mkdir()
    (folder / "params.npz").write_bytes(b"one")
    first = run_all.weights_fingerprint(str(folder))
    (folder / "params.npz").write_bytes(b"two")
    assert run_all.weights_fingerprint(str(folder)) != first
    assert run_all.weights_fingerprint("random") == "random"


def test_shift_and_oblique_options_parse_numbers():
    parser = argparse.ArgumentParser()
    run_all.add_turn_options(parser)
    assert parser.parse_args([]).shifts == (-4.0, 4.0)
    assert parser.parse_args(["--shifts=-8,8"]).shifts == (-8.0, 8.0)
    assert parser.parse_args(["--shifts=none"]).shifts == ()
    assert parser.parse_args(["--shifts="]).shifts == ()
    with pytest.raises(SystemExit):
        parser.parse_args(["--shifts=far"])
    assert parser.parse_args([]).oblique == (45.0, 135.0, 225.0, 315.0)
    assert parser.parse_args(["--oblique=none"]).oblique == ()
    assert parser.parse_args(["--oblique=45,135"]).oblique == (45.0, 135.0)


def test_select_oblique_option_parses_true_and_false():
    parser = argparse.ArgumentParser()
    run_all.add_turn_options(parser)
    assert parser.parse_args([]).select_oblique is True
    assert parser.parse_args(["--select-oblique", "false"]).select_oblique is False
    assert parser.parse_args(["--select-oblique", "yes"]).select_oblique is True
    with pytest.raises(SystemExit):
        parser.parse_args(["--select-oblique", "maybe"])


def test_paper_option_turns_every_addition_off_under_the_options_given():
    parser = argparse.ArgumentParser()
    run_all.add_turn_options(parser)
    defaults = run_all.parse_turn_options(parser, [])
    assert run_all.turn_settings(defaults) == {
        name: getattr(RecognizerConfig(), name) for name in run_all.TURN_OPTIONS
    }
    paper = run_all.turn_settings(run_all.parse_turn_options(parser, ["--paper"]))
    assert paper == {**run_all.turn_settings(defaults), **PAPER}
    given = run_all.parse_turn_options(parser, ["--paper", "--oblique=45", "--tie-margin=0.1"])
    assert (given.oblique, given.tie_margin, given.shifts) == ((45.0,), 0.1, ())
    assert run_all.turn_settings(run_all.parse_turn_options(parser, [])) == run_all.turn_settings(
        defaults
    )
