"""The machinery every training stage shares: the step loop with its progress bar, metrics,
validation and checkpoints (:func:`fit`), train-state templates, and the export of a stage's
best weights."""

from __future__ import annotations

import collections
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from c2f_jax.config import ModelConfig
from c2f_jax.model import Network
from c2f_jax.training import checkpointing as ckpt_lib
from c2f_jax.training import steps
from c2f_jax.training.metrics_log import MetricsLog


class Prefetch:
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


def check_finite(value: float, stage: int, step: int, workdir: Path) -> None:
    if not np.isfinite(value):
        raise FloatingPointError(
            f"stage {stage}, step {step}: loss is {value}; the last good checkpoint is in {workdir}/stage{stage}/latest"
        )


def fit(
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
    feed = Prefetch(next_batch, start, total, prefetch) if prefetch > 0 else None
    bar = tqdm(total=total, initial=start, desc=f"stage {stage}", unit="step", dynamic_ncols=True)
    tic, window = time.perf_counter(), []
    deadline = time.time() + 60 * cfg.time_budget_min if cfg.time_budget_min > 0 else None
    for step in range(start, total):
        if on_step is not None:
            on_step(step, state)
        batch = feed.get()[1] if feed else next_batch(step)
        state, out = step_fn(state, batch)
        loss = float(out["loss"])
        check_finite(loss, stage, step, workdir)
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


def abstract_shapes(tree: Any) -> Any:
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


def restore_or_init(ckpt: ckpt_lib.Checkpointer, fresh: dict) -> dict:
    if ckpt.latest_step() is None:
        return fresh
    return ckpt.restore(abstract_shapes(fresh))


def stage_result(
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
    return best_params(ckpt, abstract), summary


def best_params(ckpt: ckpt_lib.Checkpointer, abstract: dict) -> dict:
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


def export_best(config, model: ModelConfig, params: dict, meta: dict) -> None:
    target = export_path(config.export_dir)
    if target is not None:
        meta = {**meta, "config": config.to_dict()}
        ckpt_lib.export_pretrained(
            target, model, params, meta, config.get("export_dtype", "float16") or None
        )
