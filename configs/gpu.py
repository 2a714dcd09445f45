"""The ``small`` recipe from scratch, sized for one call of about nine minutes on a GPU machine.

    bash bench/device_train.sh        # on the lent machine: renders, trains, exports to $OUT

Stage 1 sees 16 pairs a step for up to 3000 steps (48,000 pairs, five times the 9,200 the
shipped encoder saw to its exported steps), stage 2 and 3 the shipped recipes
(configs/small.py) with larger batches; each stage stops at its time budget, checkpointed, and
exports its best weights. Every cache is rendered first, one process per core.
"""

from configs import small


def get_config():
    c = small.get_config()
    c.export_dir = ""  # set on the command line (bench/device_train.sh: $OUT/export)
    c.stages = "1,2,3"
    s1, s2, s3 = c.stage1, c.stage2, c.stage3
    s1.steps, s1.batch_size, s1.warmup, s1.lr = 3000, 16, 100, 1e-3
    s1.loader_threads = 12
    s1.val_pairs, s1.eval_every, s1.ckpt_every, s1.log_every = 96, 250, 250, 25
    s1.time_budget_min = 2.0
    s2.steps, s2.batch_size, s2.warmup = 4000, 16, 100
    s2.eval_every = s2.ckpt_every = s2.mine_every = 400
    s2.log_every = 25
    s2.time_budget_min = 1.5
    # the shipped head's recipe (TRAINING.md, twelfth session): lists as the pipeline selects
    s3.steps, s3.batch_size = 1000, 16
    s3.rank_select_turns, s3.rank_turn_penalty, s3.rank_shifts = 4, 0.05, (-4.0, 4.0)
    s3.eval_every = s3.ckpt_every = 200
    s3.time_budget_min = 1.0
    return c
