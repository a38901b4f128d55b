"""Pictures people can look at: a floorplan with particles, picked modes, the refiner's crop
boxes and refined poses, and the final pose arrow."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np

# BGR-free: everything here is RGB uint8.
PARTICLE = (40, 120, 255)
MODE = (255, 140, 0)
PRED = (220, 20, 60)
TRUE = (20, 160, 60)
CROP = (150, 60, 200)
REFINED = (255, 120, 180)
CAPTION = (0, 0, 0)
CAPTION_FONT = cv2.FONT_HERSHEY_SIMPLEX
CAPTION_SCALE = 0.45
CAPTION_THICKNESS = 1


def _to_rgb(map_img: np.ndarray) -> np.ndarray:
    m = np.asarray(map_img)
    if m.ndim == 2:
        m = np.repeat(m[..., None], 3, axis=-1)
    return np.ascontiguousarray(m[..., :3].astype(np.uint8))


def _arrow(img, pose, scale, length_px, color, thickness):
    """An arrow at ``pose`` (map pixels); none for a pose that is not finite or whose arrow lies
    wholly off the picture (OpenCV's integer coordinates would overflow far outside it)."""
    x, y, t = float(pose[0]) * scale, float(pose[1]) * scale, float(pose[2])
    h, w = img.shape[:2]
    if not (math.isfinite(x + y + t) and -length_px <= x <= w + length_px and -length_px <= y <= h + length_px):
        return
    tip = (int(round(x + length_px * math.cos(t))), int(round(y + length_px * math.sin(t))))
    cv2.arrowedLine(img, (int(round(x)), int(round(y))), tip, color, thickness, cv2.LINE_AA, tipLength=0.35)


def draw_localization(
    map_img: np.ndarray,
    resolution: float,
    particles: np.ndarray | None = None,
    modes: np.ndarray | None = None,
    pose: np.ndarray | None = None,
    true_pose: np.ndarray | None = None,
    photo: np.ndarray | None = None,
    crops: np.ndarray | None = None,
    crop_size_m: float = 5.0,
    crop_oriented: bool = True,
    refined: np.ndarray | None = None,
    max_side: int = 900,
    arrow_m: float = 0.6,
) -> np.ndarray:
    """RGB picture: the map (upscaled/downscaled to ``max_side``), particles as small arrows,
    modes as rings, the refiner's crop boxes around ``crops`` (purple; oriented with the
    candidate's heading) and the ``refined`` poses (pink arrows), the estimate (red) and ground
    truth (green) as big arrows; the query photo (if given) is stacked above. Poses are
    ``[..., 3]`` in map pixels."""
    base = _to_rgb(map_img)
    h, w = base.shape[:2]
    scale = max_side / max(h, w)
    img = cv2.resize(base, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_NEAREST)
    img = np.ascontiguousarray(img)
    arrow_px = arrow_m / resolution * scale
    if particles is not None:
        for p in np.asarray(particles).reshape(-1, 3):
            _arrow(img, p, scale, 0.5 * arrow_px, PARTICLE, 1)
    if modes is not None:
        for p in np.asarray(modes).reshape(-1, 3):
            c = (int(round(p[0] * scale)), int(round(p[1] * scale)))
            cv2.circle(img, c, max(4, int(0.35 * arrow_px)), MODE, 2, cv2.LINE_AA)
    if crops is not None:
        half = 0.5 * crop_size_m / resolution
        corners = np.array([[half, half], [half, -half], [-half, -half], [-half, half]])
        for p in np.asarray(crops).reshape(-1, 3):
            t = float(p[2]) if crop_oriented else 0.0
            rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
            pts = (corners @ rot.T + np.asarray(p[:2], float)) * scale
            cv2.polylines(img, [np.round(pts).astype(np.int32)], True, CROP, 1, cv2.LINE_AA)
    if refined is not None:
        for p in np.asarray(refined).reshape(-1, 3):
            _arrow(img, p, scale, 0.8 * arrow_px, REFINED, 2)
    if true_pose is not None:
        _arrow(img, true_pose, scale, arrow_px, TRUE, 3)
    if pose is not None:
        _arrow(img, pose, scale, arrow_px, PRED, 3)
    if photo is not None:
        ph = np.asarray(photo, np.uint8)
        ph = cv2.resize(ph, (img.shape[1], max(1, round(ph.shape[0] * img.shape[1] / ph.shape[1]))), interpolation=cv2.INTER_AREA)
        img = np.concatenate([ph, np.full((4, img.shape[1], 3), 255, np.uint8), img], axis=0)
    return img


def caption(img: np.ndarray, text: str, x: int, y: int) -> None:
    """Write ``text`` into the picture ``img`` (in place), its baseline starting at pixel ``(x, y)``."""
    cv2.putText(img, text, (x, y), CAPTION_FONT, CAPTION_SCALE, CAPTION, CAPTION_THICKNESS, cv2.LINE_AA)


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an RGB image atomically."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    tmp = path + ".tmp"
    try:
        with open(tmp, "wb") as f:
            f.write(buf.tobytes())
        os.replace(tmp, path)
    finally:  # stopped while writing (Ctrl-C): no half-written .tmp is left
        if os.path.exists(tmp):
            os.unlink(tmp)
