"""Shared fixtures: a tiny synthetic dataset and a tiny stage-1 config over it."""

from __future__ import annotations

import os

import numpy as np
import pytest

from cf2loc_jax.core import configlib
from cf2loc_jax.models import experiment


# A softmax is invariant to a constant added to all its logits: attention's to the keys' bias (alone,
# or the middle third of a packed q/k/v bias) and to the last bias of the relative-position bias MLP,
# the refiner's heatmap cross-entropy to the heatmap head's last bias. No loss depends on them: their
# gradients are rounding noise, which AdamW's normalisation turns into full-size steps, so training
# runs (and AdamW steps) of two implementations are compared without them.
KEY_BIAS = ("['key']['bias']", "['relative_bias']['fc2']['bias']", "['heatmap_head']['fc2']['bias']")
PACKED_QKV_BIAS = "['in_proj_bias']"


def softmax_invariant(name: str, size: int) -> np.ndarray:
    """A mask of the elements of parameter ``name`` that no loss depends on (see above)."""
    mask = np.zeros(size, bool)
    if name.endswith(KEY_BIAS):
        mask[:] = True
    elif name.endswith(PACKED_QKV_BIAS):
        mask[size // 3:2 * size // 3] = True
    return mask


def tiny_config(root: str, **overrides):
    """A stage-1 config small enough to compile and train in seconds on a CPU."""
    c = experiment.stage1_base()
    c.dataset.root = str(root)
    c.data.image_size = (32, 48)
    c.data.floorplan_size = (32, 32)
    c.data.batch_size = 4
    c.data.num_workers = 0
    c.model.image_backbone = "cnn"
    c.model.freeze_image_backbone = False
    c.model.cnn_channels = (8, 16)
    c.model.feature_dim = 32
    c.model.num_heads = 2
    c.model.map_feature_dim = 16
    c.model.image_token_grid = (2, 6)
    c.model.dropout = 0.0
    c.optim.lr = 1e-3  # constant (lr == min_lr): one compiled train step serves every test
    c.optim.min_lr = 1e-3
    c.diffusion.sample_particles = 16
    c.diffusion.sample_steps = 4
    c.train.epochs = 100  # tests bound runs with train.max_steps
    c.train.log_every_steps = 1
    c.train.val_batch_size = 4
    c.train.checkpoint_every_steps = 2
    c.eval.batch_size = 4
    return configlib.apply_overrides(c, [f"{k}={v}" for k, v in overrides.items()])


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Four small houses (2 train, 1 val, 1 test) with 6 views each, in the S3D layout."""
    from cf2loc_jax.synthetic.houses import PRESETS
    from cf2loc_jax.synthetic.render import Camera
    from cf2loc_jax.synthetic.writer import DatasetSpec, write_dataset

    root = tmp_path_factory.mktemp("tiny_synthetic") / "data"
    spec = DatasetSpec(scenes=4, views_per_scene=6, seed=3, camera=Camera(32, 48), house=PRESETS["small"],
                       val_fraction=0.25, test_fraction=0.25)
    write_dataset(root, spec, progress=False)
    return root


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(tmp_path_factory):
    """Share compiled XLA programs between tests (the train step is compiled by several)."""
    from cf2loc_jax.core import runtime

    # One folder for all xdist workers of this run (basetemp's parent is shared by them).
    root = tmp_path_factory.getbasetemp()
    shared = root.parent if root.name.startswith("popen-gw") else root
    os.environ["CF2LOC_XLA_CACHE"] = str(shared / "xla_cache")  # also for CLI mains called in tests
    runtime.enable_compilation_cache()


@pytest.fixture(scope="session")
def trained_run(tiny_dataset, tmp_path_factory):
    """A tiny stage-1 run directory: 6 steps, validation at 3 and 6, checkpoints."""
    from cf2loc_jax.training import train

    run = tmp_path_factory.mktemp("run") / "tiny"
    c = tiny_config(tiny_dataset, **{"train.max_steps": 6, "train.eval_every_steps": 3})
    result = train.train_and_evaluate(c, str(run), progress=False)
    return run, c, result


def tiny_refiner_config(stage1_run, **overrides):
    """A refiner config small enough to train in seconds on top of a tiny stage-1 run."""
    c = experiment.refiner_base()
    c.stage1_run = str(stage1_run)
    c.data.batch_size = 4
    c.data.num_workers = 0
    c.model.feature_dim = 32
    c.model.num_heads = 2
    c.model.crop_out_size = 32
    c.model.map_resnet_widths = (8, 16)
    c.model.dropout = 0.0
    c.optim.lr = 1e-3
    c.optim.min_lr = 1e-3
    c.train.epochs = 100
    c.train.log_every_steps = 1
    c.train.val_batch_size = 4
    c.train.checkpoint_every_steps = 2
    c.eval.batch_size = 4
    return configlib.apply_overrides(c, [f"{k}={v}" for k, v in overrides.items()])


@pytest.fixture(scope="session")
def trained_refiner(trained_run, tmp_path_factory):
    """A tiny refiner run on the tiny stage-1 run: 4 steps, validation at 2 and 4."""
    from cf2loc_jax.training import train

    run = tmp_path_factory.mktemp("refiner") / "tiny"
    c = tiny_refiner_config(trained_run[0], **{"train.max_steps": 4, "train.eval_every_steps": 2})
    result = train.train_and_evaluate(c, str(run), progress=False)
    return run, c, result


@pytest.fixture(scope="session")
def walks(tmp_path_factory):
    """Four tiny houses with two five-frame walks in each val and test house, half of them kidnapped."""
    from cf2loc_jax.synthetic import trajectories as T
    from cf2loc_jax.synthetic.houses import PRESETS
    from cf2loc_jax.synthetic.render import Camera
    from cf2loc_jax.synthetic.writer import DatasetSpec, write_dataset

    root = tmp_path_factory.mktemp("walks") / "data"
    spec = DatasetSpec(scenes=4, views_per_scene=1, seed=3, camera=Camera(32, 48), house=PRESETS["small"],
                       val_fraction=0.25, test_fraction=0.25,
                       trajectories=T.TrajectoryConfig(walks=2, frames=5, splits=("val", "test"), kidnap_share=0.5))
    write_dataset(root, spec, progress=False)
    return root / "sequences"
