"""The simulator training recipes never drive the evaluation or validation worlds or trajectories."""

import sys
from pathlib import Path

import pytest

from c2f_jax.sim.trajectories import REVISIT_SUFFIX
from c2f_jax.training.cache import parse_sources

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]
import recall_split  # noqa: E402
import run_all  # noqa: E402

from configs import default, gpu, paper, small  # noqa: E402

EVAL_TRAJECTORIES = set(run_all.SEQUENCES) | set(recall_split.SEQUENCES)
EVAL_SEEDS = {0, 1}  # the evaluation worlds and the held-out ones (bench --seed 1)


def _sim_sources(text: str) -> list[tuple[str, int]]:
    """``sim:<trajectory>[+revisit]:<seed>`` specs -> (trajectory, world seed)."""
    out = []
    for spec in parse_sources(text):
        kind, trajectory, seed = spec.split(":")
        assert kind == "sim", spec
        out.append((trajectory.removesuffix(REVISIT_SUFFIX), int(seed)))
    return out


@pytest.mark.parametrize("module", [default, small, paper, gpu], ids=lambda m: m.__name__)
def test_training_worlds_and_trajectories_are_disjoint_from_evaluation_and_validation(module):
    config = module.get_config()
    train = _sim_sources(config.data.train)
    val = _sim_sources(config.data.val)
    assert len(set(train)) == len(train), "a training source is listed twice"
    train_seeds = {seed for _, seed in train}
    assert not train_seeds & (EVAL_SEEDS | {seed for _, seed in val})
    trajectories = {name for name, _ in train}
    assert not trajectories & (EVAL_TRAJECTORIES | {name for name, _ in val})


def test_world_sources_drive_the_four_kitti_training_trajectories_in_consecutive_worlds():
    sources = _sim_sources(default.world_sources(range(7, 9), 40))
    assert sources == [
        ("proc7", 7),
        ("proc8", 8),
        ("01", 40),
        ("03", 41),
        ("04", 42),
        ("09", 43),
    ]


def test_eighteenth_session_worlds_are_new_and_disjoint_from_evaluation_and_validation():
    shipped = _sim_sources(small.get_config().data.train)
    config = small.get_config("eighteenth")
    both = _sim_sources(config.data.train)
    more = _sim_sources(default.EIGHTEENTH_WORLD_SOURCES)
    assert both == shipped + more
    assert len(set(both)) == len(both)
    assert not {seed for _, seed in more} & {seed for _, seed in shipped}
    val_seeds = {seed for _, seed in _sim_sources(config.data.val)}
    assert not {seed for _, seed in more} & (EVAL_SEEDS | val_seeds)
    assert not {name for name, _ in more} & EVAL_TRAJECTORIES


def test_small_config_names_its_extra_sources_when_asked_for_an_unknown_one():
    with pytest.raises(ValueError, match="configs/small.py.*'nineteenth'.*eighteenth"):
        small.get_config("nineteenth")


def test_gpu_config_is_the_small_recipe_with_larger_batches_and_budgets():
    shipped, fast = small.get_config(), gpu.get_config()
    assert fast.data == shipped.data and fast.model == shipped.model
    assert fast.stages == "1,2,3" and fast.export_dir == ""
    for stage in ("stage1", "stage2", "stage3"):
        assert 0 < fast[stage].time_budget_min <= 2.0
    assert fast.stage1.batch_size * fast.stage1.steps >= 10 * 4 * 1200  # 10x the shipped pairs
    assert fast.stage3.rank_shifts == (-4.0, 4.0) and fast.stage3.rank_select_turns == 4
