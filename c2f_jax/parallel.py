"""Data-parallel training with ``jax.sharding``: a 1-D device mesh, batch split, params replicated.

The train step is one ``jax.jit`` over *global* arrays: the batch is sharded along its leading
axis over the mesh, parameters and optimizer state are replicated, and XLA inserts the gradient
all-reduce itself. The program is the same as on one device, so results agree to float
reduction order. Works unchanged on several hosts after ``jax.distributed.initialize()``: the
mesh spans ``jax.devices()`` of all processes and each process passes only its local share of
the batch to :func:`shard_batch`::

    mesh = data_mesh()
    step = make_train_step(loss_fn, optax.adam(1e-3), mesh)
    state = replicate(init_state(params, optimizer), mesh)
    state, metrics = step(state, shard_batch(local_batch, mesh))
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA = "data"
LossFn = Callable[[Any, Any], Any]


class TrainState(NamedTuple):
    """Everything a step updates: ``params``, ``opt_state`` and the integer ``step``."""

    params: Any
    opt_state: Any
    step: jax.Array


def init_state(params: Any, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(params, optimizer.init(params), jax.numpy.zeros((), jax.numpy.int32))


def data_mesh(devices: Sequence[jax.Device] | None = None, axis: str = DATA) -> Mesh:
    """A 1-D mesh named ``axis`` over ``devices`` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (axis,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh, axis: str = DATA) -> NamedSharding:
    """Leading axis split over ``axis``, the rest whole."""
    return NamedSharding(mesh, PartitionSpec(axis))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Put every leaf of ``tree`` on all devices of ``mesh``."""
    return jax.device_put(tree, replicated(mesh))


def shard_batch(batch: Any, mesh: Mesh, axis: str = DATA) -> Any:
    """This process's share of a batch (pytree of ``[b, ...]`` host arrays) -> global arrays
    ``[b * process_count, ...]`` sharded along the leading axis over ``mesh``."""
    sharding = batch_sharding(mesh, axis)
    local_devices = len(sharding.addressable_devices)

    def put(x):
        x = np.asarray(x)
        if x.ndim == 0 or x.shape[0] % local_devices:
            raise ValueError(
                f"shard_batch: every batch leaf needs a leading axis divisible by the {local_devices} "
                f"local devices of the mesh, got shape {x.shape}"
            )
        return jax.make_array_from_process_local_data(sharding, x)

    return jax.tree.map(put, batch)


def make_train_step(
    loss_fn: LossFn,
    optimizer: optax.GradientTransformation,
    mesh: Mesh | None = None,
    axis: str = DATA,
    has_aux: bool = False,
    donate: bool = True,
) -> Callable[[TrainState, Any], tuple[TrainState, dict[str, jax.Array]]]:
    """Jitted ``step(state, batch) -> (state, metrics)`` for ``loss_fn(params, batch)``.

    ``loss_fn`` returns the scalar loss averaged over the batch (or ``(loss, aux dict)`` with
    ``has_aux``). With ``mesh``, the state is replicated and the batch sharded over ``axis``
    (pass a batch from :func:`shard_batch`); without, a plain one-device jit (the reference).
    ``metrics``: ``loss``, ``grad_norm`` and the aux entries.
    """

    def step(state: TrainState, batch: Any):
        grad_fn = jax.value_and_grad(loss_fn, has_aux=has_aux)
        value, grads = grad_fn(state.params, batch)
        loss, aux = value if has_aux else (value, {})
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), **aux}
        return TrainState(params, opt_state, state.step + 1), metrics

    donate_argnums = (0,) if donate else ()
    if mesh is None:
        return jax.jit(step, donate_argnums=donate_argnums)
    rep = replicated(mesh)
    return jax.jit(
        step,
        in_shardings=(rep, batch_sharding(mesh, axis)),
        out_shardings=(rep, rep),
        donate_argnums=donate_argnums,
    )
