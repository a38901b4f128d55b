"""ZInD semantic one-hot dense refiner (Table 2, "w/ Sem. + refine").

Official configs/PoseLocalRefiner_ZInD_SemanticOneHot_Dense.yaml: one-hot crops of
floorplan_semantic.png (0.01 m/px), 10 % validation subset. Stage 1: configs/zind_semantic.py.
"""

from cf2loc_jax.models.experiment import refiner_base


def get_config():
    c = refiner_base()
    c.model.map_input_mode = "semantic_onehot"
    c.stage1_convention = "metric_cell_center_v1"
    c.dataset.val_subset_fraction = 0.1
    return c
