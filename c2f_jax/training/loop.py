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

import collections
import functools
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np
from tqdm import tqdm

from c2f_jax.config import ModelConfig, get_config
from c2f_jax.model import Network
from c2f_jax.training import checkpointing as ckpt_lib
from c2f_jax.training import evaluate, steps
from c2f_jax.training.cache import ScanSet, build_caches, load_scan_set, parse_sources
from c2f_jax.training.data import (
    AugmentConfig,
    PairSampler,
    PlaceSampler,
    TripletSampler,
    random_view,
    step_rng,
)
from c2f_jax.training.metrics_log import MetricsLog, plot_curves

CONFIG_FILE = "config.json"


def model_config(config: ml_collections.ConfigDict) -> ModelConfig:
    return get_config(config.model)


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


def _augment(config) -> AugmentConfig:
    a = config.augment
    return AugmentConfig(a.yaw_prob, a.sector_prob, tuple(a.sector_deg), a.samples_per_voxel)


def _load_sets(config, model: ModelConfig) -> tuple[ScanSet, ScanSet]:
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


class _Prefetch:
    """Builds batches ``make(step)`` for ``range(start, stop)`` ahead of use in ``threads``
    background threads; :meth:`get` hands them out in step order. With several threads,
    ``make`` runs concurrently: stage 1's ``PairSampler.batch`` is a pure function of the step."""

    def __init__(self, make, start: int, stop: int, threads: int = 1, depth: int = 2):
        self._pool = ThreadPoolExecutor(max(1, threads), thread_name_prefix="batches")
        self._make, self._steps = make, iter(range(start, stop))
        self._pending: collections.deque = collections.deque()
        for _ in range(max(1, threads) + depth - 1):
            self._submit()

    def _submit(self) -> None:
        step = next(self._steps, None)
        if step is not None:
            self._pending.append((step, self._pool.submit(self._make, step)))

    def get(self):
        step, future = self._pending.popleft()
        self._submit()
        return step, future.result()

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


def _check_finite(value: float, stage: int, step: int, workdir: Path) -> None:
    if not np.isfinite(value):
        raise FloatingPointError(
            f"stage {stage}, step {step}: loss is {value}; the last good checkpoint is in {workdir}/stage{stage}/latest"
        )


def _fit(
    stage: int,
    cfg,
    state: dict,
    step_fn,
    next_batch,
    validate,
    best_key: str,
    ckpt: ckpt_lib.Checkpointer,
    log: MetricsLog,
    workdir: Path,
    examples_per_step: int,
    on_step=None,
    prefetch: int = 0,
) -> dict:
    """The shared loop: steps, logging, validation, periodic and best checkpoints; batches are
    built ahead in ``prefetch`` threads (0: when needed, in the loop)."""
    start, total = int(state["step"]), int(cfg.steps)
    log.truncate(stage, start)
    feed = _Prefetch(next_batch, start, total, prefetch) if prefetch > 0 else None
    bar = tqdm(total=total, initial=start, desc=f"stage {stage}", unit="step", dynamic_ncols=True)
    tic, window = time.perf_counter(), []
    deadline = time.time() + 60 * cfg.time_budget_min if cfg.time_budget_min > 0 else None
    for step in range(start, total):
        if on_step is not None:
            on_step(step, state)
        batch = feed.get()[1] if feed else next_batch(step)
        state, out = step_fn(state, batch)
        loss = float(out["loss"])
        _check_finite(loss, stage, step, workdir)
        now = time.perf_counter()
        if step > start:  # the first step includes compilation
            window.append(now - tic)
        tic = now
        recent = window[-20:]
        rate = examples_per_step * len(recent) / sum(recent) if recent else 0.0
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4f}", ex_s=f"{rate:.1f}")
        done = step + 1
        if done % cfg.log_every == 0 or done == total:
            log.write(
                stage=stage,
                step=done,
                loss=loss,
                grad_norm=float(out["grad_norm"]),
                examples_per_s=rate,
                time=time.time(),
            )
        out_of_time = deadline is not None and time.time() > deadline
        if out_of_time:
            bar.write(
                f"stage {stage}: time budget of {cfg.time_budget_min} min spent at step {done}; stopping"
            )
        if done % cfg.eval_every == 0 or done == total or out_of_time:
            val = validate(state)
            log.write(
                stage=stage, step=done, **{f"val_{k}": v for k, v in val.items()}, time=time.time()
            )
            bar.write(
                f"stage {stage} step {done}: " + ", ".join(f"{k}={v:.4f}" for k, v in val.items())
            )
            ckpt.save_best(done, state, float(val[best_key]))
        if done % cfg.ckpt_every == 0 or done == total or out_of_time:
            ckpt.save(done, state, force=True)
        if out_of_time:
            log.write(stage=stage, step=done, stopped_early=True, time=time.time())
            break
    bar.close()
    if feed is not None:
        feed.close()
    ckpt.wait()
    return state


def _abstract(tree: Any) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


def trainable(config, stage: int) -> tuple[str, ...]:
    """The networks ``stage`` trains under ``config`` (stage 2 may train the encoder too)."""
    return steps.stage_trainable(stage, bool(config[f"stage{stage}"].get("train_encoder", False)))


def state_template(config, model: ModelConfig, stage: int) -> dict:
    """Shapes and dtypes of the train state of ``stage`` (nothing allocated)."""
    c = config[f"stage{stage}"]
    tx = steps.make_optimizer(c.lr, c.steps, c.warmup, c.weight_decay, c.clip)
    params = jax.eval_shape(Network(model).init, jax.random.PRNGKey(0))
    return jax.eval_shape(lambda p: steps.init_state(p, tx, trainable(config, stage), 0), params)


def _restore_or_init(ckpt: ckpt_lib.Checkpointer, fresh: dict) -> dict:
    if ckpt.latest_step() is None:
        return fresh
    return ckpt.restore(_abstract(fresh))


def _stage_result(
    ckpt: ckpt_lib.Checkpointer, abstract: dict, stage: int, metric: str, tic: float
) -> tuple[dict, dict]:
    """The stage's best parameters and its summary record (best step, best validation value)."""
    best_step, best_value = ckpt.best()
    summary = {
        "stage": stage,
        "best_step": best_step,
        f"best_val_{metric}": best_value,
        "wall_s": time.time() - tic,
    }
    return _best_params(ckpt, abstract), summary


def _best_params(ckpt: ckpt_lib.Checkpointer, abstract: dict) -> dict:
    """Params of the best checkpoint (falling back to the latest) of a finished stage."""
    which = "best" if ckpt.best()[0] is not None else "latest"
    return ckpt.restore(abstract, which=which)["params"]


def export_path(text: str) -> Path | None:
    """``"pretrained:<name>"`` -> the package's ``pretrained/<name>``; other text is a folder."""
    if not text:
        return None
    if text.startswith("pretrained:"):
        return ckpt_lib.PRETRAINED_ROOT / text.split(":", 1)[1]
    return Path(text)


def _export(config, model: ModelConfig, params: dict, meta: dict) -> None:
    target = export_path(config.export_dir)
    if target is not None:
        meta = {**meta, "config": config.to_dict()}
        ckpt_lib.export_pretrained(
            target, model, params, meta, config.get("export_dtype", "float16") or None
        )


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
        augment=_augment(config),
    )
    val_sampler = PairSampler(
        val, model.voxel, num_pools(model), c.max_distance, c.far_fraction, radius=c.radius
    )
    val_pairs = val_sampler.fixed_pairs(config.seed, c.val_pairs)
    tic = time.time()
    with ckpt_lib.Checkpointer(workdir / "stage1", max_to_keep=c.keep) as ckpt:
        abstract = _abstract(fresh)
        state = _restore_or_init(ckpt, fresh)
        state = _fit(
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
        best, summary = _stage_result(ckpt, abstract, 1, "iou", tic)
    _export(config, model, best, summary)
    return best, summary


def _feature_cache(
    net,
    params,
    scans: ScanSet,
    path: Path,
    views: int,
    voxel,
    aug: AugmentConfig,
    seed: int,
    chunk: int = 8,
    turns: int | None = None,
) -> np.ndarray:
    """Frozen-encoder features ``[V, N, T, h, w, C]`` float16 of ``scans`` (view 0 plain, others
    augmented; ``T`` turns of each, default the descriptor's, see :meth:`Network.encode_turns`)."""
    h, w, ch = net.config.feature_shape
    turns = net.config.descriptor.turns if turns is None else turns
    meta_path = path.with_suffix(".json")
    digest = float(sum(float(np.sum(np.abs(x))) for x in jax.tree.leaves(params["encoder"])))
    meta = {"n": len(scans), "views": views, "turns": turns, "encoder_l1": digest}
    if path.exists() and meta_path.exists() and json.loads(meta_path.read_text()) == meta:
        return np.load(path, mmap_mode="r")
    out = np.lib.format.open_memmap(
        path.with_suffix(".tmp.npy"), "w+", np.float16, (views, len(scans), turns, h, w, ch)
    )
    for v in range(views):
        rng = step_rng(seed, 3, v)
        for s in tqdm(
            range(0, len(scans), chunk),
            desc=f"features {path.stem} view {v}",
            unit="batch",
            leave=False,
        ):
            bev = scans.bev(np.arange(s, min(s + chunk, len(scans))))
            if v:
                bev = np.stack([random_view(b, voxel, rng, aug)[0] for b in bev])
            feat = evaluate.padded_map(lambda b: net.encode_turns(params, b, turns), bev, chunk)
            out[v, s : s + len(bev)] = feat.astype(np.float16)
    out.flush()
    del out
    path.with_suffix(".tmp.npy").replace(path)
    meta_path.write_text(json.dumps(meta))
    return np.load(path, mmap_mode="r")


class _FeatureTriplets:
    """Stage-2 data on frozen-encoder feature caches (the paper's setting). With
    ``stage2.query_turns > 1`` also the turned views of every scan, for the queries."""

    def __init__(self, net, params, train: ScanSet, val: ScanSet, folder: Path, config):
        c, model = config.stage2, net.config
        self.net, self.seed = net, config.seed
        self.query_turns = int(c.get("query_turns", 1))
        self.turn_penalty = float(c.get("turn_penalty", 0.0))
        if self.query_turns > 1 and model.descriptor.turns > 1:
            raise ValueError(
                f"stage2.query_turns={self.query_turns}: the descriptor of config "
                f"{model.name!r} already pools {model.descriptor.turns} turned views; use 1"
            )
        turned = {}
        for name, scans in (("train", train), ("val", val)):
            if self.query_turns > 1:
                turned[name] = _feature_cache(
                    net,
                    params,
                    scans,
                    folder / f"features_{name}_turned{self.query_turns}.npy",
                    1,
                    model.voxel,
                    _augment(config),
                    config.seed,
                    turns=self.query_turns,
                )[0]
        self.query_feats = np.array(turned["train"]) if turned else None
        self.val_turned = turned.get("val")
        self.feats = np.array(
            _feature_cache(
                net,
                params,
                train,
                folder / "features_train.npy",
                c.feature_views,
                model.voxel,
                _augment(config),
                config.seed,
            )
        )
        self.val_feats = _feature_cache(
            net,
            params,
            val,
            folder / "features_val.npy",
            1,
            model.voxel,
            _augment(config),
            config.seed,
        )[0]

    def batch(self, idx: np.ndarray, step: int):
        view = step_rng(self.seed, 4, step).integers(self.feats.shape[0], size=idx.shape)
        if self.query_feats is None:
            return self.feats[view, idx]
        return {"query": self.query_feats[idx[:, 0]], "others": self.feats[view, idx][:, 1:]}

    def train_descriptors(self, params: dict) -> np.ndarray:
        return evaluate.descriptors(self.net, params, self.feats[0])

    def val_descriptors(self, params: dict) -> np.ndarray:
        """``[N, D]``, or ``[N, S, D]`` of the turned views with ``query_turns > 1``."""
        if self.val_turned is not None:
            return evaluate.view_descriptors(self.net, params, self.val_turned)
        return evaluate.descriptors(self.net, params, self.val_feats)


class _BevTriplets:
    """Stage-2 data as augmented BEV grids, for training the encoder with the descriptor."""

    def __init__(self, net, train: ScanSet, val: ScanSet, voxel, aug: AugmentConfig, seed: int):
        self.net, self.train, self.val = net, train, val
        self.voxel, self.aug, self.seed = voxel, aug, seed

    def batch(self, idx: np.ndarray, step: int) -> np.ndarray:
        rng = step_rng(self.seed, 4, step)
        bev = self.train.bev(idx.reshape(-1))
        bev = np.stack([random_view(b, self.voxel, rng, self.aug)[0] for b in bev])
        return bev.reshape(*idx.shape, *bev.shape[1:])

    def train_descriptors(self, params: dict) -> np.ndarray:
        return evaluate.bev_descriptors(self.net, params, self.train)

    def val_descriptors(self, params: dict) -> np.ndarray:
        return evaluate.bev_descriptors(self.net, params, self.val)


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
        data = _BevTriplets(net, train, val, model.voxel, _augment(config), config.seed)
    else:
        data = _FeatureTriplets(net, params, train, val, folder, config)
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
        abstract = _abstract(fresh)
        state = _restore_or_init(ckpt, fresh)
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
        state = _fit(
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
        best, summary = _stage_result(ckpt, abstract, 2, "recall1", tic)
    _export(config, model, best, summary)
    return best, summary


# the heads a stage trains from scratch when ``init_from`` weights have another config for them
_HEAD_STAGES = {"descriptor": {2}, "overlap": {1, 3}}


def configured_stages(config) -> set[int]:
    """The stages ``config.stages`` names (``"1,2,3"`` -> ``{1, 2, 3}``)."""
    return {int(s) for s in str(config.stages).split(",") if s.strip()}


def _initial_params(config, model: ModelConfig, net: Network) -> dict:
    """Fresh parameters, or ``init_from``'s; a head whose config changed starts fresh.

    That head must be trained by one of the configured stages; any other difference (name
    aside) is a :class:`CheckpointMismatchError`.
    """
    if not config.init_from:
        return net.init(jax.random.PRNGKey(config.seed))
    loaded_model, params = ckpt_lib.load_pretrained(config.init_from)
    stages = configured_stages(config)
    params, fresh = dict(params), None
    for field in ("voxel", "encoder", "descriptor", "overlap"):
        if getattr(loaded_model, field) == getattr(model, field):
            continue
        if not _HEAD_STAGES.get(field, set()) & stages:
            raise ckpt_lib.CheckpointMismatchError(
                f"{config.init_from}: weights are for model {loaded_model.name!r} with another "
                f"{field} config than {model.name!r} asks for, and stages {sorted(stages)} do not "
                "retrain it"
            )
        fresh = net.init(jax.random.PRNGKey(config.seed)) if fresh is None else fresh
        params[field] = fresh[field]
    return params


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


def _stage_runner(stage: int):
    if stage == 3:  # head.py builds on this module
        from c2f_jax.training.head import run_stage3

        return run_stage3
    return {1: run_stage1, 2: run_stage2}[stage]


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | Path) -> dict[str, Any]:
    """Run the configured stages in ``workdir`` (resuming whatever is there); returns stage summaries."""
    workdir = Path(workdir).expanduser().resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    record_config(config, workdir)
    model = model_config(config)
    net = Network(model)
    train, val = _load_sets(config, model)
    log = MetricsLog(workdir / "metrics.jsonl")
    params = _initial_params(config, model, net)
    stages = configured_stages(config)
    results: dict[str, Any] = {"train_scans": len(train), "val_scans": len(val)}
    try:
        for stage in (1, 2, 3):
            if stage in stages:
                params, results[f"stage{stage}"] = _stage_runner(stage)(
                    config, model, net, params, train, val, workdir, log
                )
            elif (workdir / f"stage{stage}" / "best.json").exists() and max(stages) > stage:
                with ckpt_lib.Checkpointer(workdir / f"stage{stage}") as ckpt:
                    params = _best_params(ckpt, state_template(config, model, stage))
    finally:
        if log.rows():
            plot_curves(log, workdir / "curves.png")
    (workdir / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return results
