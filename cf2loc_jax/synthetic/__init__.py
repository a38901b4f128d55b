"""The synthetic world: procedural houses, a renderer, and a writer in the S3D F3Loc layout.

``python -m cf2loc_jax.synthetic --out DIR --scenes N --views-per-scene M`` writes a dataset
(``--trajectories N --frames F``: camera walks with odometry too, docs/sequences.md);
:func:`render_view` renders photos in any :class:`~cf2loc_jax.floorplan.plan.Floorplan`.
"""

from cf2loc_jax.synthetic.houses import PRESETS, House, HouseConfig, generate_house, house_from_floorplan
from cf2loc_jax.synthetic.poses import PoseConfig, sample_poses
from cf2loc_jax.synthetic.render import Camera, SceneGeometry, View, ViewConditions, ViewConfig, render_view
from cf2loc_jax.synthetic.trajectories import OdometryNoise, TrajectoryConfig, Walk, WalkSpace, sample_walk
from cf2loc_jax.synthetic.writer import DatasetSpec, make_scene, write_dataset

__all__ = [
    "PRESETS", "House", "HouseConfig", "generate_house", "house_from_floorplan", "PoseConfig", "sample_poses",
    "Camera", "SceneGeometry", "View", "ViewConditions", "ViewConfig", "render_view", "OdometryNoise",
    "TrajectoryConfig", "Walk", "WalkSpace", "sample_walk", "DatasetSpec", "make_scene", "write_dataset",
]
