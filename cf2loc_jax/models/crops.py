"""Local patch rotation (LPR) inside ``jit``: the refiner's candidate-centred floorplan crop.

The official crop (``pose_local_refiner.crop_local_map_np``; host version
:func:`cf2loc_jax.floorplan.plan.crop_oriented`) is two OpenCV calls on a uint8 map:
``warpAffine`` (rotation by ``deg(theta) + 90`` about the candidate, ``c = round(size_m / res)``
pixels, constant border) and ``resize`` to ``out_size`` (``INTER_AREA``; ``INTER_NEAREST`` for
label maps). Here the same sampling is written as a gather plus two small resampling matrices,
so the crop runs on the accelerator, batched over candidates and queries:

- bilinear warp: float coordinates and weights, the result rounded to uint8 levels, as
  OpenCV >= 5 computes it (OpenCV 4.x first snapped coordinates to 1/32 px, which moves
  wall edges by up to 5 grey levels: install a current opencv for bit-level parity);
- nearest warp: OpenCV rounds the source coordinate (``floor(x + 0.5)``);
- ``INTER_AREA`` resize: OpenCV's area table when shrinking (``computeResizeAreaTab``) and its
  area-mode linear coefficients when enlarging (250 -> 256 px at the official size), applied as
  separable ``[out, c]`` matrices and rounded to uint8 levels;
- ``INTER_NEAREST`` resize: source index ``floor(dst * c / out)``.

OpenCV's resize runs in fixed point (11-bit weights): our float weights differ from its integer
ones by < 2^-11, which moves some pixels by one grey level (tests/test_crops.py bounds it:
at most 1 level, mean < 0.2 levels; labels agree except at exact rounding ties).
"""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np

UINT8_MAX = 255.0


def crop_side_px(resolution: float, size_m: float) -> int:
    """Side of the raw crop in map pixels: ``max(1, round(size_m / resolution))`` (official)."""
    return max(1, int(round(size_m / resolution)))


@functools.lru_cache(maxsize=32)
def area_matrix(src: int, dst: int) -> np.ndarray:
    """``[dst, src]`` weights of OpenCV's ``INTER_AREA`` resize along one axis."""
    m = np.zeros((dst, src), np.float64)
    scale = src / dst
    if scale >= 1.0:  # shrinking: cv2 computeResizeAreaTab
        for dx in range(dst):
            fsx1 = dx * scale
            fsx2 = fsx1 + scale
            sx1, sx2 = math.ceil(fsx1), math.floor(fsx2)
            sx2 = min(sx2, src - 1)
            sx1 = min(sx1, sx2)
            cell = min(scale, src - fsx1)
            if sx1 - fsx1 > 1e-3:
                m[dx, sx1 - 1] += (sx1 - fsx1) / cell
            for sx in range(sx1, sx2):
                m[dx, sx] += 1.0 / cell
            if fsx2 - sx2 > 1e-3:
                m[dx, sx2] += min(min(fsx2 - sx2, 1.0), cell) / cell
    else:  # enlarging: cv2 resize's area-mode linear coefficients
        inv = dst / src
        for dx in range(dst):
            sx = math.floor(dx * scale)
            fx = (dx + 1) - (sx + 1) * inv
            fx = 0.0 if fx <= 0 else fx - math.floor(fx)
            if sx < 0:
                sx, fx = 0, 0.0
            if sx >= src - 1:
                sx, fx = src - 1, 0.0
            m[dx, sx] += 1.0 - fx
            if fx > 0:
                m[dx, sx + 1] += fx
    return m.astype(np.float32)


@functools.lru_cache(maxsize=32)
def nearest_index(src: int, dst: int) -> np.ndarray:
    """``[dst]`` source indices of OpenCV's ``INTER_NEAREST`` resize along one axis."""
    return np.minimum(np.floor(np.arange(dst) * (src / dst)).astype(np.int32), src - 1)


def inverse_warp(pose_px: jax.Array, side: int, oriented: bool) -> jax.Array:
    """``[..., 2, 3]`` affine map from crop pixels (col, row) to map pixels for poses ``[..., 3]``.

    The inverse of ``cv2.getRotationMatrix2D(centre, deg(theta) + 90, 1)`` shifted so the
    centre lands at ``(side / 2, side / 2)`` (the official crop matrix); no rotation when not
    ``oriented``.
    """
    x, y, theta = pose_px[..., 0], pose_px[..., 1], pose_px[..., 2]
    angle = theta + jnp.pi / 2 if oriented else jnp.zeros_like(theta)
    a, b = jnp.cos(angle), jnp.sin(angle)
    h = side / 2.0
    # forward: u = a (x' - x) + b (y' - y) + h, v = -b (x' - x) + a (y' - y) + h
    row0 = jnp.stack([a, -b, x - a * h + b * h], -1)
    row1 = jnp.stack([b, a, y - b * h - a * h], -1)
    return jnp.stack([row0, row1], -2)


def _gather(map_img: jax.Array, rows: jax.Array, cols: jax.Array, border: float) -> jax.Array:
    """``map_img[rows, cols]`` with ``border`` outside; ``map_img [H, W, C]``, indices ``[...]``."""
    h, w = map_img.shape[:2]
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    vals = map_img[jnp.clip(rows, 0, h - 1), jnp.clip(cols, 0, w - 1)]
    return jnp.where(inside[..., None], vals, jnp.asarray(border, map_img.dtype))


def _warp_one(map_img: jax.Array, pose_px: jax.Array, side: int, oriented: bool, nearest: bool,
              border: float) -> jax.Array:
    """One ``[side, side, C]`` warped crop (values in map units, uint8 levels for gray)."""
    m = inverse_warp(pose_px, side, oriented)
    grid = jnp.arange(side, dtype=jnp.float32)
    u, v = grid[None, :], grid[:, None]
    sx = m[0, 0] * u + m[0, 1] * v + m[0, 2]
    sy = m[1, 0] * u + m[1, 1] * v + m[1, 2]
    if nearest:
        return _gather(map_img, jnp.floor(sy + 0.5).astype(jnp.int32), jnp.floor(sx + 0.5).astype(jnp.int32), border)
    ix, iy = jnp.floor(sx), jnp.floor(sy)
    fx, fy = (sx - ix)[..., None], (sy - iy)[..., None]
    ix, iy = ix.astype(jnp.int32), iy.astype(jnp.int32)
    img = map_img.astype(jnp.float32)
    p00, p01 = _gather(img, iy, ix, border), _gather(img, iy, ix + 1, border)
    p10, p11 = _gather(img, iy + 1, ix, border), _gather(img, iy + 1, ix + 1, border)
    out = (1 - fy) * ((1 - fx) * p00 + fx * p01) + fy * ((1 - fx) * p10 + fx * p11)
    return jnp.clip(jnp.round(out), 0.0, UINT8_MAX)


def local_crops(
    map_img: jax.Array,
    poses_px: jax.Array,
    resolution: float,
    size_m: float,
    out_size: int,
    oriented: bool = True,
    nearest: bool = False,
    border: float = UINT8_MAX,
) -> jax.Array:
    """Crops ``[K, out_size, out_size, C]`` of one map ``[H, W, C]`` around poses ``[K, 3]``.

    Gray maps (uint8 levels 0..255): bilinear warp + ``INTER_AREA`` resize, returned in uint8
    levels as float32. Label maps (``nearest=True``, integer labels): nearest warp and resize.
    ``resolution`` and ``size_m`` are static (they fix the crop's pixel size).
    """
    chex.assert_rank(map_img, 3)
    chex.assert_rank(poses_px, 2)
    chex.assert_axis_dimension(poses_px, -1, 3)
    side = crop_side_px(resolution, size_m)
    warp = jax.vmap(lambda p: _warp_one(map_img, p, side, oriented, nearest, border))
    crops = warp(poses_px.astype(jnp.float32))  # [K, side, side, C]
    if side == out_size:
        return crops.astype(jnp.float32)
    if nearest:
        idx = jnp.asarray(nearest_index(side, out_size))
        return crops[:, idx][:, :, idx].astype(jnp.float32)
    r = jnp.asarray(area_matrix(side, out_size))
    out = jnp.einsum("ri,kijc,sj->krsc", r, crops, r, precision=jax.lax.Precision.HIGHEST)
    return jnp.clip(jnp.round(out), 0.0, UINT8_MAX)
