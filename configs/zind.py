"""ZInD, grayscale floorplans (Table 2, "w/o Sem.").

Official configs/PoseQueryDiffusion_ZInD_MainDiffusion.yaml: the layout written by
``python -m cf2loc_jax.data.prepare_zind`` (0.01 m/px), metric_cell_center_v1 coordinates,
validation on a fixed 10% subset (seed 42), 30 epochs.
"""

from cf2loc_jax.models.experiment import stage1_base


def get_config():
    c = stage1_base()
    c.dataset.layout = "zind"
    c.dataset.root = "datasets/zind/disco_floc"
    c.dataset.val_subset_fraction = 0.1
    c.model.coordinate_convention = "metric_cell_center_v1"
    c.model.dav2_checkpoint = "checkpoints/depth_anything_v2_vits.pth"
    return c
