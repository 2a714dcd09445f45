"""Stage 1b: retrain the overlap head alone on frozen encoder features, with similarity attention.

    python -m c2f_jax.training.head --init small --export pretrained:small --steps 1200

The encoder (and descriptor) of ``--init`` are kept; the overlap head is re-initialised with
``OverlapConfig.similarity_temperature`` set, and trained on pairs of the simulator's training
split (weighted per-cell BCE on both maps + a pair-level BCE on tau). Encoder features are
computed once, so a step costs only the head (~0.1-0.2 s for 16 pairs on 2 CPU cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from c2f_jax.model import Network
from c2f_jax.overlap import overlap_score
from c2f_jax.training import checkpointing
from c2f_jax.training.cache import load_scan_set
from c2f_jax.training.loop import export_path
from c2f_jax.training.losses import pair_score_bce, weighted_bce
from c2f_jax.training.supervision import overlap_ground_truth, planar_relative_pose

TRAIN = ("sim:proc1000:1000", "sim:proc1001:1001", "sim:proc1002:1002")
VAL = ("sim:proc1900:1900",)


def encode_set(net: Network, params, scans, batch: int = 32):
    """Features ``[N, h, w, C]``, masks ``[N, h, w]`` of a :class:`ScanSet`."""
    feats, masks = [], []
    for start in range(0, len(scans), batch):
        bev = jnp.asarray(scans.bev(np.arange(start, min(start + batch, len(scans)))))
        feats.append(np.asarray(net.encode(params, bev)))
        masks.append(np.asarray(net.feature_mask(bev)))
    return np.concatenate(feats), np.concatenate(masks)


def sample_pairs(scans, masks, voxel, rng: np.random.Generator, n: int):
    """``n`` pairs: 40 % within 10 m (other scans), 30 % within 60 m, 30 % farther than 80 m."""
    out = []
    while len(out) < n:
        i = int(rng.integers(len(scans)))
        same = scans.seq == scans.seq[i]
        d = np.where(same, np.linalg.norm(scans.positions - scans.positions[i], axis=1), np.inf)
        r = rng.random()
        if r < 0.4:
            cand = np.flatnonzero((d < 10) & (np.arange(len(d)) != i))
        elif r < 0.7:
            cand = np.flatnonzero(d < 60)
        else:
            cand = np.flatnonzero((d > 80) | ~same)
        if len(cand) == 0:
            continue
        j = int(rng.choice(cand))
        rel = planar_relative_pose(scans.poses[i], scans.poses[j])
        gp, gq = overlap_ground_truth(masks[i], masks[j], rel, voxel)
        out.append((i, j, gp, gq, d[j]))
    cols = list(zip(*out))
    return (
        np.array(cols[0]),
        np.array(cols[1]),
        np.stack(cols[2]),
        np.stack(cols[3]),
        np.array(cols[4]),
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init", default="small", help="pretrained name or folder to start from")
    parser.add_argument(
        "--export", default=None, help="where to write the result (load_pretrained layout)"
    )
    parser.add_argument("--temperature", type=float, default=20.0)
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--pair_weight", type=float, default=2.0)
    parser.add_argument("--limit", type=int, default=300, help="scans per training source")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    config, params = checkpointing.load_pretrained(args.init)
    overlap_cfg = dataclasses.replace(config.overlap, similarity_temperature=args.temperature)
    config = dataclasses.replace(config, overlap=overlap_cfg)
    net = Network(config)
    params = {**params, "overlap": net.init(jax.random.key(args.seed))["overlap"]}
    train = load_scan_set(list(TRAIN), config.voxel, stride=5, limit=args.limit)
    val = load_scan_set(list(VAL), config.voxel, stride=5, limit=args.limit // 2)
    tic = time.time()
    f_tr, m_tr = encode_set(net, params, train)
    f_va, m_va = encode_set(net, params, val)
    print(f"encoded {len(train)} + {len(val)} scans in {time.time() - tic:.0f} s")

    def loss_fn(head, fp, fq, mp, mq, gp, gq):
        full = {**params, "overlap": head}
        lp, lq = net.apply_overlap_logits(full, fp, fq, mp, mq)
        tau = overlap_score(jax.nn.sigmoid(lp), jax.nn.sigmoid(lq), mp, mq)
        cells = weighted_bce(lp, gp, mp) + weighted_bce(lq, gq, mq)
        return cells + args.pair_weight * pair_score_bce(tau, gp, gq, mp, mq)

    tx = optax.adam(args.lr)
    head, opt = params["overlap"], tx.init(params["overlap"])

    @jax.jit
    def step(head, opt, *batch):
        loss, grads = jax.value_and_grad(loss_fn)(head, *batch)
        updates, opt = tx.update(grads, opt, head)
        return optax.apply_updates(head, updates), opt, loss

    @jax.jit
    def scores(head, fp, fq, mp, mq):
        lp, lq = net.apply_overlap_logits({**params, "overlap": head}, fp, fq, mp, mq)
        return overlap_score(jax.nn.sigmoid(lp), jax.nn.sigmoid(lq), mp, mq)

    vi, vj, _, _, vd = sample_pairs(val, m_va, config.voxel, np.random.default_rng(99), 96)

    def validate() -> dict:
        tau = np.asarray(scores(head, f_va[vi], f_va[vj], m_va[vi], m_va[vj]))
        near, far = tau[vd < 10], tau[vd > 80]
        return {
            "tau_near": float(near.mean()),
            "tau_far": float(far.mean()),
            "auc": float(np.mean(near[:, None] > far[None, :])),
        }

    rng = np.random.default_rng(args.seed)
    history = [{"step": 0, **validate()}]
    bar = tqdm(range(1, args.steps + 1), desc="overlap head", unit="step")
    for s in bar:
        i, j, gp, gq, _ = sample_pairs(train, m_tr, config.voxel, rng, args.batch)
        head, opt, loss = step(head, opt, f_tr[i], f_tr[j], m_tr[i], m_tr[j], gp, gq)
        if not np.isfinite(float(loss)):
            raise FloatingPointError(f"overlap head loss is {float(loss)} at step {s}")
        bar.set_postfix(loss=f"{float(loss):.3f}")
        if s % 250 == 0 or s == args.steps:
            history.append({"step": s, "loss": float(loss), **validate()})
            print(history[-1])
    wall = time.time() - tic
    if args.export:
        target = export_path(args.export)
        meta = {"stage": "1b overlap head", "args": vars(args), "history": history, "wall_s": wall}
        checkpointing.export_pretrained(
            target, config, {**params, "overlap": head}, meta, "float16"
        )
        print(f"exported to {target}")


if __name__ == "__main__":
    main()
