"""LiDAR simulator: procedural street worlds along real or procedural trajectories.

``SimSequence`` streams scans in memory; :func:`c2f_jax.sim.writer.write_sequence` (and
``python -m c2f_jax.sim``) writes them in the KITTI odometry layout.
"""

from c2f_jax.sim.lidar import PRESETS, LidarConfig, get_lidar
from c2f_jax.sim.source import SimSequence
from c2f_jax.sim.trajectories import (
    EVAL_TRAJECTORIES,
    TRAIN_TRAJECTORIES,
    Trajectory,
    get_trajectory,
    load_kitti_trajectory,
    procedural_route,
)
from c2f_jax.sim.world import World, WorldConfig, build_world

__all__ = [
    "EVAL_TRAJECTORIES",
    "PRESETS",
    "TRAIN_TRAJECTORIES",
    "LidarConfig",
    "SimSequence",
    "Trajectory",
    "World",
    "WorldConfig",
    "build_world",
    "get_lidar",
    "get_trajectory",
    "load_kitti_trajectory",
    "procedural_route",
]
