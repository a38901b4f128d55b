"""The embedded default: CPU-sized stage 1 on the synthetic world (what bin/quickstart trains).

Same architecture family as the official model, scaled to a 2-core CPU: a small trainable CNN
replaces the frozen DA-V2 ViT (no pretrained weights can be downloaded here), images are
120x224 instead of 360x640 and the floorplan input is 128x128 (16x16 map tokens) instead of
256x256. Everything else (diffusion, 8 training particles, DDIM, KDE, rot90 augmentation,
AdamW) follows the paper. Generate the data with
``python -m cf2loc_jax.synthetic --out data/synthetic --preset small ...`` (bin/quickstart does).
"""

from cf2loc_jax.experiment import stage1_base


def get_config():
    c = stage1_base()
    c.dataset.layout = "s3d"
    c.dataset.root = "data/synthetic"

    c.data.image_size = (120, 224)
    c.data.floorplan_size = (128, 128)
    c.data.batch_size = 16
    c.data.num_workers = 0  # 2 cores: in-process loading is as fast as workers

    c.model.image_backbone = "cnn"
    c.model.freeze_image_backbone = False
    c.model.cnn_channels = (32, 64, 96, 128)
    c.model.image_token_grid = (4, 28)
    c.model.coordinate_convention = "metric_cell_center_v1"

    c.optim.lr = 3e-4
    c.optim.min_lr = 1e-5
    c.optim.schedule = "cosine_per_step"
    c.optim.warmup_steps = 100

    c.train.epochs = 40
    c.train.log_every_steps = 25
    c.train.val_batch_size = 16
    c.train.val_max_queries = 64
    c.eval.batch_size = 16
    return c
