"""Datasets on disk (four layouts), their integrity check, writers and the input pipeline.

``layouts`` reads any layout into the internal convention, ``sequences`` reads camera sequences
(frames in order plus odometry), ``writer`` writes a layout, ``check`` is the integrity CLI,
``config``/``transforms``/``pipeline`` build stage-1 and stage-2 batches.
"""

from cf2loc_jax.data.layouts import LAYOUTS, FrameDataset, Layout, Sample, Scene, get_layout, open_dataset

__all__ = ["LAYOUTS", "FrameDataset", "Layout", "Sample", "Scene", "get_layout", "open_dataset"]
