"""Depth rays on raster floorplans, in F3Loc's conventions (REFERENCE.md §2, §6).

``depth40`` is the supervision every dataset layout carries: 40 z-depths per image, columns
uniform in pixel space, column 0 (the image's left edge) looking along ``theta + fov/2``.
The ray caster is a vectorised grid traversal (Amanatides-Woo) with F3Loc's semantics: a
pixel is an obstacle when it is not 255, pixel ``(r, c)`` covers ``[c, c+1) x [r, r+1)``, the
start cell is not tested, and the range is the distance to the entry point of the first
obstacle cell (``max_dist`` when the ray leaves the map first; like F3Loc, a hit farther
than ``max_dist`` keeps its true range).
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_FOV_DEG = 80.0
DEFAULT_NUM_COLUMNS = 40
DEFAULT_MAX_DEPTH_M = 20.0


def focal_width(fov_deg: float = DEFAULT_FOV_DEG) -> float:
    """F3Loc's ``F_W = 1 / tan(fov/2) / 2``: focal length as a fraction of image width."""
    return 1.0 / math.tan(math.radians(fov_deg) / 2.0) / 2.0


def column_angles(num: int = DEFAULT_NUM_COLUMNS, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """Angle of each depth column relative to the heading, left to right (positive first)."""
    idx = np.arange(num, dtype=np.float64)
    return np.flip(np.arctan2(idx - idx.mean(), num * focal_width(fov_deg)))


def cast_rays(
    occupancy: np.ndarray, origins: np.ndarray, angles: np.ndarray, max_dist: float
) -> np.ndarray:
    """Range in pixels from each origin ``[N, 2]`` (x=col, y=row) along each angle ``[N]``.

    ``occupancy`` is a boolean ``[H, W]`` array (True = obstacle).
    """
    occ = np.asarray(occupancy, dtype=bool)
    h, w = occ.shape
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 2)
    angles = np.asarray(angles, dtype=np.float64).reshape(-1)
    n = angles.shape[0]
    ox, oy = origins[:, 0], origins[:, 1]
    dx, dy = np.cos(angles), np.sin(angles)
    # Axis-aligned rays: treat |d| < 1e-12 as exactly zero so they never step that axis.
    dx = np.where(np.abs(dx) < 1e-12, 0.0, dx)
    dy = np.where(np.abs(dy) < 1e-12, 0.0, dy)
    ci = np.floor(ox).astype(np.int64)
    cj = np.floor(oy).astype(np.int64)
    step_i = np.sign(dx).astype(np.int64)
    step_j = np.sign(dy).astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_delta_x = np.where(dx != 0, 1.0 / np.abs(dx), np.inf)
        t_delta_y = np.where(dy != 0, 1.0 / np.abs(dy), np.inf)
        t_max_x = np.where(dx > 0, (ci + 1 - ox) / dx, np.where(dx < 0, (ci - ox) / dx, np.inf))
        t_max_y = np.where(dy > 0, (cj + 1 - oy) / dy, np.where(dy < 0, (cj - oy) / dy, np.inf))
    result = np.full(n, float(max_dist))
    occ_flat = occ.ravel()
    # The marching rays' state, compacted as rays finish (contiguous arithmetic, no gathers).
    state = [np.arange(n), ci, cj, t_max_x, t_max_y, t_delta_x, t_delta_y, step_i, step_j]
    # Origins outside the map or on an obstacle cell still march from their cell, as F3Loc does.
    max_steps = int(2 * (h + w)) + 4
    for _ in range(max_steps):
        idx, ci, cj, tmx, tmy, tdx, tdy, si, sj = state
        if idx.size == 0:
            break
        go_x = tmx < tmy
        t = np.where(go_x, tmx, tmy)
        ci += np.where(go_x, si, 0)
        cj += np.where(go_x, 0, sj)
        tmx += np.where(go_x, tdx, 0.0)
        tmy += np.where(go_x, 0.0, tdy)
        outside = (ci < 0) | (ci >= w) | (cj < 0) | (cj >= h)
        hit = ~outside & occ_flat[np.clip(cj, 0, h - 1) * w + np.clip(ci, 0, w - 1)]
        done = outside | hit
        if done.any():
            result[idx[hit]] = t[hit]
            keep = ~done
            state = [a[keep] for a in state]
    return result


def depth_columns(
    map_gray: np.ndarray,
    poses: np.ndarray,
    resolution: float,
    num: int = DEFAULT_NUM_COLUMNS,
    fov_deg: float = DEFAULT_FOV_DEG,
    max_depth_m: float = DEFAULT_MAX_DEPTH_M,
) -> np.ndarray:
    """F3Loc's ``depth40``: z-depths in metres ``[N, num]`` for poses ``[N, 3]`` (pixels).

    ``map_gray`` is a ``[H, W]`` uint8 map (walls 0 on 255); any pixel != 255 stops a ray.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    rel = column_angles(num, fov_deg)
    angles = poses[:, 2:3] + rel[None, :]
    origins = np.repeat(poses[:, :2], num, axis=0)
    ranges = cast_rays(np.asarray(map_gray) != 255, origins, angles.reshape(-1), max_depth_m / resolution)
    return ranges.reshape(-1, num) * np.cos(rel)[None, :] * resolution
