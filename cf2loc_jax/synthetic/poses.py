"""Camera poses in a house: uniform over free space, clear of walls and furniture."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from cf2loc_jax.floorplan.geometry import free_mask, polygon_mask
from cf2loc_jax.synthetic.houses import House
from cf2loc_jax.synthetic.render import SceneGeometry


@dataclasses.dataclass(frozen=True)
class PoseConfig:
    """Clearances in metres; views whose median depth is below ``min_median_depth_m`` (a camera
    staring at a wall) are redrawn up to ``max_tries`` times."""

    wall_clearance_m: float = 0.5
    furniture_clearance_m: float = 0.3
    min_median_depth_m: float = 1.5
    max_tries: int = 20


def valid_positions(house: House, cfg: PoseConfig = PoseConfig()) -> np.ndarray:
    """bool ``[H, W]`` map pixels a camera may stand on."""
    fp = house.floorplan
    free = free_mask(fp)
    d_wall = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, 5) * fp.resolution
    ok = free & (d_wall >= cfg.wall_clearance_m)
    if len(house.furniture):
        furn = polygon_mask(list(house.furniture), fp.resolution, fp.height_px, fp.width_px)
        d_furn = cv2.distanceTransform((~furn).astype(np.uint8), cv2.DIST_L2, 5) * fp.resolution
        ok &= d_furn >= cfg.furniture_clearance_m
    if not ok.any():  # a tiny room: fall back to any free pixel
        ok = free
    return ok


def sample_poses(
    house: House | SceneGeometry, n: int, rng: np.random.Generator, cfg: PoseConfig = PoseConfig(),
    fov_deg: float = 80.0,
) -> np.ndarray:
    """``n`` poses ``[n, 3]`` (x_px, y_px, theta): positions uniform over the valid pixels
    (sub-pixel jitter), headings uniform in [0, 2 pi)."""
    geo = house if isinstance(house, SceneGeometry) else SceneGeometry(house)
    rows, cols = np.nonzero(valid_positions(geo.house, cfg))
    poses = np.zeros((n, 3))
    for i in range(n):
        for _ in range(cfg.max_tries):
            k = int(rng.integers(len(rows)))
            pose = np.array([cols[k] + rng.random(), rows[k] + rng.random(), rng.uniform(0, 2 * np.pi)])
            depth = geo.columns(pose, fov_deg=fov_deg)[0]
            if np.median(depth) >= cfg.min_median_depth_m:
                break
        poses[i] = pose
    return poses
