"""Structured3D with SemRayLoc semantic floorplans as 5-channel one-hot (Table 1, "w/ Sem.").

Official configs/PoseQueryDiffusion_SemRayLoc_SemanticOneHot.yaml: the SemRayLoc layout
(poses in metres from the top-left, theta sign -1, floorplan_semantic.png at 0.01 m/px),
semantic_onehot map input, metric_cell_center_v1 coordinates, 60 epochs.
"""

from cf2loc_jax.models.experiment import stage1_base


def get_config():
    c = stage1_base()
    c.dataset.layout = "semrayloc"
    c.dataset.root = "datasets/semrayloc/processed"
    c.data.floorplan_representation = "onehot"
    c.model.map_input_mode = "semantic_onehot"
    c.model.coordinate_convention = "metric_cell_center_v1"
    c.model.dav2_checkpoint = "checkpoints/depth_anything_v2_vits.pth"
    c.train.epochs = 60
    return c
