"""Structured3D (full), grayscale floorplans: the paper's main setting (Table 1, "w/o Sem.").

Official configs/PoseQueryDiffusion_S3D.yaml: frozen DA-V2 ViT-S, 256x256 gray map, batch 8,
30 epochs, AdamW 1e-4 -> 1e-5 (cosine per epoch), wd 1e-4, clip 1.0, rot90 aug p=0.5,
legacy_normalized_v0 coordinates. Point dataset.root at the F3Loc-format S3D folder.
"""

from cf2loc_jax.models.experiment import stage1_base


def get_config():
    c = stage1_base()
    c.dataset.layout = "s3d"
    c.dataset.root = "datasets/Structured3D"
    c.model.dav2_checkpoint = "checkpoints/depth_anything_v2_vits.pth"
    return c
