"""Stage 2's training data: triplet batches of frozen-encoder features (cached on disk) or of
augmented BEV grids (when the encoder trains too), and the descriptors mining and validation
need."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from c2f_jax.training import evaluate
from c2f_jax.training.cache import ScanSet
from c2f_jax.training.data import AugmentConfig, random_view, step_rng
from c2f_jax.training.run_config import augment_config


def feature_cache(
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


class FeatureTriplets:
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
                turned[name] = feature_cache(
                    net,
                    params,
                    scans,
                    folder / f"features_{name}_turned{self.query_turns}.npy",
                    1,
                    model.voxel,
                    augment_config(config),
                    config.seed,
                    turns=self.query_turns,
                )[0]
        self.query_feats = np.array(turned["train"]) if turned else None
        self.val_turned = turned.get("val")
        self.feats = np.array(
            feature_cache(
                net,
                params,
                train,
                folder / "features_train.npy",
                c.feature_views,
                model.voxel,
                augment_config(config),
                config.seed,
            )
        )
        self.val_feats = feature_cache(
            net,
            params,
            val,
            folder / "features_val.npy",
            1,
            model.voxel,
            augment_config(config),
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


class BevTriplets:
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
