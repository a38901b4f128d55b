"""The embedded default's stage 1 given about an hour of this 2-core CPU instead of ~6 minutes:
how recall grows with the training budget (docs/long_run.md).

Same model and recipe as configs/synthetic_cnn.py, trained 6x longer (12,000 steps) on a 5x larger
world (1,200 houses, 7,200 training photos, so that the longer run sees new photos rather than
repeating 1,800), validated on 480 photos every 2,000 steps. Resumes: it may span sittings.

    python -m cf2loc_jax.synthetic --out runs/long/data --scenes 1200 --views-per-scene 8 \\
        --image-size 120 224 --preset small --seed 1 --val-fraction 0.05 --test-fraction 0.2 --workers 2
    python -m cf2loc_jax.train --config configs/synthetic_long.py --workdir runs/long/run
    python -m cf2loc_jax.evaluate --checkpoint runs/long/run --split test --max-queries 800
"""

import os

from cf2loc_jax.core import configlib


def get_config():
    c = configlib.load_file(os.path.join(os.path.dirname(__file__), "synthetic_cnn.py"))
    c.dataset.root = "runs/long/data"
    c.train.max_steps = 12000
    c.train.epochs = 1000  # the step budget ends the run
    c.train.eval_every_steps = 2000
    c.train.val_max_queries = 480
    return c
