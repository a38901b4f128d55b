"""Structured3D grayscale dense refiner (stage 2 of Table 1, "w/o Sem. + refine").

Official configs/PoseLocalRefiner_S3D_Dense.yaml: a 5 m oriented crop (local patch rotation)
resized to 256x256 (area), the ResNet floorplan encoder 128 wide, candidate jitter 50 % N(0.3 m,
10 deg) / 30 % N(0.8 m, 25 deg) / 20 % uniform in 1.5 m and +-45 deg, loss SmoothL1 + (1 - cos)
+ CE(heatmap, sigma 0.2 m) + 0.25 BCE(score), batch 16, 30 epochs, AdamW 1e-4 -> 1e-5, model
selection by val refined 0.5 m recall. Train on a stage-1 run (configs/s3d.py):
``--config.stage1_run=RUN``. ``--config.model.oriented_crop=false`` is the axis-aligned ablation;
``--config.model.crop_size_m=3`` / ``7`` the crop-size study (Table 4).
"""

from cf2loc_jax.models.experiment import refiner_base


def get_config():
    c = refiner_base()
    c.stage1_convention = "legacy_normalized_v0"
    return c
