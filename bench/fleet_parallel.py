"""Data-parallel train step of the real network on N devices vs one, same state and batches.

On a CPU-only machine the N devices are simulated host devices (``--devices`` sets
``--xla_force_host_platform_device_count`` before JAX starts), so this measures correctness and
sharding overhead, not speed-up; on a GPU host pass ``--devices 0`` to use the real ones.

The loss exercises encoder, descriptor and overlap head: per-cell BCE of the overlap logits
against "cell occupied in both scans" plus a triplet term on descriptors (negatives: the
batch rolled by one). Inputs are random occupancy grids; figures are step times (median),
compile time and the max parameter difference after ``--steps`` optimizer steps. (Adam
divides by sqrt(v): for parameters whose gradient is ~0, reduction-order noise flips the sign
of a full ``lr``-sized update, so compare parameters after SGD; losses agree either way.)

    nice -n 19 python bench/fleet_parallel.py --config tiny --devices 4 --batch 8 --steps 5
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", default="tiny")
    parser.add_argument(
        "--devices", type=int, default=4, help="simulated host devices; 0: use the real ones"
    )
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--optimizer", choices=("sgd", "adam"), default="sgd")
    parser.add_argument("--json", default=None)
    return parser.parse_args()


def main() -> None:
    args = parse()
    if args.devices:
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from c2f_jax.config import get_config
    from c2f_jax.model import Network
    from c2f_jax.parallel import data_mesh, init_state, make_train_step, replicate, shard_batch

    net = Network(get_config(args.config))

    def loss_fn(params, batch):
        feat_p = net.apply_encode(params, batch["bev_p"])
        feat_q = net.apply_encode(params, batch["bev_q"])
        mask_p, mask_q = net.apply_feature_mask(feat_p), net.apply_feature_mask(feat_q)
        logit_p, logit_q = net.apply_overlap_logits(params, feat_p, feat_q)
        both = (mask_p & mask_q).astype(jnp.float32)
        bce = optax.sigmoid_binary_cross_entropy(
            logit_p, both
        ) + optax.sigmoid_binary_cross_entropy(logit_q, both)
        bce = jnp.sum(bce * mask_p) / jnp.maximum(jnp.sum(mask_p), 1.0)
        desc_p = net.apply_describe_bev(params, batch["bev_p"])
        desc_q = net.apply_describe_bev(params, batch["bev_q"])
        pos = jnp.sum((desc_p - desc_q) ** 2, -1)
        neg = jnp.sum((desc_p - jnp.roll(desc_q, 1, axis=0)) ** 2, -1)
        return bce + jnp.mean(jax.nn.relu(0.5 + pos - neg))

    rng = np.random.default_rng(0)
    shape = net.config.voxel.shape

    def batch():
        p = rng.random((args.batch, *shape)) < 0.1
        q = p ^ (rng.random(p.shape) < 0.02)
        return {"bev_p": p.astype(np.uint8), "bev_q": q.astype(np.uint8)}

    batches = [batch() for _ in range(args.steps)]
    optimizer = optax.adam(1e-3) if args.optimizer == "adam" else optax.sgd(0.05, momentum=0.9)
    params0 = jax.tree.map(np.asarray, net.init(jax.random.key(0)))
    results = {}
    for name, mesh in (("1 device", None), (f"{len(jax.devices())} devices", data_mesh())):
        step = make_train_step(loss_fn, optimizer, mesh)
        state = init_state(jax.tree.map(jnp.asarray, params0), optimizer)
        state = replicate(state, mesh) if mesh is not None else state
        times, losses = [], []
        for i, b in enumerate(batches):
            t0 = time.perf_counter()
            b = shard_batch(b, mesh) if mesh is not None else b
            state, metrics = step(state, b)
            losses.append(float(metrics["loss"]))
            times.append(time.perf_counter() - t0)
            print(f"{name}: step {i} loss {losses[-1]:.5f} {times[-1]:.2f} s", file=sys.stderr)
        results[name] = {
            "first_step_s (compile)": round(times[0], 2),
            "median_step_s": round(float(np.median(times[1:])), 3) if len(times) > 1 else None,
            "losses": losses,
            "params": jax.tree.map(np.asarray, state.params),
        }
    (a, ra), (b, rb) = results.items()
    diff = max(
        float(np.max(np.abs(x - y)))
        for x, y in zip(jax.tree.leaves(ra["params"]), jax.tree.leaves(rb["params"]))
    )
    moved = max(
        float(np.max(np.abs(x - y)))
        for x, y in zip(jax.tree.leaves(params0), jax.tree.leaves(ra["params"]))
    )
    summary = {
        "config": args.config,
        "batch": args.batch,
        "steps": args.steps,
        "optimizer": args.optimizer,
        "devices": [str(d) for d in jax.devices()][:8],
        "max_param_diff": diff,
        "max_param_update": moved,
        **{name: {k: v for k, v in r.items() if k != "params"} for name, r in results.items()},
    }
    print(json.dumps(summary, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
