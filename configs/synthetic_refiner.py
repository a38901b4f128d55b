"""The embedded default's stage 2: a CPU-sized dense refiner on the synthetic world
(what bin/quickstart trains after configs/synthetic.py).

Deviations from configs/s3d_refiner.py (config fields, README "Deviations"): crops resized to
128x128 (16x16 tokens of 0.31 m) instead of 256x256, ResNet widths (32, 64), a per-step cosine
LR with warmup over a step budget. The crop (5 m, oriented), the jitter, the losses and the
model selection are the official ones.
"""

from cf2loc_jax.experiment import refiner_base


def get_config():
    c = refiner_base()
    c.stage1_convention = "metric_cell_center_v1"
    c.data.num_workers = 0
    c.model.crop_out_size = 128
    c.model.map_resnet_widths = (32, 64)

    c.optim.lr = 5e-4
    c.optim.min_lr = 1e-5
    c.optim.schedule = "cosine_per_step"
    c.optim.warmup_steps = 100

    c.train.max_steps = 1500
    c.train.log_every_steps = 25
    c.train.eval_every_steps = 500
    c.train.val_max_queries = 160
    return c
