"""Structured3D (SemRayLoc layout) semantic one-hot dense refiner (Table 1, "w/ Sem. + refine").

Official configs/PoseLocalRefiner_SemRayLoc_SemanticOneHot_Dense.yaml: as configs/s3d_refiner.py
with 5-channel one-hot crops (nearest resampling, border "other") of floorplan_semantic.png at
0.01 m/px. Stage 1: configs/s3d_semantic.py.
"""

from cf2loc_jax.models.experiment import refiner_base


def get_config():
    c = refiner_base()
    c.model.map_input_mode = "semantic_onehot"
    c.stage1_convention = "metric_cell_center_v1"
    return c
