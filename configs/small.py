"""The shipped ``small`` model's recipe (c2f_jax/pretrained/small/).

    python train.py --config=configs/small.py --workdir=.cache/runs/small

Stage 1 (encoder + overlap head, similarity attention), stage 2 (range-encoded descriptor on
frozen features), stage 3 (overlap head re-fitted on the final encoder), on the procedural
routes and the three-pass ``+revisit`` KITTI drives. Each stage exports its best weights to
c2f_jax/pretrained/small/ when it ends. The shipped weights were made stage by stage from the
second session's encoder (``--config.stages=2`` or ``3`` with ``--config.init_from=...``); see
c2f_jax/pretrained/small/TRAINING.md for the commands, wall times and curves.
"""

from configs import default

# training sources measured but not (yet) shipped, added by name: --config=configs/small.py:<name>
EXTRA_SOURCES = {"eighteenth": default.EIGHTEENTH_WORLD_SOURCES}


def get_config(extra: str = ""):
    if extra and extra not in EXTRA_SOURCES:
        raise ValueError(
            f"configs/small.py: unknown extra sources {extra!r}; known: {sorted(EXTRA_SOURCES)}"
        )
    c = default.get_config()
    c.model = "small"
    c.export_dir = "pretrained:small"
    c.stages = "1,2,3"
    c.data.train = ",".join(
        [
            default.TRAIN_SOURCES,
            default.MORE_PROCEDURAL_SOURCES,
            default.MORE_WORLD_SOURCES,
            default.SIXTEENTH_WORLD_SOURCES,
            *([EXTRA_SOURCES[extra]] if extra else []),
        ]
    )
    c.data.val = "sim:proc1900:1900,sim:proc1901:1901,sim:10+revisit:1910"
    c.data.val_stride = 5  # 1921 scans, 788 revisit queries
    c.augment.yaw_prob = 0.3  # the overlap head learns far faster on mostly native orientations
    s1, s2 = c.stage1, c.stage2
    s1.far_fraction = 0.5  # half the pairs share no place: forces the head to use the partner
    s1.steps, s1.batch_size, s1.warmup = 1200, 4, 50
    s1.val_pairs, s1.eval_every, s1.ckpt_every = 48, 100, 50
    s1.time_budget_min = 30.0
    s2.steps, s2.batch_size, s2.warmup, s2.lr = 3000, 4, 50, 1e-3
    s2.scan_stride = 2
    s2.reduce_negatives = "sum"  # the lazy (max) form stalls at loss = margin from this init
    # each refresh of the mining cache describes all 12,096 scans (stride 2): ~30 s, so every 200
    s2.eval_every, s2.ckpt_every, s2.mine_every, s2.mine_after = 200, 200, 200, 50
    s2.time_budget_min = 26.0
    c.stage3.hard_fraction = 0.3  # pairs of a scan and a place its descriptor confuses it with
    c.stage3.rank_weight = 1.0  # + the listwise loss on the choice among the candidates
    return c
