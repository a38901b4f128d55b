"""The CNN variant of the embedded default: CPU-sized stage 1 on the synthetic world, the photo branch a
small CNN trained from scratch (bin/quickstart's default until 2026-12-24; now configs/synthetic_vit.py).

Same architecture family as the official model, scaled to a 2-core CPU and a quickstart within 20 minutes
(1500 steps: ~9 min on the slower of our 2-core machines, an AMD EPYC; ~4.5 min on the Intel Xeon).
Deviations from configs/s3d.py (each a config field, see docs/deviations.md):

- image backbone: a small trainable CNN instead of the frozen DA-V2 ViT-S (no pretrained weights
  can be downloaded here), images 60x112 instead of 360x640 (the renderer writes 120x224, the
  pipeline downsizes), a 4x14 image-token grid;
- depth head: the CNN learns from scratch, so an auxiliary L1 loss on depth40 (which every
  dataset layout carries) stands in for DA-V2's depth pretraining; measured on the synthetic
  test split it roughly doubles coarse 1 m recall at this budget (recorded only here);
- floorplan 64x64 (8x8 map tokens) and ResNet widths (32, 64) instead of 256x256 and (64, 128); 96x96
  was measured no better on apartments and real layouts at 1.6x the step (docs/results.md#real-homes);
- per-step cosine LR with warmup (few epochs);
- model selection by validation 1 m + 30 deg recall on all validation photos (official: 1 m recall).

Everything else (diffusion, 8 training particles, 64 particles x 10 DDIM steps, KDE pick, rot90
augmentation p=0.5, AdamW, weight decay, clipping) follows the paper.
"""

from cf2loc_jax.models.experiment import stage1_base


def get_config():
    c = stage1_base()
    c.dataset.layout = "s3d"
    c.dataset.root = "data/synthetic"

    c.data.image_size = (60, 112)
    c.data.floorplan_size = (64, 64)
    c.data.batch_size = 16
    c.data.num_workers = 0  # 2 cores: in-process loading (with read threads) keeps up

    c.model.image_backbone = "cnn"
    c.model.freeze_image_backbone = False
    c.model.cnn_channels = (16, 32, 64)
    c.model.image_token_grid = (4, 14)
    c.model.map_resnet_widths = (32, 64)
    c.model.coordinate_convention = "metric_cell_center_v1"
    c.model.depth_head = True

    c.optim.lr = 5e-4
    c.optim.min_lr = 1e-5
    c.optim.schedule = "cosine_per_step"
    c.optim.warmup_steps = 100

    c.train.epochs = 30
    c.train.max_steps = 1500
    c.train.log_every_steps = 25
    c.train.eval_every_steps = 500
    c.train.val_batch_size = 16
    c.train.val_max_queries = 0  # all validation photos (128 at the quickstart size)
    # Ours: select by 1 m + 30 deg instead of the official 1 m recall. On ~100 validation photos the
    # 1 m recall picked a step-500 model whose heading was mostly wrong (docs/results.md).
    c.train.best_metric = "recall_le_1m_30deg"
    c.eval.batch_size = 16
    return c
