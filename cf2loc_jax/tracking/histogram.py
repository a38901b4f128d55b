"""The F3Loc-style SE(2) histogram filter: the sequential baseline CF2Loc tracking is compared with.

F3Loc (Chen et al., CVPR 2024, ``utils/localization_utils.py`` and its sequential evaluation)
keeps a belief over a grid of cells x orientations (here the ray-matching lookup table's grid,
:mod:`cf2loc_jax.evaluation.raymatch`: 0.1 m corners x 36 headings by default) and per frame

1. **moves** it by the odometry: orientation channel ``o`` is shifted by the increment rotated
   into heading ``o`` (bilinear), the channels by ``dtheta`` (linear, circular), then blurred by
   a Gaussian whose widths grow with the motion (``xy_rel * |d| + xy_abs_m``,
   ``theta_rel * |dtheta| + theta_abs_deg``);
2. **observes**: multiplies it by ray matching's likelihood ``exp(-L1 / 40)`` of the frame's
   depth40 (the stage-1 depth head's, or the true one: the oracle), cells outside the free space
   held at zero;
3. **estimates** the argmax cell and heading; confidence = the belief's share within
   ``confidence_radius_m`` and ``confidence_radius_deg`` of it.

``B`` sequences run at once on tables padded to one shape (padding cells never hold belief).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.evaluation import raymatch

TINY = 1e-30


@dataclasses.dataclass(frozen=True)
class HistogramConfig:
    """Settings of the histogram filter (config section ``tracking.histogram``)."""

    raymatch: raymatch.RayMatchConfig = raymatch.RayMatchConfig()
    # log-likelihood = weight * F3Loc's -L1 / scale; 1 is F3Loc's, too flat to accumulate evidence on
    # apartment walks (docs/tracking.md): 64, the best (and largest) of 1, 4, 16, 64 on the literal-plan dev walks
    likelihood_weight: float = 64.0
    xy_rel: float = 0.1  # motion blur: sigma_xy = xy_rel * |d| + xy_abs_m
    xy_abs_m: float = 0.05
    theta_rel: float = 0.1  # sigma_theta = theta_rel * |dtheta| + theta_abs_deg
    theta_abs_deg: float = 5.0
    blur_halfwidth: int = 4  # kernel half-width in cells / orientation bins
    confidence_radius_m: float = 1.0
    confidence_radius_deg: float = 30.0


class Grids(NamedTuple):
    """Per sequence: the lookup table ``[B, R, C, O]`` (ranges, ``inf`` in padding), free corners
    ``[B, R, C]`` and the grid origin/step in map pixels ``[B]`` (:class:`raymatch.Grid`)."""

    table: jax.Array
    free: jax.Array
    c0: jax.Array
    r0: jax.Array
    step_px: jax.Array


def stack_grids(tables: list[raymatch.LookupTable], frees: list[np.ndarray],
                shape: tuple[int, int] | None = None) -> Grids:
    """Pad per-sequence tables (and the free rasters ``[H, W]`` of their maps) to one shape:
    ``shape`` (at least the largest table's) or the largest table's (the filter's cost grows with it)."""
    rows, cols = tight = max(t.ranges.shape[0] for t in tables), max(t.ranges.shape[1] for t in tables)
    if shape is not None:
        if shape[0] < tight[0] or shape[1] < tight[1]:
            raise ValueError(f"stack_grids: shape {shape} is smaller than the largest table {tight}")
        rows, cols = shape
    orn = tables[0].ranges.shape[2]
    table = np.full((len(tables), rows, cols, orn), np.inf, np.float32)
    free = np.zeros((len(tables), rows, cols), bool)
    for i, (t, f) in enumerate(zip(tables, frees)):
        g = t.grid
        table[i, :g.rows, :g.cols] = t.ranges
        x, y = g.corner_px(*np.meshgrid(np.arange(g.rows), np.arange(g.cols), indexing="ij"))
        col, row = np.floor(x).astype(int), np.floor(y).astype(int)
        ok = (row >= 0) & (row < f.shape[0]) & (col >= 0) & (col < f.shape[1])
        free[i, :g.rows, :g.cols] = ok & f[np.clip(row, 0, f.shape[0] - 1), np.clip(col, 0, f.shape[1] - 1)]
    c0 = np.array([t.grid.c0 for t in tables], np.float32)
    r0 = np.array([t.grid.r0 for t in tables], np.float32)
    step = np.array([t.grid.step_px for t in tables], np.float32)
    return Grids(jnp.asarray(table), jnp.asarray(free), jnp.asarray(c0), jnp.asarray(r0), jnp.asarray(step))


def initial_belief(grids: Grids) -> jax.Array:
    """Uniform over the free cells and all headings ``[B, R, C, O]``."""
    b = jnp.broadcast_to(grids.free[..., None], grids.table.shape).astype(jnp.float32)
    return b / jnp.sum(b, axis=(1, 2, 3), keepdims=True)


def _gauss(sigma: jax.Array, halfwidth: int) -> jax.Array:
    """Normalised Gaussian taps ``[B, 2h + 1]`` for widths ``sigma [B]`` (in cells)."""
    k = jnp.arange(-halfwidth, halfwidth + 1, dtype=jnp.float32)
    w = jnp.exp(-0.5 * jnp.square(k[None] / jnp.maximum(sigma[:, None], 1e-3)))
    return w / jnp.sum(w, axis=-1, keepdims=True)


def _blur(belief: jax.Array, taps: jax.Array, axis: int, circular: bool) -> jax.Array:
    """Convolve ``belief [B, ...]`` along ``axis`` with per-sequence ``taps [B, K]`` (zeros beyond
    the grid unless ``circular``)."""
    h = (taps.shape[1] - 1) // 2
    out = jnp.zeros_like(belief)
    n = belief.shape[axis]
    shape = [1] * belief.ndim
    shape[axis] = n
    idx = jnp.arange(n).reshape(shape)
    for j in range(-h, h + 1):  # the kernel's static taps, not cells
        shifted = jnp.roll(belief, j, axis=axis)
        if not circular:
            shifted = jnp.where((idx - j >= 0) & (idx - j < n), shifted, 0.0)
        w = taps[:, j + h].reshape((-1,) + (1,) * (belief.ndim - 1))
        out = out + w * shifted
    return out


def _turn_matrix(shift: jax.Array, orn: int) -> jax.Array:
    """``[B, O, O]``: heading ``o`` after turning by ``shift [B]`` bins reads bin ``o - floor(shift)``
    with weight ``1 - frac`` and the bin before it with ``frac`` (circular). A matrix, not a roll by
    a per-sequence amount: XLA:CPU ran that roll 7x slower than this product."""
    lo = jnp.floor(shift)
    frac = (shift - lo)[:, None, None]
    src = jnp.arange(orn)
    read = (src[None, :] - lo[:, None].astype(jnp.int32)) % orn  # [B, O]
    return ((1.0 - frac) * (src[None, None, :] == read[..., None])
            + frac * (src[None, None, :] == ((read - 1) % orn)[..., None])).astype(jnp.float32)


def motion_update(belief: jax.Array, odometry_m: jax.Array, grids: Grids, resolution: jax.Array,
                  cfg: HistogramConfig) -> jax.Array:
    """Shift each heading's plane by the increment ``odometry_m [B, 3]`` (dx, dy in metres in the
    camera frame, dtheta), turn the headings, blur; renormalise over the free cells."""
    orn = belief.shape[-1]
    bin_rad = 2.0 * math.pi / orn
    theta = jnp.arange(orn, dtype=jnp.float32) * bin_rad  # [O]
    step_m = grids.step_px * resolution  # [B]
    dx, dy, dth = odometry_m[:, 0:1], odometry_m[:, 1:2], odometry_m[:, 2]
    dc = (dx * jnp.cos(theta) - dy * jnp.sin(theta)) / step_m[:, None]  # [B, O] cells along columns
    dr = (dx * jnp.sin(theta) + dy * jnp.cos(theta)) / step_m[:, None]
    rows, cols = belief.shape[1:3]
    rr, cc = jnp.meshgrid(jnp.arange(rows, dtype=jnp.float32), jnp.arange(cols, dtype=jnp.float32), indexing="ij")

    def shift_plane(plane, r_off, c_off):
        return jax.scipy.ndimage.map_coordinates(plane, [rr - r_off, cc - c_off], order=1, cval=0.0)

    per_orn = jax.vmap(shift_plane, in_axes=(2, 0, 0), out_axes=2)
    moved = jax.vmap(per_orn)(belief, dr, dc)
    turned = jnp.einsum("brcp,bop->brco", moved, _turn_matrix(dth / bin_rad, orn),
                        precision=jax.lax.Precision.HIGHEST)
    d_m = jnp.hypot(odometry_m[:, 0], odometry_m[:, 1])
    sig_xy = (cfg.xy_rel * d_m + cfg.xy_abs_m) / step_m
    sig_th = (cfg.theta_rel * jnp.abs(dth) + math.radians(cfg.theta_abs_deg)) / bin_rad
    out = _blur(turned, _gauss(sig_xy, cfg.blur_halfwidth), 1, False)
    out = _blur(out, _gauss(sig_xy, cfg.blur_halfwidth), 2, False)
    out = _blur(out, _gauss(sig_th, cfg.blur_halfwidth), 3, True)
    # Masked and renormalised as a product and a contraction: XLA:CPU ran the equal
    # where-then-sum ~10x slower here (1 s against 0.1 s a call on 16 apartment-size grids).
    free = grids.free.astype(out.dtype)
    total = jnp.einsum("brco,brc->b", out, free)[:, None, None, None]
    return out * free[..., None] / jnp.maximum(total, TINY)


def observe(belief: jax.Array, query_rays: jax.Array, grids: Grids, cfg: HistogramConfig) -> jax.Array:
    """Multiply by ray matching's likelihood of ``query_rays [B, V]`` and renormalise."""
    offsets = raymatch.ray_offsets(cfg.raymatch)
    scale = float(cfg.raymatch.likelihood_scale)
    ll = jax.vmap(lambda t, r: raymatch.loglik_volume(t, r[None], offsets, scale)[0])(grids.table, query_rays)
    ll = cfg.likelihood_weight * ll
    ll = jnp.where(grids.free[..., None], ll, -jnp.inf)
    ll = ll - jnp.max(ll, axis=(1, 2, 3), keepdims=True)
    post = belief * jnp.exp(ll)
    total = jnp.sum(post, axis=(1, 2, 3), keepdims=True)
    # A frame that contradicts the whole belief (total 0 in float32) restarts from its likelihood alone.
    post = jnp.where(total > TINY, post / jnp.maximum(total, TINY), 0.0)
    fresh = jnp.exp(ll) / jnp.sum(jnp.exp(ll), axis=(1, 2, 3), keepdims=True)
    return jnp.where(total > TINY, post, fresh)


def estimate(belief: jax.Array, grids: Grids, resolution: jax.Array,
             cfg: HistogramConfig) -> tuple[jax.Array, jax.Array]:
    """The argmax pose ``[B, 3]`` (px) and the belief's share near it ``[B]``."""
    b, rows, cols, orn = belief.shape
    flat = jnp.argmax(belief.reshape(b, -1), axis=-1)
    cell, o = jnp.divmod(flat, orn)
    r, c = jnp.divmod(cell, cols)
    x = (grids.c0 + c) * grids.step_px
    y = (grids.r0 + r) * grids.step_px
    th = o.astype(jnp.float32) * (2.0 * math.pi / orn)
    rr, cc = jnp.meshgrid(jnp.arange(rows), jnp.arange(cols), indexing="ij")
    dist_m = jnp.hypot(rr[None] - r[:, None, None], cc[None] - c[:, None, None]) * (grids.step_px * resolution)[:, None, None]
    dth = jnp.abs(jnp.arange(orn)[None, :] - o[:, None])
    dth = jnp.minimum(dth, orn - dth) * (360.0 / orn)
    hood = (dist_m[..., None] <= cfg.confidence_radius_m) & (dth[:, None, None, :] <= cfg.confidence_radius_deg)
    conf = jnp.sum(jnp.where(hood, belief, 0.0), axis=(1, 2, 3))
    return jnp.stack([x, y, th], -1), conf


def filter_frame(belief: jax.Array | None, odometry_m: jax.Array | None, query_rays: jax.Array, grids: Grids,
                 resolution: jax.Array, cfg: HistogramConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One frame: (motion unless the first) + observation; returns ``(belief, pose, confidence)``."""
    if belief is None:
        belief = initial_belief(grids)
    else:
        belief = motion_update(belief, odometry_m, grids, resolution, cfg)
    belief = observe(belief, query_rays, grids, cfg)
    pose, conf = estimate(belief, grids, resolution, cfg)
    return belief, pose, conf
