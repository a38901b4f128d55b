"""CF2Loc tracking: a particle filter over SE(2) whose proposals and likelihood come from stage 1.

Per frame, for ``B`` sequences at once, one ``jit``:

1. **Predict.** Every particle is composed with the odometry increment plus Gaussian noise
   (translation ``xy_rel * |d| + xy_abs_m``, rotation ``theta_rel * |dtheta| + theta_abs_deg``);
   a particle that lands outside the free space is killed (weight 0).
2. **Propose.** The frame's diffusion: ``num_proposals`` samples, most of them *warm-started*
   (particles drawn by weight, their states noised to DDIM step ``warm_start_step`` with
   :func:`cf2loc_jax.models.diffusion.q_sample`, then denoised with the remaining steps, as
   SDEdit does), the rest from pure noise with the whole schedule, so that a lost track recovers.
   The samples join the particles with ``proposal_share`` of the prior mass.
3. **Update.** Each particle's weight is multiplied by a per-frame likelihood from the stage-1
   model: ``"raymatch"`` (the default): F3Loc's ray-matching likelihood ``-L1 / scale`` of the
   rays of the frame's depth40 as the model's depth head predicts it (``model.depth_head``),
   read off the map's lookup table at the particle's cell and heading; ``"elbo"``: the
   denoiser's noise-prediction error at the particle's pose for a few small steps ``t`` (a
   diffusion-ELBO energy, ``-E / temperature``; the same noise for every particle, so that
   particles compare on equal terms); ``"kde"``: the kernel density of the frame's own diffusion
   samples at the particle (what stage 1's mode picking computes). Measured on the quickstart's
   validation walks (docs/sequences.md): only the first tells the truth from the model's own
   wrong samples.
4. **Resample** back to ``num_particles``: the lowest-weight ones are dropped while the effective
   sample size stays high, else systematic resampling.
5. **Estimate.** The particle with the highest weighted kernel density, one weighted mean-shift
   step, then the refiner on it (stage 2, K = 1); the confidence is the share of weight within
   ``confidence_radius_m`` and ``confidence_radius_deg`` of the estimate.

No Python loop runs over particles; the only loops are over the (static) DDIM steps and ELBO
steps. Shapes: poses ``[B, N, 3]`` in pixels (the project's pose convention), weights as logs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.core import geometry
from cf2loc_jax.evaluation import raymatch
from cf2loc_jax.localization import inference
from cf2loc_jax.models import diffusion, kde
from cf2loc_jax.models.refiner import DenseRefiner
from cf2loc_jax.models.stage1 import Stage1Model
from cf2loc_jax.tracking.histogram import Grids

LIKELIHOODS = ("raymatch", "elbo", "kde")
NEG_INF = -1e30  # log weight of a killed particle (finite: keeps logsumexp and gradients NaN-free)


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Settings of the CF2Loc particle tracker (config section ``tracking``)."""

    num_particles: int = 1024  # N, the filter's particles
    num_proposals: int = 32  # diffusion samples per frame (warm-started + fresh)
    init_uniform: int = 4096  # first frame: this many uniform poses in the free space join the cold samples
    fresh_fraction: float = 0.25  # share of the proposals drawn from pure noise (recovery)
    warm_start_step: int = 5  # warm proposals start at this index of the DDIM schedule (0 = pure noise)
    proposal_share: float = 0.05  # prior mass of the frame's proposals against the propagated particles
    likelihood: str = "raymatch"
    # log-likelihood = raymatch_weight * F3Loc's -L1 / scale: 20, the best of 5, 20, 80 on the literal-plan dev
    # walks (an earlier CNN model's synthetic validation walks preferred 5 of 1, 5, 20; docs/tracking.md)
    raymatch_weight: float = 20.0
    elbo_timesteps: tuple[int, ...] = (50, 150)  # diffusion steps of the ELBO energy
    temperature: float = 0.05  # elbo: log-likelihood = -energy / temperature
    kde_floor: float = 1e-3  # the kde likelihood's floor, as a share of one sample's kernel peak
    xy_rel: float = 0.1  # motion noise: translation sigma = xy_rel * |d| + xy_abs_m
    xy_abs_m: float = 0.05
    theta_rel: float = 0.1  # rotation sigma = theta_rel * |dtheta| + theta_abs_deg
    theta_abs_deg: float = 2.0
    resample_ess: float = 0.5  # systematic resampling below this effective sample size share
    sigma_m: float = kde.SIGMA_M  # kernel of the estimate and of the kde likelihood
    sigma_deg: float = kde.SIGMA_DEG
    confidence_radius_m: float = 1.0
    confidence_radius_deg: float = 30.0
    mode_share: float = 0.05  # a mode counts when it holds this share of the weight
    max_modes: int = 8
    refine: bool = True  # the refiner on the estimate (needs a refiner run)

    def __post_init__(self):
        if self.likelihood not in LIKELIHOODS:
            raise ValueError(f"tracking.likelihood must be one of {LIKELIHOODS}, got {self.likelihood!r}")
        if not (1 <= self.num_proposals and 1 <= self.num_particles):
            raise ValueError("tracking.num_particles and num_proposals must be at least 1")
        if not 0.0 <= self.fresh_fraction <= 1.0 or not 0.0 < self.proposal_share < 1.0:
            raise ValueError("tracking.fresh_fraction must be in [0, 1] and proposal_share in (0, 1)")
        for name, low in (("num_particles", 1), ("num_proposals", 1), ("init_uniform", 0), ("warm_start_step", 0),
                          ("max_modes", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"tracking.{name} must be an integer >= {low}, got {v!r}")
        for name in ("raymatch_weight", "temperature", "sigma_m", "sigma_deg", "confidence_radius_m",
                     "confidence_radius_deg", "xy_rel", "xy_abs_m", "theta_rel", "theta_abs_deg", "kde_floor",
                     "resample_ess", "mode_share"):
            v = getattr(self, name)
            positive = name not in ("xy_rel", "xy_abs_m", "theta_rel", "theta_abs_deg", "resample_ess")
            if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                    or (v <= 0 if positive else v < 0)):
                raise ValueError(f"tracking.{name} must be a finite number {'> 0' if positive else '>= 0'}, got {v!r}")
        if self.resample_ess > 1 or self.mode_share > 1:
            raise ValueError("tracking.resample_ess and mode_share are shares: at most 1")
        steps = self.elbo_timesteps
        if (not isinstance(steps, tuple) or not steps
                or not all(isinstance(t, int) and not isinstance(t, bool) and t >= 0 for t in steps)):
            raise ValueError(f"tracking.elbo_timesteps must be a non-empty list of diffusion steps >= 0, got {steps!r}")

    @property
    def num_fresh(self) -> int:
        return int(round(self.fresh_fraction * self.num_proposals))


class TrackState(NamedTuple):
    """The filter's belief: particles ``[B, N, 3]`` px and their normalised log weights ``[B, N]``."""

    particles: jax.Array
    log_weights: jax.Array


class FrameInputs(NamedTuple):
    """One frame of ``B`` sequences: the stage-1 batch fields, the full map for the refiner's
    crops ``[B, H, W, 1]``, the free-space mask ``[B, H, W]`` (both padded to one size) and, for
    the ``raymatch`` likelihood, the maps' lookup tables (:class:`~cf2loc_jax.tracking.histogram.Grids`)."""

    image: jax.Array
    floorplan: jax.Array
    wh: jax.Array
    resolution: jax.Array
    full_map: jax.Array
    free: jax.Array
    grids: Grids | None = None
    image_grid: jax.Array | None = None  # the photo's Stage1Model.image_grid, when computed once outside


class FrameOutput(NamedTuple):
    """Per sequence: the estimate before and after the refiner ``[B, 3]``, confidence ``[B]``,
    number of modes ``[B]`` and the frame's diffusion proposals ``[B, M, 3]``."""

    coarse: jax.Array
    pose: jax.Array
    confidence: jax.Array
    num_modes: jax.Array
    proposals: jax.Array


def normalize(log_w: jax.Array) -> jax.Array:
    return log_w - jax.scipy.special.logsumexp(log_w, axis=-1, keepdims=True)


def in_free_space(free: jax.Array, poses: jax.Array) -> jax.Array:
    """Whether each pose's pixel ``[B, N]`` lies in ``free [B, H, W]`` (outside the raster: no)."""
    h, w = free.shape[1:]
    col = jnp.floor(poses[..., 0]).astype(jnp.int32)
    row = jnp.floor(poses[..., 1]).astype(jnp.int32)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    got = jax.vmap(lambda f, r, c: f[r, c])(free, jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1))
    return inside & got


def uniform_free_poses(free: jax.Array, wh: jax.Array, key: jax.Array, n: int, tries: int = 8) -> jax.Array:
    """``n`` poses ``[B, n, 3]`` uniform over each free mask ``[B, H, W]`` and all headings (rejection
    sampling with ``tries * n`` candidates within each map's own ``wh [B, 2]`` px, so padding the
    masks changes nothing; a mask too small for that keeps some outside)."""
    b = free.shape[0]
    chex.assert_shape(wh, (b, 2))
    k_xy, k_th, k_pick = jax.random.split(key, 3)
    xy = jax.random.uniform(k_xy, (b, tries * n, 2)) * wh[:, None, :]
    th = jax.random.uniform(k_th, (b, tries * n, 1), maxval=2.0 * math.pi)
    cand = jnp.concatenate([xy, th], -1)
    rank = in_free_space(free, cand) + jax.random.uniform(k_pick, cand.shape[:2], maxval=0.5)
    idx = jax.lax.top_k(rank, n)[1]
    return jnp.take_along_axis(cand, idx[..., None], axis=1)


def predict(particles: jax.Array, odometry_px: jax.Array, resolution: jax.Array, key: jax.Array,
            cfg: TrackerConfig) -> jax.Array:
    """Motion update: ``particles [B, N, 3] ⊕ (odometry [B, 3] + noise)``; translations in px."""
    d_px = jnp.hypot(odometry_px[:, 0], odometry_px[:, 1])[:, None]
    sigma_xy = cfg.xy_rel * d_px + cfg.xy_abs_m / resolution[:, None]
    sigma_th = cfg.theta_rel * jnp.abs(odometry_px[:, 2:3]) + math.radians(cfg.theta_abs_deg)
    n = jax.random.normal(key, particles.shape)
    step = odometry_px[:, None, :] + n * jnp.stack([sigma_xy, sigma_xy, sigma_th], -1)
    return geometry.compose(particles, step)


def systematic_indices(log_w: jax.Array, key: jax.Array, n: int) -> jax.Array:
    """``n`` systematic-resampling draws ``[B, n]`` from each row's weights ``exp(log_w) [B, M]``."""
    b = log_w.shape[0]
    cdf = jnp.cumsum(jnp.exp(normalize(log_w)), axis=-1)
    u = (jax.random.uniform(key, (b, 1)) + jnp.arange(n)[None, :]) / n
    idx = jax.vmap(jnp.searchsorted)(cdf, u)
    return jnp.minimum(idx, log_w.shape[-1] - 1)


def effective_share(log_w: jax.Array) -> jax.Array:
    """Effective sample size over the particle count, ``[B]`` in ``(0, 1]``."""
    w = jnp.exp(normalize(log_w))
    return 1.0 / (jnp.sum(w * w, axis=-1) * log_w.shape[-1])


def _ddim(model: Stage1Model, variables: Any, context: Any, x: jax.Array, timesteps: np.ndarray,
          schedule: diffusion.Schedule) -> jax.Array:
    def denoise(state, t):
        return model.apply(variables, state, t, context, method=Stage1Model.denoise)

    return diffusion.ddim_sample(denoise, schedule, x, timesteps)


def propose(model: Stage1Model, variables: Any, context: Any, state: TrackState | None, wh: jax.Array,
            key: jax.Array, sampler: inference.SamplerConfig, cfg: TrackerConfig) -> jax.Array:
    """The frame's diffusion samples ``[B, M, 3]`` px: warm-started from the particles (drawn by
    weight) and fresh from noise; without a state (the first frame) a cold stage-1 query
    (``sampler.num_particles`` fresh samples)."""
    schedule = diffusion.cosine_schedule(sampler.num_train_steps, sampler.cosine_s)
    timesteps = diffusion.ddim_timesteps(sampler.num_train_steps, sampler.num_steps)
    b = wh.shape[0]
    k_fresh, k_pick, k_noise = jax.random.split(key, 3)
    n_fresh = sampler.num_particles if state is None else cfg.num_fresh
    out = []
    if n_fresh:
        x_T = jax.random.normal(k_fresh, (b, n_fresh, diffusion.STATE_DIM))
        out.append(_ddim(model, variables, context, x_T, timesteps, schedule))
    n_warm = 0 if state is None else cfg.num_proposals - n_fresh
    if n_warm:
        start = min(cfg.warm_start_step, len(timesteps) - 1)
        idx = systematic_indices(state.log_weights, k_pick, n_warm)
        x0 = geometry.pose_to_state(jnp.take_along_axis(state.particles, idx[..., None], axis=1), wh[:, None, :])
        t = jnp.full((b, n_warm), int(timesteps[start]), jnp.int32)
        x_t = diffusion.q_sample(schedule, x0, t, jax.random.normal(k_noise, x0.shape))
        out.append(_ddim(model, variables, context, x_t, timesteps[start:], schedule))
    states = jnp.concatenate(out, axis=1)
    return geometry.state_to_pose(states, wh[:, None, :])


def elbo_log_likelihood(model: Stage1Model, variables: Any, context: Any, poses: jax.Array, wh: jax.Array,
                        key: jax.Array, sampler: inference.SamplerConfig, cfg: TrackerConfig) -> jax.Array:
    """``-E(x) / temperature`` ``[B, N]`` with ``E`` the mean squared noise-prediction error over
    ``cfg.elbo_timesteps`` (one shared noise draw per step and sequence)."""
    schedule = diffusion.cosine_schedule(sampler.num_train_steps, sampler.cosine_s)
    x0 = geometry.pose_to_state(poses, wh[:, None, :])
    b, n = poses.shape[:2]
    energy = jnp.zeros((b, n), jnp.float32)
    for i, step in enumerate(cfg.elbo_timesteps):  # a few static steps, not particles
        eps = jax.random.normal(jax.random.fold_in(key, i), (b, 1, diffusion.STATE_DIM))
        eps = jnp.broadcast_to(eps, x0.shape)
        t = jnp.full((b, n), step, jnp.int32)
        x_t = diffusion.q_sample(schedule, x0, t, eps)
        pred = model.apply(variables, x_t, t, context, method=Stage1Model.denoise)
        energy = energy + jnp.sum(jnp.square(pred - eps), axis=-1)
    return -energy / (len(cfg.elbo_timesteps) * cfg.temperature)


def kde_log_likelihood(poses: jax.Array, samples: jax.Array, resolution: jax.Array, cfg: TrackerConfig) -> jax.Array:
    """``log(mean_j K(x, s_j) + floor)`` ``[B, N]``: the frame's sample density at each particle."""
    k = kde.kernel_weights(poses, samples, resolution, cfg.sigma_m, cfg.sigma_deg)
    return jnp.log(jnp.mean(k, axis=-1) + cfg.kde_floor)


def raymatch_log_likelihood(poses: jax.Array, query_rays: jax.Array, grids: Grids, rcfg: raymatch.RayMatchConfig,
                            weight: float) -> jax.Array:
    """``weight * -sum_k |T[cell, (o + off_k) mod O] - ray_k| / scale`` ``[B, N]`` at each pose's
    nearest table corner and heading bin (F3Loc's cost, :func:`raymatch.loglik_volume`)."""
    rows, cols, orn = grids.table.shape[1:]
    col = jnp.clip(jnp.round(poses[..., 0] / grids.step_px[:, None] - grids.c0[:, None]).astype(jnp.int32), 0, cols - 1)
    row = jnp.clip(jnp.round(poses[..., 1] / grids.step_px[:, None] - grids.r0[:, None]).astype(jnp.int32), 0, rows - 1)
    o = jnp.round(poses[..., 2] / (2.0 * math.pi / orn)).astype(jnp.int32) % orn
    cost = jnp.zeros(poses.shape[:2], jnp.float32)
    take = jax.vmap(lambda t, r, c, oo: t[r, c, oo])
    for k, off in enumerate(raymatch.ray_offsets(rcfg)):  # V static rays, not particles
        ranges = take(grids.table, row, col, (o + off) % orn)
        cost = cost + jnp.abs(jnp.minimum(ranges, rcfg.max_range_m) - query_rays[:, k:k + 1])
    return -weight * cost / rcfg.likelihood_scale


def log_likelihood(model, variables, context, encoding, poses, samples, inputs: FrameInputs, key, sampler, cfg,
                   ray_sign: int) -> jax.Array:
    """The per-frame log-likelihood ``[B, N]`` of ``cfg.likelihood`` at ``poses``."""
    if cfg.likelihood == "raymatch":
        depth = model.apply(variables, encoding.image_tokens, method=Stage1Model.predict_depth)
        rcfg = raymatch.RayMatchConfig()
        return raymatch_log_likelihood(poses, raymatch.depth_to_rays(depth, rcfg, ray_sign), inputs.grids, rcfg,
                                       cfg.raymatch_weight)
    if cfg.likelihood == "elbo":
        return elbo_log_likelihood(model, variables, context, poses, inputs.wh, key, sampler, cfg)
    return kde_log_likelihood(poses, samples, inputs.resolution, cfg)


def weighted_density(poses: jax.Array, log_w: jax.Array, resolution: jax.Array, cfg: TrackerConfig) -> jax.Array:
    """``Σ_j w_j K(x_i, x_j)`` ``[B, N]``."""
    k = kde.kernel_weights(poses, poses, resolution, cfg.sigma_m, cfg.sigma_deg)
    return jnp.einsum("bij,bj->bi", k, jnp.exp(normalize(log_w)))


def near(poses: jax.Array, centre: jax.Array, resolution: jax.Array, radius_m: float, radius_deg: float) -> jax.Array:
    """Whether each pose ``[B, N]`` lies within the radii of ``centre [B, 3]``."""
    d = jnp.hypot(poses[..., 0] - centre[:, None, 0], poses[..., 1] - centre[:, None, 1]) * resolution[:, None]
    dth = jnp.abs(geometry.angle_diff(poses[..., 2], centre[:, None, 2]))
    return (d <= radius_m) & (dth <= math.radians(radius_deg))


def estimate(state: TrackState, resolution: jax.Array, cfg: TrackerConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The weighted KDE's best particle after one weighted mean-shift step ``[B, 3]``, the share of
    weight near it ``[B]`` and the number of modes holding ``mode_share`` of the weight ``[B]``."""
    p, log_w = state.particles, state.log_weights
    w = jnp.exp(normalize(log_w))
    dens = weighted_density(p, log_w, resolution, cfg)
    best = jnp.take_along_axis(p, jnp.argmax(dens, -1)[:, None, None], axis=1)  # [B, 1, 3]
    k = kde.kernel_weights(best, p, resolution, cfg.sigma_m, cfg.sigma_deg)[:, 0] * w  # [B, N]
    total = jnp.maximum(jnp.sum(k, -1), jnp.finfo(k.dtype).tiny)
    xy = jnp.einsum("bn,bnc->bc", k, p[..., :2]) / total[:, None]
    th = jnp.arctan2(jnp.sum(k * jnp.sin(p[..., 2]), -1), jnp.sum(k * jnp.cos(p[..., 2]), -1))
    pose = jnp.concatenate([xy, geometry.wrap_angle(th)[:, None]], -1)
    conf = jnp.sum(jnp.where(near(p, pose, resolution, cfg.confidence_radius_m, cfg.confidence_radius_deg), w, 0.0), -1)
    return pose, conf, count_modes(p, w, dens, resolution, cfg)


def count_modes(p: jax.Array, w: jax.Array, dens: jax.Array, resolution: jax.Array, cfg: TrackerConfig) -> jax.Array:
    """Greedy non-maximum suppression on the weighted density: peaks whose neighbourhood (the
    confidence radii) holds at least ``mode_share`` of the weight, at most ``max_modes``."""

    def body(_, carry):
        alive, count = carry
        i = jnp.argmax(jnp.where(alive, dens, -1.0), -1)
        centre = jnp.take_along_axis(p, i[:, None, None], axis=1)[:, 0]
        hood = near(p, centre, resolution, cfg.confidence_radius_m, cfg.confidence_radius_deg)
        mass = jnp.sum(jnp.where(hood & alive, w, 0.0), -1)
        count = count + ((mass >= cfg.mode_share) & jnp.any(alive, -1)).astype(jnp.int32)
        return alive & ~hood, count

    alive = jnp.ones(w.shape, bool)
    return jax.lax.fori_loop(0, cfg.max_modes, body, (alive, jnp.zeros(w.shape[:1], jnp.int32)))[1]


def resample(particles: jax.Array, log_w: jax.Array, key: jax.Array, cfg: TrackerConfig) -> TrackState:
    """``[B, N + M]`` weighted particles -> ``[B, N]``: keep the heaviest ``N`` while the kept set's
    effective share stays above ``resample_ess``, else systematic resampling (equal weights)."""
    n = cfg.num_particles
    top_w, top_i = jax.lax.top_k(log_w, n)
    kept = TrackState(jnp.take_along_axis(particles, top_i[..., None], axis=1), normalize(top_w))
    idx = systematic_indices(log_w, key, n)
    drawn = TrackState(jnp.take_along_axis(particles, idx[..., None], axis=1), jnp.full(top_w.shape, -math.log(n)))
    ok = (effective_share(kept.log_weights) >= cfg.resample_ess)[:, None]
    return TrackState(jnp.where(ok[..., None], kept.particles, drawn.particles),
                      jnp.where(ok, kept.log_weights, drawn.log_weights))


def track_frame(stage1: Stage1Model, refiner: DenseRefiner | None, variables: Any, state: TrackState | None,
                odometry_px: jax.Array | None, inputs: FrameInputs, key: jax.Array,
                sampler: inference.SamplerConfig, cfg: TrackerConfig, map_resolution: float,
                ray_sign: int = 1) -> tuple[TrackState, FrameOutput]:
    """One frame for ``B`` sequences; ``state=None`` starts the tracks (the first frame).
    ``variables = {"stage1": ..., "refiner": ...}``; ``map_resolution`` (m/px) is static (the
    refiner's crop size in pixels), as is ``ray_sign`` (the layout's depth column order)."""
    b = inputs.image.shape[0]
    chex.assert_shape(inputs.wh, (b, 2))
    v1 = variables["stage1"]
    k_motion, k_prop, k_lik, k_res, k_uni = jax.random.split(key, 5)
    encoding = stage1.apply(v1, inputs.image if inputs.image_grid is None else None, inputs.floorplan,
                            image_grid=inputs.image_grid, method=Stage1Model.encode)
    context = stage1.apply(v1, encoding, inputs.wh, inputs.resolution, method=Stage1Model.context)
    if state is not None:
        chex.assert_shape(odometry_px, (b, 3))
        moved = predict(state.particles, odometry_px, inputs.resolution, k_motion, cfg)
        alive = in_free_space(inputs.free, moved)
        state = TrackState(moved, normalize(jnp.where(alive, state.log_weights, NEG_INF)))
    samples = propose(stage1, v1, context, state, inputs.wh, k_prop, sampler, cfg)
    m = samples.shape[1]
    if state is None:
        pool = samples
        if cfg.init_uniform:
            pool = jnp.concatenate([samples, uniform_free_poses(inputs.free, inputs.wh, k_uni, cfg.init_uniform)], axis=1)
        prior = jnp.full(pool.shape[:2], -math.log(pool.shape[1]))
    else:
        pool = jnp.concatenate([state.particles, samples], axis=1)
        prior = jnp.concatenate([state.log_weights + math.log1p(-cfg.proposal_share),
                                 jnp.full((b, m), math.log(cfg.proposal_share / m))], axis=1)
    prior = jnp.where(in_free_space(inputs.free, pool), prior, NEG_INF)
    log_w = normalize(prior + log_likelihood(stage1, v1, context, encoding, pool, samples, inputs, k_lik, sampler, cfg,
                                             ray_sign))
    if state is None and pool.shape[1] < cfg.num_particles:
        reps = -(-cfg.num_particles // pool.shape[1])
        pool, log_w = jnp.tile(pool, (1, reps, 1)), normalize(jnp.tile(log_w, (1, reps)))
    new = resample(pool, log_w, k_res, cfg)
    coarse, conf, modes = estimate(new, inputs.resolution, cfg)
    pose = coarse
    if refiner is not None and cfg.refine:
        tokens = encoding.image_tokens
        if refiner.config.own_image_branch:
            tokens = refiner.apply(variables["refiner"], inputs.image, method=DenseRefiner.encode_image)
        local = inference.candidate_crops(refiner, inputs.full_map, coarse[:, None], map_resolution)
        fine = inference.refine(refiner, variables["refiner"], local, coarse[:, None], jnp.ones((b, 1), bool),
                                inputs.wh, inputs.resolution, tokens)
        pose = fine.pose
    return new, FrameOutput(coarse, pose, conf, modes, samples)
