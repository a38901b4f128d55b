"""ZInD grayscale dense refiner (Table 2, "w/o Sem. + refine").

Official configs/PoseLocalRefiner_ZInD_MainDiffusion.yaml: as configs/s3d_refiner.py on the
zind layout (0.01 m/px), validation on the stage-1 run's fixed 10 % subset. Stage 1:
configs/zind.py.
"""

from cf2loc_jax.models.experiment import refiner_base


def get_config():
    c = refiner_base()
    c.stage1_convention = "metric_cell_center_v1"
    c.dataset.val_subset_fraction = 0.1
    return c
