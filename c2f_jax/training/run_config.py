"""A run's recorded config (``config.json`` in its workdir) and the scan sets it names."""

from __future__ import annotations

import ast
import dataclasses
import json
import re
from pathlib import Path

import ml_collections

from c2f_jax.config import ModelConfig, get_config
from c2f_jax.training import checkpointing as ckpt_lib
from c2f_jax.training.cache import ScanSet, build_caches, load_scan_set, parse_sources
from c2f_jax.training.data import AugmentConfig

CONFIG_FILE = "config.json"
_NEXT_CHANGE = re.compile(r",(?=\s*\w+\.\w+\s*=)")


def model_config(config: ml_collections.ConfigDict) -> ModelConfig:
    """The preset ``config.model`` with ``config.model_changes`` applied."""
    return with_changes(get_config(config.model), config.get("model_changes", ""))


def with_changes(model: ModelConfig, changes: str) -> ModelConfig:
    """``model`` with ``"section.field=value,..."`` applied (values as Python literals, tuples
    too: a comma starts a new change only before ``section.field=``)."""
    for item in filter(None, (part.strip() for part in _NEXT_CHANGE.split(changes))):
        name, _, text = item.partition("=")
        section, _, field = name.strip().partition(".")
        part = getattr(model, section, None)
        if not dataclasses.is_dataclass(part) or field not in {
            f.name for f in dataclasses.fields(part)
        }:
            raise ValueError(f"model_changes: {name.strip()!r} is not a field of the model config")
        try:
            value = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            raise ValueError(f"model_changes: {item!r}: {text!r} is not a literal") from None
        model = model.replace(**{section: dataclasses.replace(part, **{field: value})})
    return model


def num_pools(model: ModelConfig) -> int:
    return sum(1 for pool, _, _ in model.encoder.blocks if pool)


def record_config(config: ml_collections.ConfigDict, workdir: Path) -> None:
    """Write ``config.json``, or check that the model of an existing one matches ``config``."""
    path = workdir / CONFIG_FILE
    model = ckpt_lib.model_config_to_dict(model_config(config))
    if path.exists():
        stored = json.loads(path.read_text()).get("model")
        if stored != json.loads(json.dumps(model)):
            diff = sorted(
                k for k in set(stored or {}) | set(model) if (stored or {}).get(k) != model.get(k)
            )
            raise ckpt_lib.CheckpointMismatchError(
                f"{path}: the workdir was trained with a different model (fields {diff} differ); "
                f"use a new --workdir or the stored config (run with --workdir alone)"
            )
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"config": config.to_dict(), "model": model}, indent=2))
    tmp.replace(path)


def load_recorded_config(workdir: str | Path) -> ml_collections.ConfigDict:
    """The config a workdir was started with (to resume with ``--workdir`` alone)."""
    path = Path(workdir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path}: no recorded config; pass --config to start a new run")
    return ml_collections.ConfigDict(json.loads(path.read_text())["config"])


def augment_config(config) -> AugmentConfig:
    a = config.augment
    return AugmentConfig(a.yaw_prob, a.sector_prob, tuple(a.sector_deg), a.samples_per_voxel)


def load_sets(config, model: ModelConfig) -> tuple[ScanSet, ScanSet]:
    d = config.data
    root = Path(d.cache_dir) if d.cache_dir else None
    jobs = [(spec, d.stride, d.limit) for spec in parse_sources(d.train)]
    jobs += [(spec, d.val_stride, d.val_limit) for spec in parse_sources(d.val)]
    build_caches(jobs, model.voxel, d.sensor, root, int(d.get("workers", 0)))
    train = load_scan_set(parse_sources(d.train), model.voxel, d.sensor, d.stride, d.limit, root)
    val = load_scan_set(
        parse_sources(d.val), model.voxel, d.sensor, d.val_stride, d.val_limit, root
    )
    return train, val
