"""Default training config: the ``small`` model on the simulator's training split.

    python train.py --config=configs/default.py --workdir=.cache/runs/default

Stage 1 trains the encoder + overlap head on scan pairs (weighted BCE on per-cell overlap maps),
stage 2 the descriptor head on frozen-encoder features (lazy triplet). Training worlds and
trajectories are disjoint from the evaluation split (KITTI 00/02/05/06/07, seeds < 1000): three
procedural multi-visit routes and the KITTI trajectories 01, 03, 04 and 09, each driven three
times (``+revisit``: as recorded, back on the opposite lane, forward again) so that they hold
same-direction and reverse revisits. Validation: a held-out procedural route and KITTI 10,
also driven three times, in worlds of their own.
"""

import ml_collections

# the sources the second session's encoder and overlap head were trained on (see TRAINING.md)
SESSION2_TRAIN_SOURCES = ",".join(
    ["sim:proc1000:1000", "sim:proc1001:1001", "sim:proc1002:1002"]
    + [f"sim:{seq}:{1010 + i}" for i, seq in enumerate(("01", "03", "04", "09", "10"))]
)
# six more procedural routes (street grids: crossings and revisits both ways), seventh session
MORE_PROCEDURAL_SOURCES = ",".join(f"sim:proc{seed}:{seed}" for seed in range(1003, 1009))


def world_sources(grid_seeds: range, drive_seed: int) -> str:
    """Street grids of the given seeds and the four KITTI training drives (three passes each)
    in worlds ``drive_seed`` .. ``drive_seed + 3``."""
    return ",".join(
        [f"sim:proc{seed}:{seed}" for seed in grid_seeds]
        + [f"sim:{seq}+revisit:{drive_seed + i}" for i, seq in enumerate(("01", "03", "04", "09"))]
    )


TRAIN_SOURCES = world_sources(range(1000, 1003), 1020)
# eight more street grids and the four KITTI drives again in worlds of their own, fifteenth session
MORE_WORLD_SOURCES = world_sources(range(1009, 1017), 1030)
# twelve more grids and the drives in four more worlds, sixteenth session
SIXTEENTH_WORLD_SOURCES = world_sources(range(1017, 1029), 1040)
# sixteen more grids and the drives in four more worlds, eighteenth session: a descriptor trained
# with them is measured in TRAINING.md (``--config=configs/small.py:eighteenth``), not shipped
EIGHTEENTH_WORLD_SOURCES = world_sources(range(1050, 1066), 1070)
VAL_SOURCES = "sim:proc1900:1900,sim:10+revisit:1910"


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.model = "small"
    # changes to the preset, "section.field=value,...", e.g. "descriptor.distance_bins=16"
    c.model_changes = ""
    c.seed = 0
    c.stages = "1,2"
    c.init_from = ""  # pretrained name or folder to start from (instead of a fresh init)
    # a head whose config differs from init_from's keeps the parameters of the same path and
    # shape (the rest start fresh) instead of starting fresh whole
    c.init_keep_matching = False
    # heads that start fresh although init_from has weights for them, e.g. "descriptor"
    c.init_fresh = ""
    c.export_dir = ""  # where each stage's best weights are exported (load_pretrained layout)
    c.export_dtype = "float16"  # storage dtype of exported weights ("" keeps float32)

    c.data = ml_collections.ConfigDict()
    c.data.sensor = "hdl64"
    c.data.train = TRAIN_SOURCES
    c.data.val = VAL_SOURCES
    c.data.stride = 5  # keep every 5th scan of each source (~4.5 m apart on procedural routes)
    c.data.limit = 0  # at most this many cached scans per source (0: all)
    c.data.val_stride = 10
    c.data.val_limit = 0
    c.data.cache_dir = ""  # default: c2f_jax.paths.cache_dir() / "training"
    c.data.workers = 0  # processes rendering the missing caches at once (0: one per core)

    c.augment = ml_collections.ConfigDict()
    c.augment.yaw_prob = 0.8
    c.augment.sector_prob = 0.3
    c.augment.sector_deg = (30.0, 90.0)
    c.augment.samples_per_voxel = 2

    c.stage1 = ml_collections.ConfigDict()
    c.stage1.steps = 2000
    c.stage1.batch_size = 4  # pairs
    c.stage1.lr = 1e-3
    c.stage1.warmup = 50
    c.stage1.weight_decay = 1e-4
    c.stage1.clip = 1.0
    c.stage1.max_distance = 60.0
    c.stage1.far_fraction = 0.2  # share of pairs with no overlap at all (all-negative maps)
    c.stage1.radius = 1  # cells
    c.stage1.per_sample_weights = False  # positive fraction p per map instead of per batch
    c.stage1.pair_weight = 2.0  # weight of the pair-level BCE of tau (0: per-cell loss only)
    c.stage1.loader_threads = 1  # threads building batches ahead (re-voxelizing augmentation)
    c.stage1.val_pairs = 48
    c.stage1.log_every = 5
    c.stage1.eval_every = 100
    c.stage1.ckpt_every = 50
    c.stage1.keep = 2
    c.stage1.time_budget_min = 0.0  # > 0: stop the stage (checkpointed) after this many minutes

    c.stage2 = ml_collections.ConfigDict()
    c.stage2.steps = 1500
    c.stage2.batch_size = 4  # queries (each with 2 positives and 10 negatives)
    c.stage2.lr = 5e-4
    c.stage2.warmup = 50
    c.stage2.weight_decay = 1e-4
    c.stage2.clip = 1.0
    c.stage2.margin = 0.3
    c.stage2.pos_radius = 10.0
    c.stage2.neg_radius = 50.0
    c.stage2.positives = 2
    c.stage2.negatives = 10
    c.stage2.positive = "hardest"  # or "best"
    c.stage2.reduce_negatives = "max"  # lazy triplet; "sum" for the sum-over-negatives variant
    c.stage2.revisit_gap = 50  # source frames: a positive farther in time is a true revisit
    c.stage2.hard_fraction = 0.5
    c.stage2.mine_pool = 50
    # True: positives drawn among the farther half of the query's, in the mining cache's
    # descriptor space (TripletSampler); False: uniform
    c.stage2.hard_positives = False
    c.stage2.mine_every = 50
    c.stage2.mine_after = 50
    # True: train encoder + descriptor on augmented BEV grids (no feature cache)
    c.stage2.train_encoder = False
    # negatives from the other places of the batch (batch_size = places, 2 positives each)
    c.stage2.in_batch = False
    # with train_encoder (not in_batch): negatives also back-propagate into the encoder
    c.stage2.negative_grad = False
    c.stage2.feature_views = 1  # cached encoder views per scan (view >= 1: random yaw / occlusion)
    # > 1: the query is seen turned that many ways and its distance is the smallest over them,
    # + turn_penalty for a turned view (RecognizerConfig.select_turns); 1: the paper
    c.stage2.query_turns = 1
    c.stage2.turn_penalty = 0.05
    c.stage2.log_every = 5
    c.stage2.eval_every = 100
    c.stage2.ckpt_every = 50
    c.stage2.keep = 2
    c.stage2.time_budget_min = 0.0
    c.stage2.scan_stride = 1  # stage 2 uses every n-th cached training scan (feature cache size)

    c.stage3 = ml_collections.ConfigDict()  # overlap head alone on the final encoder (see head.py)
    c.stage3.steps = 1200
    c.stage3.batch_size = 16  # pairs
    c.stage3.lr = 1e-3
    c.stage3.warmup = 20
    c.stage3.weight_decay = 0.0
    c.stage3.clip = 1.0
    c.stage3.pair_weight = 2.0
    c.stage3.reinit = True  # start the head from a fresh init (its features changed)
    c.stage3.hard_fraction = 0.0  # share of pairs with a descriptor confusion (head.py)
    c.stage3.hard_pool = 25  # confusions per scan: its nearest descriptors of other places
    # > 0: a pair shown turned more than this many degrees from its partner is a negative
    # (head.py, sample_pairs): the head learns to need the aligned view; 0: off
    c.stage3.align_deg = 0.0
    # listwise loss on the choice among each revisit query's candidates (training/ranking.py)
    c.stage3.rank_weight = 0.0
    c.stage3.rank_temperature = 0.05
    c.stage3.rank_queries = 2  # lists per step
    c.stage3.rank_candidates = 12  # of each list's rank_pool, drawn at random with a positive
    c.stage3.rank_pool = 25
    # lists selected as RecognizerConfig.select_turns / turn_penalty select (1: the query as it is)
    c.stage3.rank_select_turns = 1
    c.stage3.rank_turn_penalty = 0.05
    # + the query seen from its sensor moved that many metres along x (RecognizerConfig.shifts),
    # approximated on cached grids by whole cells; (): none
    c.stage3.rank_shifts = ()
    # + the query turned by each of these degrees (RecognizerConfig.oblique, select_oblique),
    # re-voxelized from the cached grids' occupied cells; (): none
    c.stage3.rank_oblique = ()
    c.stage3.rank_val_queries = 150
    c.stage3.val_pairs = 96
    c.stage3.log_every = 10
    c.stage3.eval_every = 200
    c.stage3.ckpt_every = 200
    c.stage3.keep = 2
    c.stage3.time_budget_min = 0.0
    # stage 3 uses every n-th cached training scan: each one's features and one turned view stay
    # in memory (float32, 2 x 256 KiB a scan for `small`), and the listed queries' views
    c.stage3.scan_stride = 1
    return c
