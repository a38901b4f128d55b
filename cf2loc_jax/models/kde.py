"""SE(2) kernel density over pose particles, and picking candidate modes from it.

The kernel is the official one (``PoseQueryDiffusionLocalizer.select_pose_mode``): for poses in
map pixels ``(x, y, θ)`` and a resolution in m/px,

    K(a, b) = exp(-0.5 * (|a_xy - b_xy|_m² / σ_m² + wrap(a_θ - b_θ)² / σ_θ²)),

with the paper's bandwidths (Experimental Setup: 0.75 m, 20°); ``density_i = Σ_j K(p_i, p_j)``
(self included, unnormalised), so densities are kernel-weighted particle counts.

Two ways to pick ``k`` candidates, selected by :func:`select_modes`'s ``method``:

* ``"top_k"`` (official): the ``k`` particles of highest density; ``k = 1`` is the official
  stage-1 pose (``argmax``, ties to the first particle).
* ``"mean_shift"`` (the paper's "density local maxima"): Gaussian mean-shift from every particle
  for a fixed number of iterations (weighted mean for ``xy``, weighted circular mean for ``θ``),
  greedy non-maximum suppression of the end points in order of their density, and the ``k``
  densest survivors. Fixed shapes: fewer than ``k`` modes are padded with ``valid = False``.

Two baselines without mode selection, for the paper's Table 3 ablation (``bin/ablate``):

* ``"mean"``: the average of the particles (arithmetic ``xy``, circular ``θ``), "naively
  averaging diffusion samples"; one candidate, the other ``k - 1`` padded as invalid.
* ``"first"``: the first ``k`` particles as drawn (single diffusion samples).

Everything is batched over a leading query axis ``B``, vectorised and ``jit``-able.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from cf2loc_jax.core.geometry import angle_diff, wrap_angle

SIGMA_M = 0.75  # spatial bandwidth, metres (paper, Experimental Setup; official diffusion_mode_sigma_m)
SIGMA_DEG = 20.0  # angular bandwidth, degrees (paper, Experimental Setup; official diffusion_mode_sigma_deg)
MIN_BANDWIDTH_SQ = 1e-6  # official guard: squared bandwidths are clamped to at least this
NUM_MODES = 1  # K (paper, Parametric Studies: K = 1 suffices; official --top-k default)
# Not given in the paper (it only says "density local maxima"): our defaults.
MEAN_SHIFT_ITERS = 10  # Gaussian mean-shift contracts a cluster of spread s by s²/(s²+σ²) per step
# Two equal kernels give two maxima only when more than 2σ apart, so a 1σ radius merges the
# mean-shift end points of one maximum and keeps distinct maxima apart.
NMS_RADIUS_M = SIGMA_M
NMS_RADIUS_DEG = SIGMA_DEG
MODE_METHODS = ("top_k", "mean_shift", "mean", "first")


class Modes(NamedTuple):
    """Candidate modes, best first: poses ``[B, k, 3]`` (pixels, θ in [0, 2π)), their KDE
    density ``[B, k]`` (same unit as :func:`kde_density`, 0 where invalid) and ``valid [B, k]``."""

    poses: jax.Array
    density: jax.Array
    valid: jax.Array


def _resolution(resolution: float | jax.Array, batch: int, dtype) -> jax.Array:
    """Resolution (m/px), a scalar or one per query, as ``[B or 1, 1, 1]``."""
    r = jnp.asarray(resolution, dtype=dtype)
    if r.ndim == 0:
        return r.reshape(1, 1, 1)
    if r.shape != (batch,):
        raise ValueError(f"resolution must be a scalar or have shape ({batch},), got {r.shape}")
    return r.reshape(batch, 1, 1)


def _pairwise(a: jax.Array, b: jax.Array, resolution: float | jax.Array) -> tuple[jax.Array, jax.Array]:
    """Squared distances in metres and wrapped heading differences of all pairs: ``[B, Na, Nb]``.

    ``x`` and ``y`` are differenced separately: a reduction over a size-2 axis is slow in XLA.
    """
    chex.assert_rank([a, b], 3)
    chex.assert_axis_dimension(a, 2, 3)
    chex.assert_axis_dimension(b, 2, 3)
    chex.assert_equal_shape_prefix([a, b], 1)
    res = _resolution(resolution, a.shape[0], a.dtype)
    dx = (a[:, :, None, 0] - b[:, None, :, 0]) * res
    dy = (a[:, :, None, 1] - b[:, None, :, 1]) * res
    return dx * dx + dy * dy, angle_diff(a[:, :, None, 2], b[:, None, :, 2])


def kernel_weights(
    a: jax.Array,
    b: jax.Array,
    resolution: float | jax.Array,
    sigma_m: float = SIGMA_M,
    sigma_deg: float = SIGMA_DEG,
) -> jax.Array:
    """``K(a_i, b_j)`` for poses ``a [B, Na, 3]`` and ``b [B, Nb, 3]`` in pixels: ``[B, Na, Nb]``."""
    dist_sq, dtheta = _pairwise(a, b, resolution)
    sigma_m_sq = jnp.maximum(jnp.square(sigma_m), MIN_BANDWIDTH_SQ)
    sigma_t_sq = jnp.maximum(jnp.square(jnp.deg2rad(sigma_deg)), MIN_BANDWIDTH_SQ)
    return jnp.exp(-0.5 * (dist_sq / sigma_m_sq + jnp.square(dtheta) / sigma_t_sq))


def kde_density(
    poses_px: jax.Array,
    resolution: float | jax.Array,
    sigma_m: float = SIGMA_M,
    sigma_deg: float = SIGMA_DEG,
) -> jax.Array:
    """Official particle density ``Σ_j K(p_i, p_j)`` (self included) for ``[B, P, 3]``: ``[B, P]``."""
    return jnp.sum(kernel_weights(poses_px, poses_px, resolution, sigma_m, sigma_deg), axis=-1)


def _check_k(k: int, num_particles: int) -> None:
    if not 1 <= k <= num_particles:
        raise ValueError(f"k must be in [1, {num_particles}] (the particle count), got {k}")


def select_top_k(poses: jax.Array, density: jax.Array, k: int = NUM_MODES) -> tuple[jax.Array, jax.Array]:
    """The ``k`` densest particles, densest first (ties: lower index first, as ``torch.argmax``)."""
    chex.assert_rank([poses, density], [3, 2])
    chex.assert_equal_shape_prefix([poses, density], 2)
    _check_k(k, poses.shape[1])
    top_density, idx = jax.lax.top_k(density, k)
    return jnp.take_along_axis(poses, idx[..., None], axis=1), top_density


def mean_shift(
    poses: jax.Array,
    resolution: float | jax.Array,
    sigma_m: float = SIGMA_M,
    sigma_deg: float = SIGMA_DEG,
    iters: int = MEAN_SHIFT_ITERS,
) -> jax.Array:
    """Move a copy of every particle uphill on the KDE for ``iters`` Gaussian mean-shift steps.

    Each step replaces a point by the kernel-weighted mean of the particles around it: the
    arithmetic mean for ``xy`` and the circular mean ``atan2(Σ w sin θ, Σ w cos θ)`` for ``θ``.
    """
    # Everything the weighted means need, so one matmul per step: [x, y, sin θ, cos θ].
    features = jnp.stack([poses[..., 0], poses[..., 1], jnp.sin(poses[..., 2]), jnp.cos(poses[..., 2])], -1)

    def step(_, points):
        w = kernel_weights(points, poses, resolution, sigma_m, sigma_deg)  # [B, P, P]
        total = jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), jnp.finfo(w.dtype).tiny)
        sums = jnp.einsum("bij,bjc->bic", w, features)
        theta = wrap_angle(jnp.arctan2(sums[..., 2], sums[..., 3]))
        return jnp.concatenate([sums[..., :2] / total, theta[..., None]], axis=-1)

    return jax.lax.fori_loop(0, iters, step, poses)


def _nms_top_k(
    peaks: jax.Array,
    density: jax.Array,
    resolution: float | jax.Array,
    k: int,
    radius_m: float,
    radius_deg: float,
) -> Modes:
    """Greedy non-maximum suppression, stopped after ``k`` survivors.

    Each of ``k`` rounds takes the densest end point left (ties: lowest index) and drops every
    end point within the NMS radius of it, itself included: the same survivors, in the same
    order, as visiting all end points by decreasing density and keeping those far from every
    kept one, but with ``k`` rounds instead of a sort and ``P`` rounds.
    """

    def pick(score, _):
        i = jnp.argmax(score, axis=-1)[:, None]  # [B, 1]
        best = jnp.take_along_axis(score, i, axis=1)[:, 0]
        chosen = jnp.take_along_axis(peaks, i[..., None], axis=1)  # [B, 1, 3]
        dist_sq, dtheta = (v[:, 0] for v in _pairwise(chosen, peaks, resolution))
        close = dist_sq / jnp.square(radius_m) + jnp.square(dtheta / jnp.deg2rad(radius_deg)) <= 1.0
        valid = best > -jnp.inf
        return jnp.where(close, -jnp.inf, score), (chosen[:, 0], jnp.where(valid, best, 0.0), valid)

    _, (modes, mode_density, valid) = jax.lax.scan(pick, density, length=k)
    modes, mode_density, valid = (jnp.swapaxes(v, 0, 1) for v in (modes, mode_density, valid))
    modes = jnp.where(valid[..., None], modes, modes[:, :1])  # pad with the best mode
    return Modes(modes, mode_density, valid)


def find_modes(
    poses: jax.Array,
    resolution: float | jax.Array,
    sigma_m: float = SIGMA_M,
    sigma_deg: float = SIGMA_DEG,
    k: int = NUM_MODES,
    iters: int = MEAN_SHIFT_ITERS,
    nms_radius_m: float = NMS_RADIUS_M,
    nms_radius_deg: float = NMS_RADIUS_DEG,
) -> Modes:
    """The ``k`` densest local maxima of the particle KDE, found by mean-shift + NMS.

    Two mean-shift end points are merged (the less dense one dropped) when
    ``(|Δxy|_m / nms_radius_m)² + (|Δθ| / nms_radius_deg)² <= 1``, so modes that differ only in
    heading stay apart. ``density`` is the KDE (:func:`kde_density`'s unit) at each mode.
    """
    chex.assert_rank(poses, 3)
    chex.assert_axis_dimension(poses, 2, 3)
    _check_k(k, poses.shape[1])
    peaks = mean_shift(poses, resolution, sigma_m, sigma_deg, iters)
    density = jnp.sum(kernel_weights(peaks, poses, resolution, sigma_m, sigma_deg), axis=-1)
    return _nms_top_k(peaks, density, resolution, k, nms_radius_m, nms_radius_deg)


def particle_mean(poses: jax.Array) -> jax.Array:
    """The average pose ``[B, 3]`` of particles ``[B, P, 3]``: mean ``xy``, circular mean ``θ``."""
    chex.assert_rank(poses, 3)
    theta = jnp.arctan2(jnp.mean(jnp.sin(poses[..., 2]), -1), jnp.mean(jnp.cos(poses[..., 2]), -1))
    return jnp.concatenate([jnp.mean(poses[..., :2], axis=1), wrap_angle(theta)[:, None]], axis=-1)


def _baseline_modes(poses: jax.Array, resolution: float | jax.Array, method: str, k: int, sigma_m: float,
                    sigma_deg: float) -> Modes:
    """``"mean"`` or ``"first"`` candidates (no mode selection), with their KDE density."""
    _check_k(k, poses.shape[1])
    if method == "mean":
        mean = jnp.repeat(particle_mean(poses)[:, None], k, axis=1)
        valid = jnp.broadcast_to(jnp.arange(k) == 0, mean.shape[:2])
    else:
        mean, valid = poses[:, :k], jnp.ones(poses.shape[:1] + (k,), dtype=bool)
    density = jnp.sum(kernel_weights(mean, poses, resolution, sigma_m, sigma_deg), axis=-1)
    return Modes(mean, jnp.where(valid, density, 0.0), valid)


def select_modes(
    poses: jax.Array,
    resolution: float | jax.Array,
    method: str = "top_k",
    k: int = NUM_MODES,
    sigma_m: float = SIGMA_M,
    sigma_deg: float = SIGMA_DEG,
    iters: int = MEAN_SHIFT_ITERS,
    nms_radius_m: float = NMS_RADIUS_M,
    nms_radius_deg: float = NMS_RADIUS_DEG,
) -> Modes:
    """Candidate poses for the refiner by ``method`` (a config string, one of :data:`MODE_METHODS`).

    ``"top_k"`` ignores ``iters`` and the NMS radii; its candidates are always valid; so are
    ``"first"``'s, while ``"mean"`` has one valid candidate.
    """
    if method == "top_k":
        density = kde_density(poses, resolution, sigma_m, sigma_deg)
        top_poses, top_density = select_top_k(poses, density, k)
        return Modes(top_poses, top_density, jnp.ones(top_density.shape, dtype=bool))
    if method == "mean_shift":
        return find_modes(poses, resolution, sigma_m, sigma_deg, k, iters, nms_radius_m, nms_radius_deg)
    if method in ("mean", "first"):
        return _baseline_modes(poses, resolution, method, k, sigma_m, sigma_deg)
    raise ValueError(f"unknown mode selection method {method!r}; expected one of {MODE_METHODS}")
