"""c2f-jax: coarse-to-fine LiDAR place recognition in JAX/Flax.

The stages are pure functions of explicit parameter pytrees::

    import c2f_jax
    config, params = c2f_jax.load_pretrained("small")
    net = c2f_jax.Network(config)
    bev = c2f_jax.voxelize_scan(points, config.voxel)[None]    # [1, X, Y, Z]
    feat = net.encode(params, bev)                              # [1, h, w, C]
    desc = net.describe(params, feat)                           # [1, D]
    idx, dist = c2f_jax.select_candidates(desc[0], db_desc, k=25, valid=valid)
    tau, map_q, map_c = net.verify(params, feat[0], db_feats[idx])

``PlaceRecognizer`` wraps them for online use (``process(scan)`` per incoming scan).
"""

from c2f_jax._version import __version__
from c2f_jax.config import ModelConfig, VoxelConfig, get_config
from c2f_jax.model import Network
from c2f_jax.retrieval import select_candidates
from c2f_jax.voxelize import pad_points, voxelize, voxelize_scan, voxelize_shifted

_LAZY = {
    "load_pretrained": ("c2f_jax.training.checkpointing", "load_pretrained"),
    "PlaceRecognizer": ("c2f_jax.pipeline", "PlaceRecognizer"),
    "RecognizerConfig": ("c2f_jax.recognizer_config", "RecognizerConfig"),
}

__all__ = [
    "ModelConfig",
    "Network",
    "PlaceRecognizer",
    "RecognizerConfig",
    "VoxelConfig",
    "__version__",
    "get_config",
    "load_pretrained",
    "pad_points",
    "select_candidates",
    "voxelize",
    "voxelize_scan",
    "voxelize_shifted",
]


def __getattr__(name: str):
    """Import the heavier entry points (orbax, the pipeline) only when first used."""
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'c2f_jax' has no attribute {name!r}")
