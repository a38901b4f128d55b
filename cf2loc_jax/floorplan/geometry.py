"""Plane geometry of floorplans: segment and polygon tests, the door-gap cut, the wall raster.

The layer under :mod:`cf2loc_jax.floorplan.plan` (the ``Floorplan`` record) and
:mod:`cf2loc_jax.floorplan.check` (the checker): functions of arrays and of any object with a
plan's fields (``walls``, ``doors``, ``resolution``, ...), so that both build on it without
importing each other.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from typing import Any, Protocol, Sequence, TypeVar

import cv2
import numpy as np

from cf2loc_jax.core.errors import InputError

class PlanLike(Protocol):
    """What this layer and the checker read of a plan (:class:`cf2loc_jax.floorplan.plan.Floorplan`,
    a dataclass: repairs return ``dataclasses.replace`` copies of it), so that neither imports the
    module above them."""

    walls: np.ndarray
    doors: np.ndarray
    windows: np.ndarray
    rooms: tuple[np.ndarray, ...]
    room_labels: tuple[str, ...]
    resolution: float
    width_px: int
    height_px: int
    wall_thickness: float

    @property
    def width_m(self) -> float: ...

    @property
    def height_m(self) -> float: ...

    def to_dict(self) -> dict: ...


Plan = TypeVar("Plan", bound=PlanLike)  # a repair returns the kind of plan it was given

MAX_RASTER_PX = 20000  # refuse rasters whose side exceeds this (a resolution typo)
MIN_SEGMENT_M = 1e-4  # shorter walls/doors/windows count as zero-length
PARALLEL_DEG = 5.0  # a door or window runs along a wall within this angle (the checker and the gap cut)
JSON_DECIMALS = 6  # to_json rounds coordinates to micrometres
# Tolerance checks allow this much more, so that a plan exactly at a tolerance passes in memory and
# after the JSON's rounding alike (each rounded coordinate moves by up to 0.5e-6 m).
ROUNDING_SLACK_M = 10.0 ** -(JSON_DECIMALS - 1)

_CV_SHIFT = 4  # fixed-point fraction bits for cv2 drawing


def _round(arr: Any) -> list:
    return np.round(np.asarray(arr, dtype=np.float64), JSON_DECIMALS).tolist()


def _fmt(pt: np.ndarray) -> str:
    return f"({pt[0]:.3f}, {pt[1]:.3f})"


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file open()'s mode
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# --------------------------------------------------------------------------- 2-D helpers


def polygon_area(poly: np.ndarray) -> float:
    """Signed shoelace area (positive when counter-clockwise in a y-up frame)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def segments_intersect(p: np.ndarray, q: np.ndarray, eps: float = 1e-9) -> bool:
    """Whether closed segments ``p`` and ``q`` (``[2, 2]`` each) share a point."""
    o = [_cross(p[1] - p[0], q[k] - p[0]) for k in (0, 1)]
    o += [_cross(q[1] - q[0], p[k] - q[0]) for k in (0, 1)]
    if o[0] * o[1] < 0 and o[2] * o[3] < 0:
        return True
    tol = eps * max(1.0, float(np.abs(np.concatenate([p, q])).max()))
    return any(point_segment_distance(a, seg) <= tol for a, seg in ((q[0], p), (q[1], p), (p[0], q), (p[1], q)))


def polygon_self_intersection(poly: np.ndarray) -> tuple[int, int] | None:
    """The first pair of non-adjacent edges that touch, or ``None`` for a simple polygon."""
    n = len(poly)
    edges = [np.stack([poly[i], poly[(i + 1) % n]]) for i in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            adjacent = j == i + 1 or (i == 0 and j == n - 1)
            if adjacent:
                # Adjacent edges may only share their common vertex: fold-backs overlap.
                a, b = edges[i], edges[j]
                da, db = a[1] - a[0], b[1] - b[0]
                if abs(_cross(da, db)) <= 1e-12 * np.dot(da, da) * np.dot(db, db) and np.dot(da, db) < 0:
                    return (i, j)
                continue
            if segments_intersect(edges[i], edges[j]):
                return (i, j)
    return None


def point_segment_distance(pt: np.ndarray, seg: np.ndarray) -> float:
    """Euclidean distance from ``pt`` ``[2]`` to the closed segment ``seg`` ``[2, 2]``."""
    d = seg[1] - seg[0]
    dd = float(np.dot(d, d))
    t = 0.0 if dd == 0 else min(max(float(np.dot(pt - seg[0], d)) / dd, 0.0), 1.0)
    return float(np.hypot(*(pt - (seg[0] + t * d))))


def _subtract_segment(wall: np.ndarray, door: np.ndarray, tol: float,
                      parallel_deg: float = PARALLEL_DEG) -> tuple[list[np.ndarray], float]:
    """``wall`` minus the stretch covered by ``door`` when they are collinear (within
    ``parallel_deg`` and ``tol``), and the length removed. A zero-length wall or door is
    returned untouched."""
    e = wall[1] - wall[0]
    length = float(np.hypot(*e))
    d = door[1] - door[0]
    door_len = float(np.hypot(*d))
    if length < MIN_SEGMENT_M or door_len < MIN_SEGMENT_M:
        return [wall], 0.0
    e = e / length
    if abs(_cross(e, d / door_len)) > math.sin(math.radians(parallel_deg)):
        return [wall], 0.0
    if max(abs(_cross(e, x - wall[0])) for x in door) > tol:
        return [wall], 0.0
    t0, t1 = sorted(float(np.dot(x - wall[0], e)) for x in door)
    removed = min(t1, length) - max(t0, 0.0)
    if removed <= MIN_SEGMENT_M:
        return [wall], 0.0
    pieces = []
    for a, b in ((0.0, t0), (t1, length)):
        if b - a > MIN_SEGMENT_M:
            pieces.append(np.stack([wall[0] + a * e, wall[0] + b * e]))
    return pieces, removed


COVERED_ACTIONS = ("error", "remove")


def cut_door_gaps(fp: Plan, tol_m: float | None = None, on_covered: str = "error",
                  parallel_deg: float = PARALLEL_DEG, door_ids: Sequence[int] | None = None,
                  wall_ids: Sequence[int] | None = None) -> tuple[Plan, list[str]]:
    """``fp`` with a gap cut for every door, and one line per change.

    Every wall piece a door segment runs along (within ``parallel_deg``, and within ``tol_m`` of
    its line; default: half the wall thickness plus one pixel) is cut, however many overlap or
    follow each other through the opening; with a wall thickness the wall body is closed across
    it at both jambs, as S3D's door polygons' short edges do (unless a wall already closes it
    there). Zero-length doors cut nothing and zero-length walls are kept (the checker reports
    both). A wall entirely under a door raises :class:`InputError` (``on_covered="error"``) or
    is removed and listed (``"remove"``): nothing disappears silently. ``door_ids`` and
    ``wall_ids`` number the doors and walls in the lines (default: their positions), so that a
    caller that dropped some before can name them as the user's file does.
    """
    if on_covered not in COVERED_ACTIONS:
        raise ValueError(f"on_covered must be one of {COVERED_ACTIONS}, got {on_covered!r}")
    tol = fp.wall_thickness / 2 + fp.resolution if tol_m is None else tol_m
    door_ids = range(len(fp.doors)) if door_ids is None else door_ids
    wall_ids = range(len(fp.walls)) if wall_ids is None else wall_ids
    walls: list[tuple[np.ndarray, str]] = [(w, f"wall {wall_ids[i]}") for i, w in enumerate(fp.walls)]
    changes: list[str] = []
    for door, di in zip(fp.doors, door_ids):
        if not np.all(np.isfinite(door)) or np.hypot(*(door[1] - door[0])) < MIN_SEGMENT_M:
            continue
        cut, cut_any = [], False
        for w, src in walls:
            pieces, removed = _subtract_segment(w, door, tol, parallel_deg)
            if removed > 0:
                cut_any = True
                if pieces:
                    changes.append(f"cut door {di}'s gap ({removed:.3f} m) out of {src}")
                elif on_covered == "error":
                    raise InputError(f"{src} ({np.hypot(*(w[1] - w[0])):.3f} m) lies entirely under door {di}: "
                                     "cutting the door's gap would delete it (python -m cf2loc_jax.floorplan "
                                     "check PLAN --fix --out FIXED removes it and says so)")
                else:
                    changes.append(f"removed {src} ({np.hypot(*(w[1] - w[0])):.3f} m): it lies entirely "
                                   f"under door {di}")
            cut += [(p, src) for p in pieces]
        if cut_any and fp.wall_thickness > 0:
            box = opening_boxes(door[None], fp.wall_thickness)[0]
            for jamb in (box[[0, 3]], box[[1, 2]]):
                if not any(_same_segment(jamb, w, fp.resolution) for w, _ in cut):
                    cut.append((jamb, f"door {di}'s jamb"))
                    changes.append(f"closed the {fp.wall_thickness:.3f} m wall body at door {di}'s jamb "
                                   f"{_fmt(0.5 * (jamb[0] + jamb[1]))}")
        walls = cut
    out = dataclasses.replace(fp, walls=np.asarray([w for w, _ in walls]).reshape(-1, 2, 2))
    return out, changes


def _same_segment(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether segments ``a`` and ``b`` have the same ends (either order) within ``tol``."""
    return bool(np.all(np.hypot(*(a - b).T) <= tol) or np.all(np.hypot(*(a - b[::-1]).T) <= tol))


# --------------------------------------------------------------------------- rasters


def _cv_points(points_m: np.ndarray, resolution: float) -> np.ndarray:
    """Metres -> cv2 fixed-point pixel coordinates (cv2 puts pixel centres at integers)."""
    return np.round((np.asarray(points_m) / resolution - 0.5) * (1 << _CV_SHIFT)).astype(np.int32)


def _draw_segments(img: np.ndarray, segs: np.ndarray, resolution: float, color, width_m: float | None) -> None:
    thickness = 1 if width_m is None else max(1, int(round(width_m / resolution)))
    for s in _cv_points(segs, resolution):
        cv2.line(img, tuple(int(v) for v in s[0]), tuple(int(v) for v in s[1]), color, thickness,
                 cv2.LINE_8, _CV_SHIFT)


def _fill_polygons(img: np.ndarray, polys: Sequence[np.ndarray], resolution: float, color) -> None:
    if len(polys):
        cv2.fillPoly(img, [_cv_points(p, resolution) for p in polys], color, cv2.LINE_8, _CV_SHIFT)


def render_gray(fp: Plan) -> np.ndarray:
    """S3D/F3Loc ``map.png``: uint8 ``[H, W]``, walls as 1-px lines of 0 on 255."""
    img = np.full((fp.height_px, fp.width_px), 255, dtype=np.uint8)
    _draw_segments(img, fp.walls, fp.resolution, 0, None)
    return img


def polygon_mask(polys: Sequence[np.ndarray], resolution: float, height_px: int, width_px: int) -> np.ndarray:
    """bool ``[H, W]``: pixels whose centre lies inside any polygon (even-odd rule per polygon)."""
    mask = np.zeros((height_px, width_px), dtype=bool)
    for poly in polys:
        a = np.asarray(poly, dtype=np.float64) / resolution  # pixel units
        # Only the polygon's bounding box of pixel centres can be inside.
        r0 = max(0, int(np.ceil(a[:, 1].min() - 0.5)))
        r1 = min(height_px, int(np.floor(a[:, 1].max() - 0.5)) + 1)
        c0 = max(0, int(np.ceil(a[:, 0].min() - 0.5)))
        c1 = min(width_px, int(np.floor(a[:, 0].max() - 0.5)) + 1)
        if r1 <= r0 or c1 <= c0:
            continue
        b = np.roll(a, -1, axis=0)
        yc = np.arange(r0, r1) + 0.5
        crosses = (a[None, :, 1] <= yc[:, None]) != (b[None, :, 1] <= yc[:, None])  # [rows, E]
        rows, edges = np.nonzero(crosses)
        if rows.size == 0:
            continue
        ea, eb = a[edges], b[edges]
        x = ea[:, 0] + (yc[rows] - ea[:, 1]) * (eb[:, 0] - ea[:, 0]) / (eb[:, 1] - ea[:, 1])
        # Each crossing toggles the parity of every pixel centre to its right.
        start = np.clip(np.ceil(x - 0.5), c0, c1).astype(np.int64) - c0
        toggles = np.zeros((r1 - r0, c1 - c0 + 1), dtype=np.int32)
        np.add.at(toggles, (rows, start), 1)
        mask[r0:r1, c0:c1] |= (np.cumsum(toggles, axis=1)[:, : c1 - c0] & 1).astype(bool)
    return mask


def free_mask(fp: Plan) -> np.ndarray:
    """bool ``[H, W]``: pixels centred inside a room and not on a wall line (where poses may be)."""
    return polygon_mask(fp.rooms, fp.resolution, fp.height_px, fp.width_px) & (render_gray(fp) == 255)


def opening_boxes(segs: np.ndarray, thickness_m: float) -> list[np.ndarray]:
    """Rectangles ``[4, 2]`` of the given thickness centred on each segment (door/window boxes)."""
    boxes = []
    for s in segs:
        d = s[1] - s[0]
        n = np.array([-d[1], d[0]]) / np.hypot(*d) * thickness_m / 2
        boxes.append(np.stack([s[0] + n, s[1] + n, s[1] - n, s[0] - n]))
    return boxes
