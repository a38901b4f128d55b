"""Stage-1 inference as one pure function: encode once, DDIM over all particles, pick modes.

:func:`stage1_localize` is what training validation, ``evaluate`` and ``localize`` jit. Each
query draws its initial particles from its own key, so a query's result does not depend on
the batch it was run in, nor on the number of devices.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from cf2loc_jax import diffusion, geometry, kde
from cf2loc_jax.stage1 import Stage1Model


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
    KDE density and validity ``[B, K]``, and the stage-1 pose ``[B, 3]`` (the best mode). Pixels."""

    particles: jax.Array
    modes: jax.Array
    mode_density: jax.Array
    mode_valid: jax.Array
    pose: jax.Array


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
    return Stage1Output(particles, modes.poses, modes.density, modes.valid, modes.poses[:, 0])


def query_keys(seed: int, query_ids: np.ndarray) -> jax.Array:
    """One key per query, from a seed and the query's global index (batch-independent)."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(query_ids, jnp.uint32))


# --------------------------------------------------------------------------- loading runs

MODEL_SECTIONS = ("model",)


def _shapes(tree: Any) -> dict:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): tuple(np.shape(v)) for p, v in flat}


def load_stage1(run_dir: str, overrides: tuple[str, ...] = (), which: str = "best"):
    """``(config, model, variables, meta)`` of a stage-1 run or converted checkpoint directory.

    ``overrides`` (``--config.x=y``) may change data, sampling and evaluation settings, not the
    architecture: a checkpoint only runs under the model it was trained with.
    """
    from cf2loc_jax import checkpoints, configlib, experiment
    from cf2loc_jax.errors import InputError

    config = checkpoints.read_config(run_dir)
    if config.get("stage") != 1:
        raise InputError(f"checkpoint is a stage-{config.get('stage')} model; stage 1 is needed here", run_dir)
    for item in overrides:
        key = item.removeprefix("--").removeprefix("config.")
        if key.split(".", 1)[0] in MODEL_SECTIONS:
            raise InputError(f"{item}: the architecture (config.model) is fixed by the checkpoint", run_dir)
    config = configlib.apply_overrides(config, overrides)
    model = experiment.build_model(config)
    store = checkpoints.RunCheckpoints(run_dir, read_only=True)
    try:
        step, variables, meta = store.restore_model(which)
    finally:
        store.close()
    b = experiment.example_batch(config, 1)
    expected = jax.eval_shape(
        functools.partial(model.init, train=False), jax.random.PRNGKey(0), b["image"], b["floorplan"],
        jnp.zeros((1, 1, 4)), jnp.zeros((1, 1), jnp.int32), b["wh"], b["resolution"],
    )
    want = _shapes({"params": expected["params"], "batch_stats": expected.get("batch_stats", {})})
    got = _shapes({"params": variables.get("params", {}), "batch_stats": variables.get("batch_stats", {})})
    if want != got:
        missing = sorted(set(want) - set(got))[:3]
        wrong = sorted(k for k in set(want) & set(got) if want[k] != got[k])[:3]
        raise InputError(f"checkpoint does not match its model config (missing {missing}, shape mismatch {wrong})", run_dir)
    return config, model, variables, dict(meta, step=step)
