"""What a training run starts from: the random initialisers of both stages (with the DA-V2 backbone
weights where the config names them) and a refiner's frozen stage-1 run (used by training and the
feature cache)."""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import ml_collections

from cf2loc_jax.core.errors import InputError
from cf2loc_jax.localization import inference
from cf2loc_jax.models import diffusion, experiment
from cf2loc_jax.weights import checkpoints
from cf2loc_jax.models.refiner import DenseRefiner
from cf2loc_jax.models.stage1 import Stage1Model

# Initialisers run once: compile them without XLA's (slow, here useless) optimisation passes.
INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def pretrained_backbone(config: ml_collections.ConfigDict) -> dict | None:
    """The image backbone's params the config names (``model.dav2_checkpoint``: DA-V2's ``.pth``;
    ``model.vit_weights``: the DINOv2 ONNX file), or None for a random / trained-from-scratch one."""
    dav2, onnx_file = config.model.dav2_checkpoint, config.model.get("vit_weights", "")
    if dav2 and onnx_file:
        raise InputError("model.dav2_checkpoint and model.vit_weights both name backbone weights: keep one")
    vit = experiment.model_config(config).vit
    if dav2:
        from cf2loc_jax.weights import keys, torch_checkpoint

        return keys.convert_dav2(torch_checkpoint.flat_state_dict(torch_checkpoint.load(dav2), dav2), vit)
    if onnx_file:
        from cf2loc_jax.weights import dinov2_onnx

        return dinov2_onnx.load(onnx_file, vit)
    return None


def init_variables(model: Stage1Model, config: ml_collections.ConfigDict, key: jax.Array) -> dict:
    """Random initial ``{'params', 'batch_stats'}``, with pretrained backbone weights if configured."""
    b = experiment.example_batch(config, 1)
    state = jnp.zeros((1, 1, diffusion.STATE_DIM))
    t = jnp.zeros((1, 1), jnp.int32)
    args = (key, b["image"], b["floorplan"], state, t, b["wh"], b["resolution"])
    init = jax.jit(functools.partial(model.init, train=False)).lower(*args).compile(INIT_COMPILER_OPTIONS)
    variables = init(*args)
    variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}  # no intermediates
    backbone = pretrained_backbone(config)
    if backbone is not None:
        from cf2loc_jax.weights import keys

        variables["params"] = keys.with_backbone(variables["params"], backbone)
    return variables


def init_refiner_variables(model: DenseRefiner, config: ml_collections.ConfigDict, key: jax.Array) -> dict:
    """Random initial ``{'params', 'batch_stats'}`` of a refiner."""
    b = experiment.example_batch(config, 1)
    tokens = jnp.zeros((1, 1, model.config.feature_dim))
    args = (key, b["local_map"], b["candidate"], b["wh"], tokens)
    init = jax.jit(functools.partial(model.init, train=False)).lower(*args).compile(INIT_COMPILER_OPTIONS)
    variables = init(*args)
    return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


def initial_variables(model, config, key: jax.Array) -> tuple[dict, jax.Array]:
    """The variables a run of ``key`` starts from, and the key of its training stream."""
    init_key, train_key = jax.random.split(key)
    init = init_refiner_variables if isinstance(model, DenseRefiner) else init_variables
    return init(model, config, init_key), train_key


def resolve_stage1_run(config: ml_collections.ConfigDict, workdir: str) -> str:
    """The stage-1 run of a refiner config: ``stage1_run`` as given, or relative to ``workdir``
    (where a run directory records it)."""
    run = config.stage1_run
    if not run:
        raise InputError("a refiner needs its stage-1 run: --config.stage1_run=RUN_DIR")
    for candidate in (os.path.join(workdir, run), run):
        if os.path.isfile(os.path.join(candidate, checkpoints.CONFIG_FILE)):
            return os.path.normpath(candidate)
    raise InputError("stage-1 run not found (no config.json)", run)


def with_stage1(config: ml_collections.ConfigDict, workdir: str) -> tuple[ml_collections.ConfigDict, tuple]:
    """The refiner config completed from its frozen stage-1 run (dataset when ``dataset.root`` is
    empty, the image pipeline always, ``stage1_run`` relative to ``workdir``) and ``(config,
    model, variables, meta)`` of that run. Refuses a run of another dataset layout, map input
    mode or (with ``stage1_convention``) coordinate convention."""
    run = resolve_stage1_run(config, workdir)
    s1_config, s1_model, s1_vars, s1_meta = inference.load_stage1(run)
    s1 = experiment.model_config(s1_config)
    r = experiment.model_config(config)
    if r.map_input_mode != s1.map_input_mode:
        raise InputError(f"the refiner reads {r.map_input_mode} maps, the stage-1 run {s1.map_input_mode}: "
                         "use a refiner config of the same map input mode", run)
    if config.stage1_convention and config.stage1_convention != s1.coordinate_convention:
        raise InputError(f"the refiner expects a stage-1 run with the {config.stage1_convention} coordinate "
                         f"convention, this one uses {s1.coordinate_convention}", run)
    if r.feature_dim != s1.feature_dim:
        raise InputError(f"model.feature_dim {r.feature_dim} != the stage-1 image tokens' width {s1.feature_dim}", run)
    config = config.copy_and_resolve_references()
    with config.unlocked():
        if not config.dataset.root:
            config.dataset = s1_config.dataset
        elif config.dataset.layout != s1_config.dataset.layout:
            raise InputError(f"dataset layout {config.dataset.layout} differs from the stage-1 run's "
                             f"{s1_config.dataset.layout} (another pose convention)", run)
        for f in ("image_size", "image_mean", "image_std", "pad_to_multiple"):
            config.data[f] = s1_config.data[f]
        config.stage1_run = os.path.relpath(os.path.abspath(run), os.path.abspath(workdir))
    config.lock()
    return config, (s1_config, s1_model, s1_vars, s1_meta)
