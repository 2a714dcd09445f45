"""The paper's model sizes (256x256x32 BEV, 512-channel features, 1024-D descriptor).

    python train.py --config=configs/paper.py --workdir=.cache/runs/paper

Slow on CPU (seconds per step); use a GPU for a full run. A short CPU check:
    python train.py --config=configs/paper.py --workdir=.cache/runs/paper_short \
        --config.stage1.steps=40 --config.stages=1
"""

from configs import default


def get_config():
    c = default.get_config()
    c.model = "paper"
    c.stage1.batch_size = 2
    c.stage1.lr = 5e-4
    c.stage2.batch_size = 8
    c.stage1.steps = 20000
    c.stage2.steps = 20000
    c.stage1.eval_every = c.stage2.eval_every = 500
    c.stage1.ckpt_every = c.stage2.ckpt_every = 500
    return c
