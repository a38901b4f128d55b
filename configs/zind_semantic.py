"""ZInD with semantic one-hot floorplans (Table 2, "w/ Sem.").

Official configs/PoseQueryDiffusion_ZInD_SemanticOneHot.yaml: zind layout with
floorplan_semantic.png decoded to 5 one-hot channels, metric_cell_center_v1, 60 epochs,
10% validation subset.
"""

from cf2loc_jax.models.experiment import stage1_base


def get_config():
    c = stage1_base()
    c.dataset.layout = "zind"
    c.dataset.root = "datasets/zind/disco_floc"
    c.dataset.val_subset_fraction = 0.1
    c.data.floorplan_representation = "onehot"
    c.model.map_input_mode = "semantic_onehot"
    c.model.coordinate_convention = "metric_cell_center_v1"
    c.model.dav2_checkpoint = "checkpoints/depth_anything_v2_vits.pth"
    c.train.epochs = 60
    return c
