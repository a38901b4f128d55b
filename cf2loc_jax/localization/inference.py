"""Inference as pure functions: stage 1 (encode once, DDIM over all particles, pick modes) and
stage 2 (crop around each candidate, refine, keep the best-scored refined pose).

:func:`stage1_localize` is what training validation, ``evaluate`` and ``localize`` jit;
:func:`refine` runs the refiner on given crops (``evaluate`` makes them with OpenCV, as the
official evaluation does); :func:`localize_two_stage` is the whole coarse-to-fine query in one
``jit``, with the crops cut on the device (:mod:`cf2loc_jax.models.crops`). Both stages read the same
image tokens: the official evaluation encodes the photo a second time for the refiner, with
the refiner's copy of the image branch, which its training leaves equal to stage 1's
(``convert`` checks; a refiner whose copy differs runs its own). Each query draws its initial
particles from its own key, so a query's result does not depend on the batch it was run in,
nor on the number of devices.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cf2loc_jax.core import geometry
from cf2loc_jax.models import crops, diffusion, kde
from cf2loc_jax.floorplan import plan as floorplan_lib
from cf2loc_jax.models import refiner as refiner_lib
from cf2loc_jax.models.refiner import DenseRefiner
from cf2loc_jax.models.stage1 import Stage1Model


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """How stage 1 samples and picks modes (config sections ``diffusion`` and ``modes``)."""

    num_particles: int = diffusion.NUM_SAMPLE_PARTICLES
    num_steps: int = diffusion.NUM_SAMPLE_STEPS
    num_train_steps: int = diffusion.NUM_TRAIN_STEPS
    cosine_s: float = diffusion.COSINE_S
    mode_method: str = "top_k"
    num_modes: int = kde.NUM_MODES
    sigma_m: float = kde.SIGMA_M
    sigma_deg: float = kde.SIGMA_DEG
    mean_shift_iters: int = kde.MEAN_SHIFT_ITERS
    nms_radius_m: float = kde.NMS_RADIUS_M
    nms_radius_deg: float = kde.NMS_RADIUS_DEG

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict, **overrides) -> "SamplerConfig":
        d, m = config.diffusion, config.modes
        fields = dict(
            num_particles=d.sample_particles, num_steps=d.sample_steps, num_train_steps=d.train_steps,
            cosine_s=d.cosine_s, mode_method=m.method, num_modes=m.k, sigma_m=m.sigma_m, sigma_deg=m.sigma_deg,
            mean_shift_iters=m.iters, nms_radius_m=m.nms_radius_m, nms_radius_deg=m.nms_radius_deg,
        )
        fields.update(overrides)
        return cls(**fields)


class Stage1Output(NamedTuple):
    """Per query: all particles ``[B, P, 3]``, the picked modes ``[B, K, 3]`` (best first), their
    KDE density and validity ``[B, K]``, the stage-1 pose ``[B, 3]`` (the best mode; pixels) and
    the image tokens ``[B, T, d]`` (what the refiner reads)."""

    particles: jax.Array
    modes: jax.Array
    mode_density: jax.Array
    mode_valid: jax.Array
    pose: jax.Array
    image_tokens: jax.Array


def initial_noise(keys: jax.Array, num_particles: int) -> jax.Array:
    """``x_T ~ N(0, I)``: ``[B, P, 4]`` from one key per query."""
    return jax.vmap(lambda k: jax.random.normal(k, (num_particles, diffusion.STATE_DIM)))(keys)


def sample_particles(
    model: Stage1Model,
    variables: Any,
    context: Any,
    x_T: jax.Array,
    sampler: SamplerConfig,
) -> jax.Array:
    """DDIM from ``x_T`` with the model's denoiser; returns constrained states ``[B, P, 4]``."""
    schedule = diffusion.cosine_schedule(sampler.num_train_steps, sampler.cosine_s)
    timesteps = diffusion.ddim_timesteps(sampler.num_train_steps, sampler.num_steps)

    def denoise(state, t):
        return model.apply(variables, state, t, context, method=Stage1Model.denoise)

    return diffusion.ddim_sample(denoise, schedule, x_T, timesteps)


def pick_modes(particles: jax.Array, resolution: jax.Array, sampler: SamplerConfig) -> kde.Modes:
    return kde.select_modes(
        particles, resolution, method=sampler.mode_method, k=sampler.num_modes, sigma_m=sampler.sigma_m,
        sigma_deg=sampler.sigma_deg, iters=sampler.mean_shift_iters, nms_radius_m=sampler.nms_radius_m,
        nms_radius_deg=sampler.nms_radius_deg,
    )


def stage1_localize(
    model: Stage1Model,
    variables: Any,
    image: jax.Array,
    floorplan: jax.Array,
    wh: jax.Array,
    resolution: jax.Array,
    keys: jax.Array,
    sampler: SamplerConfig,
) -> Stage1Output:
    """Image ``[B, H, W, 3]`` (normalised), floorplan ``[B, h, w, C]``, map size ``wh [B, 2]``,
    ``resolution [B]`` m/px, one PRNG key per query ``[B]`` -> :class:`Stage1Output`."""
    b = image.shape[0]
    chex.assert_shape(wh, (b, 2))
    chex.assert_shape(resolution, (b,))
    encoding = model.apply(variables, image, floorplan, method=Stage1Model.encode)
    context = model.apply(variables, encoding, wh, resolution, method=Stage1Model.context)
    states = sample_particles(model, variables, context, initial_noise(keys, sampler.num_particles), sampler)
    particles = geometry.state_to_pose(states, wh[:, None, :])
    modes = pick_modes(particles, resolution, sampler)
    chex.assert_shape(particles, (b, sampler.num_particles, 3))
    return Stage1Output(particles, modes.poses, modes.density, modes.valid, modes.poses[:, 0], encoding.image_tokens)


class Refined(NamedTuple):
    """Per query and candidate: refined poses ``[B, K, 3]`` (px), their score logits ``[B, K]``;
    the final pose ``[B, 3]`` (the best-scored valid one)."""

    refined: jax.Array
    score: jax.Array
    pose: jax.Array


def refine(model: DenseRefiner, variables: Any, local_maps: jax.Array, candidates: jax.Array, valid: jax.Array,
           wh: jax.Array, resolution: jax.Array, image_tokens: jax.Array) -> Refined:
    """The refiner on ``K`` crops per query: ``local_maps [B, K, S, S, C]`` (model input),
    ``candidates [B, K, 3]`` px, ``valid [B, K]``, ``wh [B, 2]``, ``resolution [B]``,
    ``image_tokens [B, T, d]``."""
    b, k = candidates.shape[:2]
    chex.assert_shape(local_maps, (b, k, None, None, None))
    chex.assert_shape([valid], (b, k))
    flat = lambda x: jnp.repeat(x, k, axis=0)  # noqa: E731  per query -> per candidate
    out = model.apply(variables, local_maps.reshape(b * k, *local_maps.shape[2:]), candidates.reshape(b * k, 3),
                      flat(wh), flat(image_tokens))
    refined = refiner_lib.apply_residual(candidates.reshape(b * k, 3), out.dxy_m, out.dtheta, flat(resolution),
                                         flat(wh)).reshape(b, k, 3)
    score = out.score_logit.reshape(b, k)
    return Refined(refined, score, refiner_lib.pick_best(refined, score, valid))


def model_input_crops(raw: jax.Array, representation: str) -> jax.Array:
    """Crops in map units (grey levels or labels) ``[..., S, S, 1]`` -> refiner input."""
    if representation == "gray":
        return raw / 255.0
    return jax.nn.one_hot(raw[..., 0].astype(jnp.int32), floorplan_lib.NUM_LABELS, dtype=jnp.float32)


def candidate_crops(refiner: DenseRefiner, full_map: jax.Array, poses: jax.Array, resolution: float) -> jax.Array:
    """The refiner's input crops ``[B, K, S, S, C]`` of ``full_map [B, H, W, 1]`` (grey levels or
    labels) around ``poses [B, K, 3]`` px (:func:`crops.local_crops`, the official LPR)."""
    c = refiner.config
    border = floorplan_lib.LABEL_OTHER if c.representation == "onehot" else 255.0
    cut = lambda m, p: crops.local_crops(m, p, resolution, c.crop_size_m, c.crop_out_size,  # noqa: E731
                                         c.oriented_crop, c.representation == "onehot", border)
    return model_input_crops(jax.vmap(cut)(full_map, poses), c.representation)


class TwoStageOutput(NamedTuple):
    coarse: Stage1Output
    fine: Refined


def localize_two_stage(
    stage1: Stage1Model,
    refiner: DenseRefiner,
    variables: Any,
    image: jax.Array,
    floorplan: jax.Array,
    full_map: jax.Array,
    wh: jax.Array,
    resolution: float,
    keys: jax.Array,
    sampler: SamplerConfig,
) -> TwoStageOutput:
    """The whole coarse-to-fine query: stage 1, crops of ``full_map [B, H, W, 1]`` (grey levels
    0..255, or labels) around the ``sampler.num_modes`` candidates, the refiner, the best-scored
    refined pose. ``variables = {"stage1": ..., "refiner": ...}``; ``resolution`` (m/px) is
    static: it fixes the crop's size in pixels."""
    b = image.shape[0]
    res = jnp.full((b,), resolution, jnp.float32)
    coarse = stage1_localize(stage1, variables["stage1"], image, floorplan, wh, res, keys, sampler)
    c = refiner.config
    tokens = coarse.image_tokens
    if c.own_image_branch:
        tokens = refiner.apply(variables["refiner"], image, method=DenseRefiner.encode_image)
    local = candidate_crops(refiner, full_map, coarse.modes, resolution)
    fine = refine(refiner, variables["refiner"], local, coarse.modes, coarse.mode_valid, wh, res, tokens)
    return TwoStageOutput(coarse, fine)


def query_keys(seed: int, query_ids: np.ndarray) -> jax.Array:
    """One key per query, from a seed and the query's global index (batch-independent)."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(query_ids, jnp.uint32))


# --------------------------------------------------------------------------- loading runs

MODEL_SECTIONS = ("model",)


def _shapes(tree: Any) -> dict:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): tuple(np.shape(v)) for p, v in flat}


def _restore_checked(run_dir: str, model, which: str, init_args) -> tuple[dict, dict]:
    """Best (or ``which``) variables of ``run_dir``, checked against ``model``'s shapes."""
    from cf2loc_jax.weights import checkpoints
    from cf2loc_jax.core.errors import InputError

    store = checkpoints.RunCheckpoints(run_dir, read_only=True)
    try:
        step, variables, meta = store.restore_model(which)
    finally:
        store.close()
    expected = jax.eval_shape(functools.partial(model.init, train=False), jax.random.PRNGKey(0), *init_args)
    want = _shapes({"params": expected["params"], "batch_stats": expected.get("batch_stats", {})})
    if isinstance(model, DenseRefiner) and model.config.own_image_branch:
        p = model.config.image.vit.patch_size
        img = jax.eval_shape(lambda k: model.init(k, jnp.zeros((1, p, p, 3)), method=DenseRefiner.encode_image),
                             jax.random.PRNGKey(0))
        want.update(_shapes({"params": img["params"]}))
    got = _shapes({"params": variables.get("params", {}), "batch_stats": variables.get("batch_stats", {})})
    if want != got:
        missing = sorted(set(want) - set(got))[:3]
        extra = sorted(set(got) - set(want))[:3]
        wrong = sorted(k for k in set(want) & set(got) if want[k] != got[k])[:3]
        raise InputError(f"checkpoint does not match its model config (missing {missing}, unexpected {extra}, "
                         f"shape mismatch {wrong})", run_dir)
    return variables, dict(meta, step=step)


def _check_overrides(run_dir: str, overrides: tuple[str, ...]) -> None:
    from cf2loc_jax.core.errors import InputError

    for item in overrides:
        key = item.removeprefix("--").removeprefix("config.")
        if key.split(".", 1)[0] in MODEL_SECTIONS:
            raise InputError(f"{item}: the architecture (config.model) is fixed by the checkpoint", run_dir)


def load_stage1(run_dir: str, overrides: tuple[str, ...] = (), which: str = "best"):
    """``(config, model, variables, meta)`` of a stage-1 run or converted checkpoint directory.

    ``overrides`` (``--config.x=y``) may change data, sampling and evaluation settings, not the
    architecture: a checkpoint only runs under the model it was trained with.
    """
    from cf2loc_jax.core import configlib
    from cf2loc_jax.models import experiment
    from cf2loc_jax.weights import checkpoints
    from cf2loc_jax.core.errors import InputError

    config = checkpoints.read_config(run_dir)
    if config.get("stage") != 1:
        raise InputError(f"checkpoint is a stage-{config.get('stage')} model; stage 1 is needed here", run_dir)
    _check_overrides(run_dir, overrides)
    config = configlib.apply_overrides(config, overrides)
    model = experiment.build_model(config)
    b = experiment.example_batch(config, 1)
    args = (b["image"], b["floorplan"], jnp.zeros((1, 1, 4)), jnp.zeros((1, 1), jnp.int32), b["wh"], b["resolution"])
    variables, meta = _restore_checked(run_dir, model, which, args)
    return config, model, variables, meta


@dataclasses.dataclass
class LoadedRun:
    """A run directory ready for inference: stage 1 always, the refiner when the run has one.

    ``config`` is the stage-1 config with the refiner run's ``modes`` (its candidates) and the
    overrides: it decides the data pipeline, the sampler and the candidates for both stages."""

    config: Any
    stage1: Stage1Model
    stage1_vars: Any
    stage1_meta: dict
    refiner_config: Any = None
    refiner: DenseRefiner | None = None
    refiner_vars: Any = None
    refiner_meta: dict | None = None

    @property
    def two_stage(self) -> bool:
        return self.refiner is not None

    @property
    def variables(self) -> dict:
        return {"stage1": self.stage1_vars, "refiner": self.refiner_vars}


def stage1_dir_of(run_dir: str, config) -> str:
    """The stage-1 run a refiner run was trained on (recorded relative to the refiner run)."""
    from cf2loc_jax.weights import checkpoints
    from cf2loc_jax.core.errors import InputError

    rel = config.get("stage1_run", "")
    for candidate in (os.path.join(run_dir, rel), rel) if rel else ():
        if os.path.isfile(os.path.join(candidate, checkpoints.CONFIG_FILE)):
            return os.path.normpath(candidate)
    raise InputError(f"refiner checkpoint without its stage-1 run (stage1_run={rel!r} not found)", run_dir)


def load_run(run_dir: str, overrides: tuple[str, ...] = (), coarse_only: bool = False) -> LoadedRun:
    """Load a stage-1 run, or a refiner run together with its stage-1 run (``coarse_only``
    skips the refiner). Overrides apply to the stage-1 config (data, sampling, candidates)."""
    from cf2loc_jax.models import experiment
    from cf2loc_jax.weights import checkpoints
    from cf2loc_jax.core.errors import InputError

    config = checkpoints.read_config(run_dir)
    stage = config.get("stage")
    if stage == 1:
        return LoadedRun(*load_stage1(run_dir, overrides))
    if stage != 2:
        raise InputError(f"unknown model stage {stage!r} in the run's config", run_dir)
    _check_overrides(run_dir, overrides)
    s1_dir = stage1_dir_of(run_dir, config)
    # The refiner run says which candidates it refines (its config's ``modes``); the user's overrides win.
    own_modes = tuple(f"--config.modes.{k}={v}" for k, v in config.get("modes", {}).items())
    s1_config, s1_model, s1_vars, s1_meta = load_stage1(s1_dir, own_modes * (not coarse_only) + tuple(overrides))
    if coarse_only:
        return LoadedRun(s1_config, s1_model, s1_vars, s1_meta)
    model = experiment.build_model(config)
    b = experiment.example_batch(config, 1)
    tokens = jnp.zeros((1, 1, model.config.feature_dim))
    variables, meta = _restore_checked(run_dir, model, "best", (b["local_map"], b["candidate"], b["wh"], tokens))
    if model.config.map_input_mode != experiment.model_config(s1_config).map_input_mode:
        raise InputError("the refiner and its stage-1 run read different map input modes", run_dir)
    return LoadedRun(s1_config, s1_model, s1_vars, s1_meta, config, model, variables, meta)
