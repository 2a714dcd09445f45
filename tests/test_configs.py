"""The simulator training recipes never drive the evaluation or validation worlds or trajectories."""

import sys
from pathlib import Path

import pytest

from c2f_jax.sim.trajectories import REVISIT_SUFFIX
from c2f_jax.training.cache import parse_sources

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from configs import default, paper, small  # noqa: E402

EVAL_TRAJECTORIES = {"00", "02", "05", "06", "07", "08"}  # bench/run_all.py's split
EVAL_SEEDS = {0, 1}  # the evaluation worlds and the held-out ones (bench --seed 1)


def _sim_sources(text: str) -> list[tuple[str, int]]:
    """``sim:<trajectory>[+revisit]:<seed>`` specs -> (trajectory, world seed)."""
    out = []
    for spec in parse_sources(text):
        kind, trajectory, seed = spec.split(":")
        assert kind == "sim", spec
        out.append((trajectory.removesuffix(REVISIT_SUFFIX), int(seed)))
    return out


@pytest.mark.parametrize("module", [default, small, paper], ids=lambda m: m.__name__)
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
