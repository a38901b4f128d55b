"""The embedded default's stage 2: a CPU-sized dense refiner on the synthetic world
(what bin/quickstart trains after configs/synthetic.py).

Deviations from configs/s3d_refiner.py (config fields, docs/deviations.md): crops resized to
96x96 (12x12 tokens of 0.42 m) instead of 256x256, ResNet widths (32, 64) and one context block
instead of two, a per-step cosine LR with warmup over a 450-step budget (about 2 minutes on the AMD EPYC
Zen 4 2-core machine; 600 steps until 2026-12-25).
The crop (5 m, oriented), the jitter, the losses and the model selection are the official ones.
Beyond the paper (docs/results.md): the refiner sees the 8 mean-shift modes of the particles (``modes``:
mean_shift, k = 8; official: the top-density particle, k = 1) and the best-scored refined one wins.
On the quickstart's 640 test photos this gave 23.3 % at 1 m against 17.0 % with the official K = 1
(same run, 2026-12-21); ``evaluate --candidates 1 --modes top_k`` gives the official behaviour.
Measured variants (recorded only here): 128 px crops with two context blocks cost 2.5x per step for no
gain at this budget; 3 m crops at 64 px, hard negatives (data.jitter_negative_p=0.3) and 2000
steps at lr 1e-3 were within the noise.
"""

from cf2loc_jax.models.experiment import refiner_base


def get_config():
    c = refiner_base()
    c.stage1_convention = "metric_cell_center_v1"
    c.data.num_workers = 0
    c.model.crop_out_size = 96
    c.model.map_resnet_widths = (32, 64)
    c.model.map_context_blocks = 1

    c.optim.lr = 5e-4
    c.optim.min_lr = 1e-5
    c.optim.schedule = "cosine_per_step"
    c.optim.warmup_steps = 100

    c.modes.method = "mean_shift"
    c.modes.k = 8

    c.train.max_steps = 450  # 600 until the quickstart's 20 minutes had to hold the real-layout world too
    c.train.log_every_steps = 25
    c.train.eval_every_steps = 450  # once, at the end: the last step was the best in every quickstart run
    c.train.val_max_queries = 160
    return c
