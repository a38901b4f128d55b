"""Pose diffusion: cosine schedule, forward noising, the ε objective and the DDIM (η = 0) sampler.

Numerically faithful to the official ``PoseQueryDiffusionLocalizer`` (REFERENCE.md §3):

* schedule: ``cosine_beta_schedule`` in float64, betas clipped to ``[1e-5, 0.999]`` and cast to
  float32; ``alphas_cumprod = cumprod(1 - betas)`` as ``torch.cumprod`` computes it on the CPU
  (where the official buffers are built): float32 factors, a float64 running product, each
  entry rounded to float32;
* ``q_sample`` / ``predict_x0``: ``x0 = (x_t - sqrt(1-ᾱ_t) ε) / max(sqrt(ᾱ_t), 1e-6)``, then the
  state constraint (clamp ``xy``, normalise ``(sin, cos)``);
* sampler: timesteps ``unique_consecutive(linspace(T-1, 0, n).long())`` (float32 linspace), each
  step predicts ``x0``, constrains it and moves to the previous timestep with the *predicted*
  noise, ``x_prev = sqrt(ᾱ_prev) x0 + sqrt(1-ᾱ_prev) ε̂``; the last step returns ``x0``.

States are ``[..., 4] = [x/W*2-1, y/H*2-1, sin θ, cos θ]`` (:mod:`cf2loc_jax.core.geometry`).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.core.geometry import constrain_state

NUM_TRAIN_STEPS = 1000  # T (paper, Experimental Setup; official diffusion_train_steps)
COSINE_S = 0.008  # cosine-schedule offset s (official cosine_beta_schedule)
BETA_MIN, BETA_MAX = 1e-5, 0.999  # official beta clip
SQRT_ALPHA_MIN = 1e-6  # official clamp_min on sqrt(ᾱ_t) in predict_x0_pose
NUM_TRAIN_PARTICLES = 8  # official diffusion_train_particles
NUM_SAMPLE_PARTICLES = 64  # paper §4.1 / official diffusion_val_particles
NUM_SAMPLE_STEPS = 10  # paper §4.1 / official diffusion_sample_steps
THETA_LOSS_WEIGHT = 1.0  # official diffusion_theta_loss_weight
STATE_DIM = 4

# denoise_fn(state[B, P, 4], t[B, P] int32) -> predicted noise [B, P, 4]
DenoiseFn = Callable[[jax.Array, jax.Array], jax.Array]


class Schedule(NamedTuple):
    """Per-timestep diffusion constants, float32 ``[T]`` (the official checkpoint buffers)."""

    betas: jax.Array
    alphas_cumprod: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])


def schedule_from_betas(betas: np.ndarray) -> Schedule:
    """The buffers the official module derives from float32 ``betas`` (host NumPy arithmetic)."""
    betas = np.asarray(betas, dtype=np.float32)
    alphas = (np.float32(1.0) - betas).astype(np.float32)
    # torch.cumprod on a CPU float32 tensor accumulates in double and rounds each output.
    alphas_cumprod = np.cumprod(alphas.astype(np.float64)).astype(np.float32)
    return Schedule(
        betas=jnp.asarray(betas),
        alphas_cumprod=jnp.asarray(alphas_cumprod),
        sqrt_alphas_cumprod=jnp.asarray(np.sqrt(alphas_cumprod)),
        sqrt_one_minus_alphas_cumprod=jnp.asarray(np.sqrt(np.float32(1.0) - alphas_cumprod)),
    )


def cosine_betas(num_steps: int = NUM_TRAIN_STEPS, s: float = COSINE_S) -> np.ndarray:
    """Nichol & Dhariwal cosine betas, computed in float64 and clipped like the official code."""
    steps = np.arange(num_steps + 1, dtype=np.float64)
    alpha_bar = np.cos((steps / num_steps + s) / (1.0 + s) * math.pi * 0.5) ** 2
    alpha_bar = alpha_bar / alpha_bar[0]
    betas = 1.0 - alpha_bar[1:] / alpha_bar[:-1]
    return np.clip(betas, BETA_MIN, BETA_MAX).astype(np.float32)


def cosine_schedule(num_steps: int = NUM_TRAIN_STEPS, s: float = COSINE_S) -> Schedule:
    """The official cosine schedule (T = 1000, s = 0.008)."""
    return schedule_from_betas(cosine_betas(num_steps, s))


def _at(values: jax.Array, t: jax.Array) -> jax.Array:
    """``values[t]`` with a trailing axis for broadcasting against ``[..., 4]`` states."""
    return jnp.take(values, t, axis=0)[..., None]


def q_sample(schedule: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward noising ``x_t = sqrt(ᾱ_t) x0 + sqrt(1-ᾱ_t) ε`` (``t`` int, shape ``x0.shape[:-1]``)."""
    chex.assert_equal_shape([x0, noise])
    chex.assert_shape(t, x0.shape[:-1])
    return _at(schedule.sqrt_alphas_cumprod, t) * x0 + _at(
        schedule.sqrt_one_minus_alphas_cumprod, t
    ) * noise


def predict_x0(schedule: Schedule, x_t: jax.Array, t: jax.Array, eps: jax.Array) -> jax.Array:
    """Official ``predict_x0_pose``: invert the noising with ``ε`` and constrain the state."""
    chex.assert_equal_shape([x_t, eps])
    chex.assert_shape(t, x_t.shape[:-1])
    x0 = (x_t - _at(schedule.sqrt_one_minus_alphas_cumprod, t) * eps) / jnp.maximum(
        _at(schedule.sqrt_alphas_cumprod, t), SQRT_ALPHA_MIN
    )
    return constrain_state(x0)


def ddim_timesteps(num_train_steps: int = NUM_TRAIN_STEPS, num_steps: int = NUM_SAMPLE_STEPS) -> np.ndarray:
    """``unique_consecutive(torch.linspace(T-1, 0, num_steps).long())``, descending int64.

    Reproduces torch's float32 linspace (``step = (end-start)/(n-1)`` rounded to float32; the
    first half ``start + step*i``, the second half ``end - step*(n-1-i)``), then truncation
    toward zero like ``.long()``.
    """
    if num_train_steps < 1 or num_steps < 1:
        raise ValueError(f"need num_train_steps >= 1 and num_steps >= 1, got {num_train_steps}, {num_steps}")
    start, end = np.float32(num_train_steps - 1), np.float32(0.0)
    if num_steps == 1:
        values = np.array([start], dtype=np.float32)
    else:
        step = np.float32((end - start) / np.float32(num_steps - 1))
        i = np.arange(num_steps)
        head = start + step * i.astype(np.float32)
        tail = end - step * (num_steps - 1 - i).astype(np.float32)
        values = np.where(i < num_steps // 2, head, tail).astype(np.float32)
    ts = np.trunc(values).astype(np.int64)
    keep = np.concatenate([[True], ts[1:] != ts[:-1]])
    return ts[keep]


def ddim_step(
    schedule: Schedule, x_t: jax.Array, t: jax.Array, t_prev: jax.Array, eps: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One deterministic DDIM step from ``t`` to ``t_prev`` with predicted noise ``eps``.

    Returns ``(x_prev, x0)``. ``t_prev < 0`` marks the final step, where ``x_prev = x0``.
    """
    x0 = predict_x0(schedule, x_t, t, eps)
    prev = jnp.maximum(t_prev, 0)
    x_prev = _at(schedule.sqrt_alphas_cumprod, prev) * x0 + _at(
        schedule.sqrt_one_minus_alphas_cumprod, prev
    ) * eps
    return jnp.where((t_prev < 0)[..., None], x0, x_prev), x0


def ddim_sample(
    denoise_fn: DenoiseFn, schedule: Schedule, x_T: jax.Array, timesteps: np.ndarray
) -> jax.Array:
    """Run the reverse process from ``x_T [B, P, 4]`` over static descending ``timesteps``.

    The whole loop is one ``lax.scan``, so ``denoise_fn`` is traced once: anything it closes
    over (the map keys/values of the query) is computed once for all steps. Returns the final
    constrained state ``[B, P, 4]`` (decode with :func:`cf2loc_jax.core.geometry.state_to_pose`).
    """
    chex.assert_rank(x_T, 3)
    chex.assert_axis_dimension(x_T, 2, STATE_DIM)
    timesteps = np.asarray(timesteps, dtype=np.int64)
    if timesteps.ndim != 1 or timesteps.size == 0:
        raise ValueError(f"timesteps must be a non-empty 1-d sequence, got shape {timesteps.shape}")
    if np.any(np.diff(timesteps) >= 0) or timesteps[-1] < 0 or timesteps[0] >= schedule.num_steps:
        raise ValueError(f"timesteps must strictly decrease within [0, {schedule.num_steps}): {timesteps}")
    t_prev = np.concatenate([timesteps[1:], [-1]])
    batch_shape = x_T.shape[:2]

    def body(x, ts):
        t = jnp.full(batch_shape, ts[0], dtype=jnp.int32)
        tp = jnp.full(batch_shape, ts[1], dtype=jnp.int32)
        eps = denoise_fn(x, t)
        chex.assert_equal_shape([eps, x])
        x_prev, _ = ddim_step(schedule, x, t, tp, eps.astype(x.dtype))
        return x_prev, None

    xs = jnp.asarray(np.stack([timesteps, t_prev], axis=1), dtype=jnp.int32)
    x0, _ = jax.lax.scan(body, x_T, xs)
    return x0


def sample_states(
    key: jax.Array,
    denoise_fn: DenoiseFn,
    schedule: Schedule,
    batch_size: int,
    num_particles: int = NUM_SAMPLE_PARTICLES,
    num_steps: int = NUM_SAMPLE_STEPS,
    dtype: jnp.dtype = jnp.float32,
) -> jax.Array:
    """Draw ``x_T ~ N(0, I)`` for ``batch_size x num_particles`` and run :func:`ddim_sample`."""
    x_T = jax.random.normal(key, (batch_size, num_particles, STATE_DIM), dtype)
    return ddim_sample(denoise_fn, schedule, x_T, ddim_timesteps(schedule.num_steps, num_steps))


def training_targets(
    key: jax.Array,
    x0: jax.Array,
    num_particles: int = NUM_TRAIN_PARTICLES,
    num_train_steps: int = NUM_TRAIN_STEPS,
    schedule: Schedule | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Noised training particles for clean states ``x0 [B, 4]``.

    Like the official ``diffusion_loss``: every image's state is repeated ``num_particles``
    times, each copy with its own ``t ~ U{0..T-1}`` and ``ε ~ N(0, I)``. Returns
    ``(x_t [B, P, 4], t [B, P] int32, noise [B, P, 4])``. ``schedule`` defaults to
    :func:`cosine_schedule` of ``num_train_steps``.
    """
    chex.assert_rank(x0, 2)
    chex.assert_axis_dimension(x0, 1, STATE_DIM)
    if schedule is None:
        schedule = cosine_schedule(num_train_steps)
    elif schedule.num_steps != num_train_steps:
        raise ValueError(f"schedule has {schedule.num_steps} steps, num_train_steps is {num_train_steps}")
    key_t, key_noise = jax.random.split(key)
    shape = (x0.shape[0], num_particles)
    t = jax.random.randint(key_t, shape, 0, num_train_steps, dtype=jnp.int32)
    noise = jax.random.normal(key_noise, shape + (STATE_DIM,), x0.dtype)
    x0 = jnp.broadcast_to(x0[:, None, :], shape + (STATE_DIM,))
    return q_sample(schedule, x0, t, noise), t, noise


def diffusion_loss_terms(eps_pred: jax.Array, noise: jax.Array) -> dict[str, jax.Array]:
    """The official loss parts: ``xy_noise_loss`` and ``theta_noise_loss`` (means over all entries)."""
    chex.assert_equal_shape([eps_pred, noise])
    err = jnp.square(eps_pred.astype(jnp.float32) - noise.astype(jnp.float32))
    return {"xy_noise_loss": jnp.mean(err[..., :2]), "theta_noise_loss": jnp.mean(err[..., 2:4])}


def diffusion_loss(
    eps_pred: jax.Array, noise: jax.Array, theta_weight: float = THETA_LOSS_WEIGHT
) -> jax.Array:
    """``MSE(ε̂_xy, ε_xy) + theta_weight * MSE(ε̂_sincos, ε_sincos)`` (official ``noise_loss``)."""
    terms = diffusion_loss_terms(eps_pred, noise)
    return terms["xy_noise_loss"] + theta_weight * terms["theta_noise_loss"]
