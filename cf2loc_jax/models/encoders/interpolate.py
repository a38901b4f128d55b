"""``torch.nn.functional.interpolate`` as static resampling matrices.

Separable resizes (bicubic, bilinear) are linear maps along each spatial axis. For static input
and output sizes the maps are precomputed with NumPy (float64, rounded to float32) and applied
as two matmuls, which is exact PyTorch semantics without antialiasing (``jax.image.resize``
antialiases when downsampling and maps coordinates by size, not by a given scale factor).

PyTorch's coordinate rule (``align_corners=False``): ``src = (dst + 0.5) / scale - 0.5`` where
``scale`` is the caller's ``scale_factor`` when one is given (DINOv2's position-embedding
resampling relies on this), else ``out_size / in_size``. Bilinear clamps ``src`` at 0; bicubic
(``A = -0.75``) does not and clamps the sampled indices to the border instead.
"""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np

CUBIC_A = -0.75


def output_size(in_size: int, scale_factor: float) -> int:
    """Output length PyTorch gives for ``scale_factor``: ``floor(in_size * scale_factor)``."""
    return int(math.floor(float(in_size) * scale_factor))


def _source_index(in_size: int, out_size: int, scale_factor: float | None, cubic: bool):
    """Floor index and float32 fraction per output position, as PyTorch's CPU kernel computes
    them (``area_pixel_compute_source_index``, evaluated with one rounding like its fused
    multiply-add, then ``guard_index_and_lambda``)."""
    if scale_factor is not None and scale_factor > 0:
        inv = np.float32(1.0 / scale_factor)
    else:
        inv = np.float32(in_size / out_size)
    src = (np.float64(inv) * (np.arange(out_size) + 0.5) - 0.5).astype(np.float32)
    if not cubic:
        src = np.maximum(src, np.float32(0.0))
    index = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
    frac = np.clip(src - index.astype(np.float32), np.float32(0.0), np.float32(1.0))
    return index, frac


def _cubic_weights(t: np.ndarray, a: float = CUBIC_A) -> np.ndarray:
    """Keys' cubic convolution weights for taps at offsets -1, 0, 1, 2 from ``floor(src)``."""
    t = t.astype(np.float64)

    def near(x):  # |x| <= 1
        return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a

    return np.stack([far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)], axis=-1)


def _to_matrix(in_size: int, index: np.ndarray, weights: np.ndarray, offsets) -> np.ndarray:
    m = np.zeros((index.shape[0], in_size), np.float64)
    rows = np.arange(index.shape[0])
    for tap, off in enumerate(offsets):
        np.add.at(m, (rows, np.clip(index + off, 0, in_size - 1)), weights[:, tap])
    m = m.astype(np.float32)
    m.setflags(write=False)
    return m


@functools.lru_cache(maxsize=None)
def bicubic_matrix(in_size: int, out_size: int, scale_factor: float | None = None) -> np.ndarray:
    """``[out_size, in_size]`` matrix of ``interpolate(mode='bicubic', align_corners=False,
    antialias=False)`` along one axis (``scale_factor`` as passed to ``interpolate``)."""
    index, t = _source_index(in_size, out_size, scale_factor, cubic=True)
    return _to_matrix(in_size, index, _cubic_weights(t), (-1, 0, 1, 2))


@functools.lru_cache(maxsize=None)
def bilinear_matrix(in_size: int, out_size: int, scale_factor: float | None = None) -> np.ndarray:
    """``[out_size, in_size]`` matrix of ``interpolate(mode='bilinear', align_corners=False,
    antialias=False)`` along one axis."""
    index, lam = _source_index(in_size, out_size, scale_factor, cubic=False)
    return _to_matrix(in_size, index, np.stack([1.0 - lam.astype(np.float64), lam], -1), (0, 1))


def resize_separable(x: jax.Array, rows: np.ndarray, cols: np.ndarray) -> jax.Array:
    """Apply ``rows [h, H]`` and ``cols [w, W]`` to ``x [..., H, W, C]`` -> ``[..., h, w, C]``."""
    chex.assert_axis_dimension(x, -3, rows.shape[1])
    chex.assert_axis_dimension(x, -2, cols.shape[1])
    y = jnp.einsum("hH,...HWc->...hWc", jnp.asarray(rows), x)
    return jnp.einsum("wW,...hWc->...hwc", jnp.asarray(cols), y)


def resize_bilinear(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """``interpolate(x, size, mode='bilinear', align_corners=False)`` on ``[..., H, W, C]``."""
    h_in, w_in = x.shape[-3], x.shape[-2]
    return resize_separable(x, bilinear_matrix(h_in, size[0]), bilinear_matrix(w_in, size[1]))


def resize_bicubic_scale(x: jax.Array, scale_factor: tuple[float, float]) -> jax.Array:
    """``interpolate(x, scale_factor=..., mode='bicubic', align_corners=False, antialias=False)``
    on ``[..., H, W, C]``: output ``floor(in * scale)``, coordinates mapped with ``scale``."""
    h_in, w_in = x.shape[-3], x.shape[-2]
    sh, sw = scale_factor
    rows = bicubic_matrix(h_in, output_size(h_in, sh), sh)
    cols = bicubic_matrix(w_in, output_size(w_in, sw), sw)
    return resize_separable(x, rows, cols)


__all__ = [
    "bicubic_matrix",
    "bilinear_matrix",
    "output_size",
    "resize_bicubic_scale",
    "resize_bilinear",
    "resize_separable",
]
