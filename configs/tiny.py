"""A seconds-long run of both stages on the numpy synthetic world (for tests and smoke checks).

python train.py --config=configs/tiny.py --workdir=/tmp/c2f_tiny
"""

from configs import default


def get_config():
    c = default.get_config()
    c.model = "tiny"
    c.data.train = "synthetic:0:40,synthetic:1:40"
    c.data.val = "synthetic:2:120"
    c.data.stride = c.data.val_stride = 1
    for stage in (c.stage1, c.stage2):
        stage.steps = 6
        stage.batch_size = 2
        stage.warmup = 2
        stage.log_every = 1
        stage.eval_every = 3
        stage.ckpt_every = 3
    c.stage1.val_pairs = 8
    c.stage2.mine_every = 3
    c.stage2.mine_after = 3
    c.stage2.revisit_gap = 5
    return c
