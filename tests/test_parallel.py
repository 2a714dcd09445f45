"""Data-parallel train step: 4 simulated CPU devices give the one-device parameters."""

import json
import os
import subprocess
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from c2f_jax.parallel import data_mesh, init_state, make_train_step, replicate, shard_batch


class TinyNet(nn.Module):
    """Conv + dense regressor on ``[B, 8, 8, 2]`` grids."""

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Conv(8, (3, 3))(x))
        x = jnp.mean(x, axis=(1, 2))
        return nn.Dense(3)(x)


def loss_fn(params, batch):
    pred = TinyNet().apply({"params": params}, batch["x"])
    loss = jnp.mean((pred - batch["y"]) ** 2)
    return loss, {"mae": jnp.mean(jnp.abs(pred - batch["y"]))}


def batches(n_steps, size=8, seed=0):
    rng = np.random.default_rng(seed)
    return [
        {
            "x": rng.standard_normal((size, 8, 8, 2), dtype=np.float32),
            "y": rng.standard_normal((size, 3), dtype=np.float32),
        }
        for _ in range(n_steps)
    ]


def run(mesh, n_steps=3):
    """Params and losses after ``n_steps`` SGD-momentum steps from a fixed init (mesh None: one device)."""
    params = TinyNet().init(jax.random.key(0), jnp.zeros((1, 8, 8, 2)))["params"]
    init = jax.tree.map(np.asarray, params)
    optimizer = optax.sgd(0.1, momentum=0.9)
    step = make_train_step(loss_fn, optimizer, mesh, has_aux=True)
    state = init_state(params, optimizer)
    losses, layout = [], None
    if mesh is not None:
        state = replicate(state, mesh)
    for batch in batches(n_steps):
        if mesh is not None:
            batch = shard_batch(batch, mesh)
            layout = {
                "batch_devices": len(batch["x"].sharding.device_set),
                "shard_rows": sorted({s.data.shape[0] for s in batch["x"].addressable_shards}),
            }
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    leaf = jax.tree.leaves(state.params)[0]
    layout = layout or {}
    layout["param_devices"] = len(leaf.sharding.device_set)
    layout["param_replicated"] = bool(leaf.sharding.is_fully_replicated)
    layout["moved"] = max(
        float(np.max(np.abs(a - np.asarray(b))))
        for a, b in zip(jax.tree.leaves(init), jax.tree.leaves(state.params))
    )
    return jax.tree.map(np.asarray, state.params), losses, int(state.step), layout


CHILD = """
import json, sys
import jax
import numpy as np
sys.path.insert(0, {root!r})
from tests.test_parallel import run
from c2f_jax.parallel import data_mesh, shard_batch
assert len(jax.devices()) == 4, jax.devices()
ref, ref_losses, _, _ = run(None)
got, losses, steps, layout = run(data_mesh())
diff = max(float(np.max(np.abs(a - b))) for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got)))
scale = max(float(np.max(np.abs(a))) for a in jax.tree.leaves(ref))
try:
    shard_batch({{"x": np.zeros((6, 2))}}, data_mesh())
    bad = None
except ValueError as err:
    bad = str(err)
print(json.dumps(dict(diff=diff, scale=scale, losses=losses, ref_losses=ref_losses, steps=steps, bad=bad, **layout)))
"""


def test_sharded_step_equals_single_device_on_4_host_devices():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(
        os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"
    )
    out = subprocess.run(
        [sys.executable, "-c", CHILD.format(root=root)],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["batch_devices"] == 4 and result["shard_rows"] == [2]
    assert result["param_devices"] == 4 and result["param_replicated"]
    assert result["steps"] == 3
    assert result["diff"] <= 1e-5 * max(1.0, result["scale"]), result
    np.testing.assert_allclose(result["losses"], result["ref_losses"], rtol=1e-5)
    assert result["moved"] > 1e-2
    assert "divisible by the 4 local devices" in result["bad"]


def test_one_device_mesh_matches_plain_jit():
    ref, ref_losses, _, _ = run(None, n_steps=2)
    got, losses, steps, layout = run(data_mesh(jax.devices()[:1]), n_steps=2)
    assert steps == 2 and layout["param_replicated"]
    np.testing.assert_allclose(losses, ref_losses, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_shard_batch_rejects_scalars():
    with pytest.raises(ValueError, match="leading axis"):
        shard_batch({"x": np.float32(1.0)}, data_mesh(jax.devices()[:1]))
