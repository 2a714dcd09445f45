"""``train_and_evaluate(config, workdir)``: stage 1 (encoder + overlap head), stage 2 (descriptor,
optionally with the encoder), stage 3 (the overlap head alone on the final encoder).

Workdir layout::

    config.json               resolved config + model config (checked on resume)
    metrics.jsonl, curves.png
    stage1/{latest,best}/     orbax checkpoints, best.json
    stage2/{latest,best}/ ... features_{train,val}.npy (frozen-encoder feature caches)
    stage3/{latest,best}/
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import ml_collections

from c2f_jax.config import ModelConfig
from c2f_jax.model import Network
from c2f_jax.training import checkpointing as ckpt_lib
from c2f_jax.training import evaluate, steps
from c2f_jax.training.cache import ScanSet
from c2f_jax.training.data import PairSampler, PlaceSampler, TripletSampler
from c2f_jax.training.fitting import (
    abstract_shapes,
    best_params,
    export_best,
    export_path,
    fit,
    restore_or_init,
    stage_result,
    state_template,
    trainable,
)
from c2f_jax.training.head import run_stage3
from c2f_jax.training.metrics_log import MetricsLog, plot_curves
from c2f_jax.training.run_config import (
    augment_config,
    load_recorded_config,
    load_sets,
    model_config,
    num_pools,
    record_config,
)
from c2f_jax.training.triplet_data import BevTriplets, FeatureTriplets


def run_stage1(
    config, model, net, params, train: ScanSet, val: ScanSet, workdir: Path, log: MetricsLog
) -> tuple[dict, dict]:
    c = config.stage1
    tx = steps.make_optimizer(c.lr, c.steps, c.warmup, c.weight_decay, c.clip)
    fresh = steps.init_state(params, tx, trainable(config, 1), config.seed)
    sampler = PairSampler(
        train,
        model.voxel,
        num_pools(model),
        c.max_distance,
        c.far_fraction,
        radius=c.radius,
        augment=augment_config(config),
    )
    val_sampler = PairSampler(
        val, model.voxel, num_pools(model), c.max_distance, c.far_fraction, radius=c.radius
    )
    val_pairs = val_sampler.fixed_pairs(config.seed, c.val_pairs)
    tic = time.time()
    with ckpt_lib.Checkpointer(workdir / "stage1", max_to_keep=c.keep) as ckpt:
        abstract = abstract_shapes(fresh)
        state = restore_or_init(ckpt, fresh)
        state = fit(
            1,
            c,
            state,
            steps.make_stage1_step(net, tx, c.per_sample_weights, c.get("pair_weight", 0.0)),
            lambda s: sampler.batch(config.seed, s, c.batch_size),
            lambda st: evaluate.overlap_validation(net, st["params"], val_sampler, val_pairs),
            "iou",
            ckpt,
            log,
            workdir,
            c.batch_size,
            prefetch=max(1, int(c.get("loader_threads", 1))),
        )
        best, summary = stage_result(ckpt, abstract, 1, "iou", tic)
    export_best(config, model, best, summary)
    return best, summary


def run_stage2(
    config, model, net, params, train: ScanSet, val: ScanSet, workdir: Path, log: MetricsLog
) -> tuple[dict, dict]:
    c = config.stage2
    if c.ckpt_every % c.mine_every:
        raise ValueError(
            f"stage2.ckpt_every ({c.ckpt_every}) must be a multiple of stage2.mine_every ({c.mine_every}) for exact resumes"
        )
    tx = steps.make_optimizer(c.lr, c.steps, c.warmup, c.weight_decay, c.clip)
    end_to_end = bool(c.get("train_encoder", False))
    fresh = steps.init_state(params, tx, trainable(config, 2), config.seed + 2)
    folder = workdir / "stage2"
    folder.mkdir(parents=True, exist_ok=True)
    tic = time.time()
    train = train.every(c.scan_stride)
    if end_to_end:
        data = BevTriplets(net, train, val, model.voxel, augment_config(config), config.seed)
    else:
        data = FeatureTriplets(net, params, train, val, folder, config)
    in_batch = bool(c.get("in_batch", False))
    hard_positives = bool(c.get("hard_positives", False))
    mining = c.hard_fraction > 0 or hard_positives
    sampler = (PlaceSampler if in_batch else TripletSampler)(
        train,
        c.pos_radius,
        c.neg_radius,
        c.positives,
        c.negatives,
        revisit_gap=c.revisit_gap,
        hard_fraction=c.hard_fraction,
        mine_pool=c.mine_pool,
        hard_positives=hard_positives,
    )

    def mine(step: int, state: dict) -> None:
        if mining and step % c.mine_every == 0 and step >= c.mine_after:
            sampler.set_descriptors(data.train_descriptors(state["params"]))

    def next_batch(step: int):
        if in_batch:
            idx, negative = sampler.batch(config.seed, step, c.batch_size)
            return {"grids": data.batch(idx, step), "negative": negative}
        return data.batch(sampler.batch(config.seed, step, c.batch_size), step)

    turned = not end_to_end and data.query_turns > 1
    if turned and in_batch:
        raise ValueError(
            "stage2.query_turns > 1 works with the sampled triplets: set stage2.in_batch=False"
        )
    turn_penalty = data.turn_penalty if turned else None

    def validate(state: dict) -> dict:
        desc = data.val_descriptors(state["params"])
        recall = functools.partial(evaluate.recall_at_1, scans=val, radius=c.pos_radius)
        if not turned:
            return {"recall1": recall(desc)}
        return {
            "recall1": recall(desc, turn_penalty=turn_penalty),
            "recall1_plain": recall(desc[:, 0]),
        }

    with ckpt_lib.Checkpointer(folder, max_to_keep=c.keep) as ckpt:
        abstract = abstract_shapes(fresh)
        state = restore_or_init(ckpt, fresh)
        step_fn = steps.make_stage2_step(
            net,
            tx,
            c.positives,
            c.margin,
            c.reduce_negatives,
            c.positive,
            train_encoder=end_to_end,
            negative_grad=bool(c.get("negative_grad", False)),
            in_batch_negatives=c.negatives if in_batch else 0,
            turn_penalty=turn_penalty,
        )
        state = fit(
            2,
            c,
            state,
            step_fn,
            next_batch,
            validate,
            "recall1",
            ckpt,
            log,
            workdir,
            c.batch_size,
            on_step=mine,
            prefetch=int(end_to_end or in_batch),
        )
        best, summary = stage_result(ckpt, abstract, 2, "recall1", tic)
    export_best(config, model, best, summary)
    return best, summary


STAGE_RUNNERS = {1: run_stage1, 2: run_stage2, 3: run_stage3}

# the heads a stage trains from scratch when ``init_from`` weights have another config for them
_HEAD_STAGES = {"descriptor": {2}, "overlap": {1, 3}}


def configured_stages(config) -> set[int]:
    """The stages ``config.stages`` names (``"1,2,3"`` -> ``{1, 2, 3}``)."""
    return {int(s) for s in str(config.stages).split(",") if s.strip()}


def initial_params(config, model: ModelConfig, net: Network) -> dict:
    """Fresh parameters, or ``init_from``'s; a head whose config changed starts fresh (or, with
    ``init_keep_matching``, keeps the parameters of the same path and shape), and so does each
    head that ``init_fresh`` names.

    Such a head must be trained by one of the configured stages; any other difference (name
    aside) is a :class:`CheckpointMismatchError`.
    """
    if not config.init_from:
        return net.init(jax.random.PRNGKey(config.seed))
    loaded_model, params = ckpt_lib.load_pretrained(config.init_from)
    stages = configured_stages(config)
    named_fresh = {h.strip() for h in str(config.get("init_fresh", "")).split(",") if h.strip()}
    if named_fresh - set(_HEAD_STAGES):
        raise ValueError(
            f"init_fresh: {sorted(named_fresh - set(_HEAD_STAGES))} are not heads; "
            f"known: {sorted(_HEAD_STAGES)}"
        )
    params, fresh = dict(params), None
    for field in ("voxel", "encoder", "descriptor", "overlap"):
        changed = getattr(loaded_model, field) != getattr(model, field)
        if not changed and field not in named_fresh:
            continue
        if not _HEAD_STAGES.get(field, set()) & stages:
            why = (
                f"weights are for model {loaded_model.name!r} with another {field} config than "
                f"{model.name!r} asks for"
                if changed
                else f"init_fresh asks for a fresh {field}"
            )
            raise ckpt_lib.CheckpointMismatchError(
                f"{config.init_from}: {why}, and stages {sorted(stages)} do not retrain it"
            )
        fresh = net.init(jax.random.PRNGKey(config.seed)) if fresh is None else fresh
        keep = changed and config.get("init_keep_matching", False)
        params[field] = (
            _keep_matching(params.get(field, {}), fresh[field]) if keep else fresh[field]
        )
    return params


def _keep_matching(loaded, fresh):
    """``fresh`` with every leaf that ``loaded`` has at the same path, with the same shape."""
    if not isinstance(fresh, Mapping):
        same = getattr(loaded, "shape", None) == getattr(fresh, "shape", ())
        return loaded if same else fresh
    if not isinstance(loaded, Mapping):
        return fresh
    return {key: _keep_matching(loaded.get(key), value) for key, value in fresh.items()}


def export_run(
    workdir: str | Path,
    target: str | Path | None = None,
    stage: int | None = None,
    which: str = "best",
) -> Path:
    """Export a run's checkpoint (its last stage with one, or ``stage``) as pretrained weights.

    ``which`` is ``"best"`` (the best by validation) or ``"latest"`` (the last saved step, e.g.
    the end of a decayed schedule). ``target`` defaults to the run's ``export_dir``. Works while
    the run is still training.
    """
    if which not in ("best", "latest"):
        raise ValueError(f"which must be 'best' or 'latest', got {which!r}")
    workdir = Path(workdir).expanduser().resolve()
    config = load_recorded_config(workdir)
    model = model_config(config)
    for s in [stage] if stage else [3, 2, 1]:
        folder = workdir / f"stage{s}"
        if not (folder / ("best.json" if which == "best" else "latest")).exists():
            continue
        with ckpt_lib.Checkpointer(folder) as ckpt:
            best_step, best_value = ckpt.best()
            step = best_step if which == "best" else ckpt.latest_step()
            if step is None:
                continue
            template = state_template(config, model, s)
            params = ckpt.restore(template, step=step, which=which)["params"]
        out = export_path(str(target)) if target else export_path(config.export_dir)
        if out is None:
            raise ValueError(f"{workdir}: no export target given and the config has no export_dir")
        meta = {
            "stage": s,
            "exported": which,
            "step": step,
            "best_step": best_step,
            "best_value": best_value,
            "workdir": str(workdir),
            "config": config.to_dict(),
        }
        return ckpt_lib.export_pretrained(
            out, model, params, meta, config.get("export_dtype", "float16") or None
        )
    where = "best.json" if which == "best" else "latest/<step>"
    raise FileNotFoundError(f"{workdir}: no stage with a {which} checkpoint (stageN/{where})")


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | Path) -> dict[str, Any]:
    """Run the configured stages in ``workdir`` (resuming whatever is there); returns stage summaries."""
    workdir = Path(workdir).expanduser().resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    record_config(config, workdir)
    model = model_config(config)
    net = Network(model)
    train, val = load_sets(config, model)
    log = MetricsLog(workdir / "metrics.jsonl")
    params = initial_params(config, model, net)
    stages = configured_stages(config)
    results: dict[str, Any] = {"train_scans": len(train), "val_scans": len(val)}
    try:
        for stage in (1, 2, 3):
            if stage in stages:
                params, results[f"stage{stage}"] = STAGE_RUNNERS[stage](
                    config, model, net, params, train, val, workdir, log
                )
            elif (workdir / f"stage{stage}" / "best.json").exists() and max(stages) > stage:
                with ckpt_lib.Checkpointer(workdir / f"stage{stage}") as ckpt:
                    params = best_params(ckpt, state_template(config, model, stage))
    finally:
        if log.rows():
            plot_curves(log, workdir / "curves.png")
    (workdir / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return results
