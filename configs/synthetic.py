"""The embedded default (what bin/quickstart trains): configs/synthetic_cnn.py."""

import os

from cf2loc_jax.core import configlib


def get_config():
    return configlib.load_file(os.path.join(os.path.dirname(__file__), "synthetic_cnn.py"))
