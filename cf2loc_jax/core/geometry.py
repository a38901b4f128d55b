"""SE(2) poses in the map's pixel frame, and the 4-d diffusion state.

Convention (REFERENCE.md §1, the official code and F3Loc): a pose is ``(x, y, theta)`` with
``x`` the column and ``y`` the row of the full-resolution map, ``theta`` in ``[0, 2*pi)``, and
heading direction ``(cos theta, sin theta)`` in ``(col, row)``. Because rows grow downwards,
a positive ``theta`` turns clockwise on screen. A pose's local frame has ``+x`` forward and
``+y`` = forward rotated by +90 deg (the camera's right on screen).

Every function is pure, works over arbitrary leading batch axes (poses are ``[..., 3]``) and
is ``jit``-able. NumPy inputs give NumPy outputs, so the CPU data pipeline uses the same code
as the jitted model; anything else (JAX arrays, tracers) runs through ``jax.numpy``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

Array = Any  # np.ndarray | jax.Array
TWO_PI = 2.0 * math.pi


def _xp(*arrays: Array):
    """The array namespace for ``arrays``: NumPy when all are NumPy/Python values.

    ``jax.numpy`` is imported only when needed, so NumPy-only users (the dataset readers, the
    ``data.check`` CLI) do not pay JAX's import.
    """
    if all(isinstance(a, (np.ndarray, np.generic, float, int)) for a in arrays):
        return np
    import jax.numpy as jnp  # noqa: PLC0415 - deferred on purpose (see docstring)

    return jnp


# --------------------------------------------------------------------------- angles


def wrap_angle(theta: Array) -> Array:
    """Wrap to ``[0, 2*pi)``."""
    xp = _xp(theta)
    w = xp.mod(theta, TWO_PI)
    # fmod of a tiny negative number can round up to exactly 2*pi in float32.
    return xp.where(w >= TWO_PI, w - TWO_PI, w)


def wrap_to_pi(theta: Array) -> Array:
    """Wrap to ``(-pi, pi]``."""
    xp = _xp(theta)
    w = xp.mod(theta + math.pi, TWO_PI) - math.pi  # [-pi, pi)
    return xp.where(w <= -math.pi, w + TWO_PI, w)


def angle_diff(a: Array, b: Array) -> Array:
    """Signed smallest difference ``a - b`` in ``(-pi, pi]``.

    The operands are wrapped to ``[0, 2*pi)`` before they are subtracted, so a broadcast
    difference (all pairs of particles, say) needs two selects instead of a floating-point
    modulo, which XLA evaluates slowly on the CPU.
    """
    xp = _xp(a, b)
    d = wrap_angle(a) - wrap_angle(b)  # (-2*pi, 2*pi)
    d = xp.where(d > math.pi, d - TWO_PI, d)
    return xp.where(d <= -math.pi, d + TWO_PI, d)


def angle_error(a: Array, b: Array) -> Array:
    """Unsigned angular error in ``[0, pi]`` (the evaluation protocol's)."""
    return _xp(a, b).abs(angle_diff(a, b))


# --------------------------------------------------------------------------- SE(2)


def _split(pose: Array):
    return pose[..., 0], pose[..., 1], pose[..., 2]


def make_pose(x: Array, y: Array, theta: Array) -> Array:
    xp = _xp(x, y, theta)
    x, y, theta = xp.broadcast_arrays(xp.asarray(x), xp.asarray(y), xp.asarray(theta))
    return xp.stack([x, y, theta], axis=-1)


def compose(a: Array, b: Array) -> Array:
    """``a ⊕ b``: apply ``b`` (expressed in ``a``'s local frame) after ``a``.

    Translations are in whatever unit both poses use; the result's angle is wrapped to
    ``[0, 2*pi)``.
    """
    xp = _xp(a, b)
    ax, ay, at = _split(a)
    bx, by, bt = _split(b)
    c, s = xp.cos(at), xp.sin(at)
    return make_pose(ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(at + bt))


def inverse(a: Array) -> Array:
    """``a⁻¹`` such that ``a ⊕ a⁻¹ = a⁻¹ ⊕ a = identity``."""
    xp = _xp(a)
    ax, ay, at = _split(a)
    c, s = xp.cos(at), xp.sin(at)
    return make_pose(-(c * ax + s * ay), -(-s * ax + c * ay), wrap_angle(-at))


def relative(a: Array, b: Array) -> Array:
    """``a⁻¹ ⊕ b``: ``b`` expressed in ``a``'s local frame (so ``a ⊕ relative(a, b) = b``)."""
    return compose(inverse(a), b)


def transform_points(pose: Array, points: Array) -> Array:
    """Local-frame points ``[..., N, 2]`` of ``pose`` ``[..., 3]`` to the world frame."""
    xp = _xp(pose, points)
    x, y, t = (v[..., None] for v in _split(pose))
    c, s = xp.cos(t), xp.sin(t)
    px, py = points[..., 0], points[..., 1]
    return xp.stack([x + c * px - s * py, y + s * px + c * py], axis=-1)


def to_local(pose: Array, points: Array) -> Array:
    """World points ``[..., N, 2]`` into ``pose``'s local frame (inverse of transform_points)."""
    xp = _xp(pose, points)
    x, y, t = (v[..., None] for v in _split(pose))
    c, s = xp.cos(t), xp.sin(t)
    dx, dy = points[..., 0] - x, points[..., 1] - y
    return xp.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def px_to_m(pose_px: Array, resolution: Array) -> Array:
    """Scale a pose's translation from map pixels to metres (``resolution`` in m/px)."""
    xp = _xp(pose_px, resolution)
    r = xp.asarray(resolution)[..., None]
    scale = xp.concatenate([xp.broadcast_to(r, r.shape[:-1] + (2,)), xp.ones_like(r)], -1)
    return pose_px * scale


def m_to_px(pose_m: Array, resolution: Array) -> Array:
    """Inverse of :func:`px_to_m`."""
    xp = _xp(pose_m, resolution)
    r = xp.asarray(resolution)[..., None]
    scale = xp.concatenate([xp.broadcast_to(r, r.shape[:-1] + (2,)), xp.ones_like(r)], -1)
    return pose_m / scale


# --------------------------------------------------------------------------- diffusion state


def pose_to_state(pose: Array, wh: Array) -> Array:
    """Pose ``[..., 3]`` (pixels) to the official diffusion state ``[x/W*2-1, y/H*2-1, sin, cos]``.

    ``wh`` is the full-resolution map size ``(W, H)``, broadcastable to ``[..., 2]``.
    """
    xp = _xp(pose, wh)
    wh = xp.asarray(wh, dtype=pose.dtype)
    xy = pose[..., :2] / xp.maximum(wh, 1.0) * 2.0 - 1.0
    t = pose[..., 2:3]
    return xp.concatenate([xy, xp.sin(t), xp.cos(t)], axis=-1)


def constrain_state(state: Array, eps: float = 1e-6) -> Array:
    """The official constraint: clamp ``xy`` to ``[-1, 1]``, normalise ``(sin, cos)``.

    Normalisation follows ``torch.nn.functional.normalize``: ``v / max(|v|, eps)``.
    """
    xp = _xp(state)
    xy = xp.clip(state[..., :2], -1.0, 1.0)
    sc = state[..., 2:4]
    norm = xp.sqrt(xp.sum(sc * sc, axis=-1, keepdims=True))
    return xp.concatenate([xy, sc / xp.maximum(norm, eps)], axis=-1)


def state_to_pose(state: Array, wh: Array) -> Array:
    """Official decode: constrain, map ``xy`` back to pixels, ``theta = atan2(s, c) mod 2*pi``."""
    xp = _xp(state, wh)
    state = constrain_state(state)
    wh = xp.asarray(wh, dtype=state.dtype)
    xy = (state[..., :2] + 1.0) * 0.5 * wh
    theta = wrap_angle(xp.arctan2(state[..., 2], state[..., 3]))
    return xp.concatenate([xy, theta[..., None]], axis=-1)


# --------------------------------------------------------------------------- rot90 augmentation


def rot90_pose(pose: Array, wh: Array, k: int) -> Array:
    """Move ``pose`` with the map under ``np.rot90(map, k)`` (counter-clockwise on screen).

    Official formulas (``disco_dataset._rotate_pose_wh_90``), with ``(W, H)`` the size *before*
    rotation and integer pixel centres (``W-1-x``):
    k=1: ``(y, W-1-x, th - pi/2)``; k=2: ``(W-1-x, H-1-y, th + pi)``; k=3: ``(H-1-y, x, th + pi/2)``.
    Like the official code, the result is clipped to the rotated map and ``theta`` wrapped.
    ``k`` is a Python int (the augmentation picks it on the host).
    """
    xp = _xp(pose, wh)
    k = int(k) % 4
    x, y, t = _split(pose)
    w = xp.asarray(wh, dtype=pose.dtype)[..., 0]
    h = xp.asarray(wh, dtype=pose.dtype)[..., 1]
    if k == 0:
        nx, ny, nt, nw, nh = x, y, t, w, h
    elif k == 1:
        nx, ny, nt, nw, nh = y, w - 1.0 - x, t - math.pi / 2, h, w
    elif k == 2:
        nx, ny, nt, nw, nh = w - 1.0 - x, h - 1.0 - y, t + math.pi, w, h
    else:
        nx, ny, nt, nw, nh = h - 1.0 - y, x, t + math.pi / 2, h, w
    nx = xp.clip(nx, 0.0, xp.maximum(nw - 1.0, 0.0))
    ny = xp.clip(ny, 0.0, xp.maximum(nh - 1.0, 0.0))
    return make_pose(nx, ny, wrap_angle(nt))


def flip_rows_pose(pose: Array, height: Array) -> Array:
    """The pose on the map flipped upside down (``image[::-1]``, ``height`` rows).

    The datasets' maps (S3D/F3Loc, ZInD, our synthetic world) are stored so that an image's left
    edge looks along ``theta + fov/2`` in the pixel frame: shown as a picture (row 0 on top) such
    a map is the mirror image of the floor seen from above. A plan drawn as seen from above is
    turned into that frame by flipping its rows; this maps poses between the two frames (it is
    its own inverse). Continuous coordinates: row ``y`` becomes ``height - y``, heading ``-theta``.
    """
    xp = _xp(pose, height)
    x, y, t = _split(pose)
    return make_pose(x, xp.asarray(height, dtype=pose.dtype) - y, wrap_angle(-t))


def rot90_map(image: Array, k: int) -> Array:
    """Rotate a map ``[H, W, ...]`` counter-clockwise by ``k * 90`` deg (``np.rot90`` semantics)."""
    xp = _xp(image)
    return xp.rot90(image, k=int(k) % 4, axes=(0, 1))


def rot90_map_pose(image: Array, pose: Array, k: int) -> tuple[Array, Array]:
    """Joint map-pose rotation of the training augmentation (REFERENCE.md §3)."""
    h, w = image.shape[:2]
    xp = _xp(image, pose)
    wh = xp.asarray([w, h], dtype=pose.dtype)
    return rot90_map(image, k), rot90_pose(pose, wh, k)
