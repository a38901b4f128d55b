"""The embedded default (what bin/quickstart trains): configs/synthetic_vit.py, the frozen pretrained
ViT-S/14 trained from the feature cache. It was chosen over configs/synthetic_cnn.py (the small CNN
trained from scratch, the default until 2026-12-24) by measurement at equal quickstart time
(docs/results.md#cnn-or-vit); bin/quickstart falls back to the CNN where the ViT's package is missing."""

import os

from cf2loc_jax.core import configlib


def get_config():
    return configlib.load_file(os.path.join(os.path.dirname(__file__), "synthetic_vit.py"))
