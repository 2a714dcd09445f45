"""c2f-jax: coarse-to-fine LiDAR place recognition in JAX/Flax."""

from c2f_jax._version import __version__
from c2f_jax.config import ModelConfig, VoxelConfig, get_config
from c2f_jax.voxelize import pad_points, voxelize, voxelize_scan

__all__ = ["ModelConfig", "VoxelConfig", "__version__", "get_config", "pad_points", "voxelize", "voxelize_scan"]
