"""Zillow Indoor Dataset (ZInD) tours: schema parsing, metric floor geometry, perspective views.

A raw tour is ``<tour>/zind_data.json`` + ``<tour>/panos/*.jpg`` (zillow/zind
``data_organization.md``). This module reads the JSON into typed records, turns one floor into
metric geometry (rooms, doors, openings, windows, cameras) and cuts perspective views out of the
equirectangular panoramas; :mod:`cf2loc_jax.data.prepare_zind` writes the ``zind`` layout.

Coordinate frames and the mirror question (REFERENCE.md §2)
-----------------------------------------------------------
* **Pano-local frame** (zillow/zind ``code/transformations.py``): a layout vertex ``(x, y)`` is in
  units of the camera height (``camera_height`` is 1). Pano column ``u`` of a ``W``-wide
  panorama has azimuth ``phi = 2*pi*u/(W-1) - pi`` and looks along ``(-sin phi, cos phi)``
  ("the x-axis flip aligns the handedness of the pano and room shape coordinate systems"):
  moving right in the panorama turns from ``+y`` towards ``-x``.
* **Global frame**: ``p_global = R(rho) p_local * scale + translation`` with ``R`` the usual
  ``[[c, -s], [s, c]]`` (zillow's ``Transformation2D.to_global``), ``rho`` =
  ``floor_plan_transformation.rotation`` in degrees. Metres: ``* scale_meters_per_coordinate``,
  then (official CF2Loc ``scripts/prepare_zind.py``) rotated by ``-rotation`` of
  ``floorplan_to_redraw_transformation`` so the walls align with the raster floor plan.
  Plotted with ``row = +y`` this frame is the true top view (the raster floor plan's frame:
  zillow's raster-to-vector alignment is a similarity without reflection).
* **Views**: the official cut (``pano_to_perspective``) centres the view of yaw ``psi`` on
  ``phi = psi - 180 deg``; the view's right is the panorama's right. So in the global frame the
  view looks along ``rho' + psi - 90 deg`` (``rho' = rho - redraw rotation``), and its left edge is
  40 deg counter-clockwise *in the true top view*, i.e. at ``heading - 40 deg`` in a row-down frame.
* **Official poses**: ``theta = radians(90 - rho') - radians(psi)`` -- the *negated* true
  heading. The official script draws the map with ``row = +y`` and casts depth rays along
  ``(cos, +sin)(theta + offsets)``, which is the mirror image of the view. SemRayLoc stores the
  same ``theta`` and casts ``(cos, -sin)`` on the same ``row = +y`` map: the true heading, but
  with column 0 at ``heading - fov/2``, F3Loc's column order mirrored.

**Our convention** (``frame="consistent"``, the default): the map is drawn with ``row = -y``
(a vertical mirror of the true top view, the handedness of F3Loc's Structured3D maps) and the pose
keeps the official ``theta``. In that frame ``theta`` *is* the heading ``(cos, sin)`` in
``(col, row)`` and the image's left edge looks along ``theta + fov/2``, exactly the internal
convention of REFERENCE.md §1-2, so :func:`cf2loc_jax.floorplan.rays.depth_columns` gives a depth40 that
agrees with the panorama. Evidence on zillow/zind's ``sample_tour`` (32 panoramas, 128 views),
prepared in both frames: depth40 against the depth of each panorama's own annotated layout
(:func:`layout_depth_columns`) has a median absolute error of 0.050 m with ``row = -y`` (about
half the drawn wall width) and 0.746 m with ``row = +y`` (the official script's own output:
0.735 m). From the pixels alone: the vertical image gradient at the wall-floor row predicted
from depth (row ``cy + fy * camera_height / depth``) is higher with ``row = -y`` in 29 of 32
panoramas (full 360 deg; mean 26.1 vs 17.0) and in 36 of the 49 views whose floor line is in the
image. ``tests/test_zind.py`` checks the same on an analytically rendered tour.
``frame="official"`` reproduces the official layout (``row = +y``, same ``theta``) for the
released checkpoints, whose training data had this mirror.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from typing import Any, Iterator

import cv2
import numpy as np

from cf2loc_jax.floorplan import plan as fplan

from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.core import geometry as G
from cf2loc_jax.core.errors import InputError

FRAMES = ("consistent", "official")
GEOMETRY_SOURCES = ("merger", "redraw")

# Official CF2Loc prepare_zind.py defaults (named so every magic number has one home).
DEFAULT_FOV_DEG = 80.0
DEFAULT_YAWS_DEG = (0.0, 90.0, 180.0, 270.0)
DEFAULT_VIEW_HW = (360, 640)
DEFAULT_RESOLUTION = 0.01  # m/px of map.png
DEFAULT_PADDING_M = 0.5  # free margin around rooms and cameras
DEFAULT_WALL_THICKNESS_M = 0.08  # official line width of the room outlines
DOOR_ON_WALL_TOL_M = 0.02  # a door/opening cuts the walls it lies along within this distance


# --------------------------------------------------------------------------- schema records


@dataclasses.dataclass(frozen=True)
class Transform2D:
    """``floor_plan_transformation``: local (camera-height units) -> global coordinates."""

    rotation_deg: float
    translation: tuple[float, float]
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``R(rotation) p * scale + translation`` for points ``[..., 2]`` (an SE(2) pose applied to
        the scaled points: zillow's ``Transformation2D.to_global``)."""
        pose = np.array([*self.translation, math.radians(self.rotation_deg)])
        return _apply(pose, np.asarray(points, dtype=np.float64) * self.scale)


@dataclasses.dataclass(frozen=True, eq=False)
class Layout:
    """One layout (``layout_complete`` / ``layout_raw`` / a redraw room) in its own frame.

    ``vertices`` ``[K, 2]``; ``doors``, ``openings``, ``windows`` ``[N, 2, 2]`` segments.
    """

    vertices: np.ndarray
    doors: np.ndarray
    openings: np.ndarray
    windows: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Pano:
    """One panorama of ``merger/<floor>/<complete room>/<partial room>/<pano>``."""

    name: str
    complete_room: str
    partial_room: str
    image_path: str
    transform: Transform2D
    camera_height: float
    is_primary: bool
    is_inside: bool
    label: str
    layout_complete: Layout | None


@dataclasses.dataclass(frozen=True, eq=False)
class Floor:
    """One floor: its metric scale (``None`` when ZInD has none) and panoramas in official order."""

    name: str
    scale_m: float | None
    redraw_rotation_deg: float
    panos: tuple[Pano, ...]
    redraw_rooms: tuple[Layout, ...]


@dataclasses.dataclass(frozen=True, eq=False)
class Tour:
    path: str  # the zind_data.json file
    floors: tuple[Floor, ...]

    @property
    def directory(self) -> str:
        return os.path.dirname(self.path)


# --------------------------------------------------------------------------- parsing


def _num(value: Any, where: str, path: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value!r}", path)
    if positive and value <= 0:
        raise InputError(f"{where}: expected a positive number, got {value!r}", path)
    return float(value)


def _get(d: Any, key: str, where: str, path: str) -> Any:
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected an object", path)
    if key not in d:
        raise InputError(f"{where}: missing key {key!r}", path)
    return d[key]


def _array(value: Any, shape: tuple[int, ...], what: str, where: str, path: str) -> np.ndarray:
    """A finite float array ``[N, *shape]`` (``N`` may be 0) or an :class:`InputError`."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected {what}", path) from None
    if arr.size == 0:
        return np.zeros((0, *shape))
    if arr.shape[1:] != shape or not np.isfinite(arr).all():
        raise InputError(f"{where}: expected {what} (finite), got shape {arr.shape}", path)
    return arr


def _wdo_segments(value: Any, where: str, path: str) -> np.ndarray:
    """Merger W/D/O: a flat list of triplets (left point, right point, (bottom z, top z));
    the official script also accepts plain pairs. Returns ``[N, 2, 2]``."""
    pts = _array(value, (2,), "a list of [x, y] points", where, path)
    n = len(pts)
    if n == 0:
        return np.zeros((0, 2, 2))
    step = 3 if n % 3 == 0 else 2 if n % 2 == 0 else 0
    if not step:
        raise InputError(f"{where}: {n} points is neither triplets nor pairs", path)
    return np.stack([pts[i : i + 2] for i in range(0, n, step)])


def _pair_segments(value: Any, where: str, path: str) -> np.ndarray:
    """Redraw W/D: a list of ``[[x0, y0], [x1, y1]]``."""
    return _array(value, (2, 2), "a list of [[x0, y0], [x1, y1]] segments", where, path)


def _layout(d: Any, where: str, path: str, pairs: bool = False) -> Layout:
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected an object", path)
    seg = _pair_segments if pairs else _wdo_segments
    return Layout(
        vertices=_array(_get(d, "vertices", where, path), (2,), "a list of [x, y] points", f"{where}/vertices", path),
        doors=seg(d.get("doors", []), f"{where}/doors", path),
        openings=seg(d.get("openings", []), f"{where}/openings", path),
        windows=seg(d.get("windows", []), f"{where}/windows", path),
    )


def _pano(d: Any, names: tuple[str, str, str], where: str, path: str) -> Pano:
    t = _get(d, "floor_plan_transformation", where, path)
    tw = f"{where}/floor_plan_transformation"
    trans = _get(t, "translation", tw, path)
    if not (isinstance(trans, (list, tuple)) and len(trans) == 2):
        raise InputError(f"{tw}/translation: expected [x, y], got {trans!r}", path)
    transform = Transform2D(
        rotation_deg=_num(_get(t, "rotation", tw, path), f"{tw}/rotation", path),
        translation=(_num(trans[0], f"{tw}/translation", path), _num(trans[1], f"{tw}/translation", path)),
        scale=_num(_get(t, "scale", tw, path), f"{tw}/scale", path, positive=True),
    )
    image_path = _get(d, "image_path", where, path)
    if not isinstance(image_path, str) or not image_path:
        raise InputError(f"{where}/image_path: expected a relative file path, got {image_path!r}", path)
    layout = d.get("layout_complete")
    return Pano(
        name=names[2],
        complete_room=names[0],
        partial_room=names[1],
        image_path=image_path,
        transform=transform,
        camera_height=_num(d.get("camera_height", 1.0), f"{where}/camera_height", path, positive=True),
        is_primary=bool(d.get("is_primary", False)),
        is_inside=bool(d.get("is_inside", True)),
        label=str(d.get("label", "")),
        layout_complete=None if layout is None else _layout(layout, f"{where}/layout_complete", path),
    )


def _iter_sorted(d: Any, where: str, path: str) -> Iterator[tuple[str, Any]]:
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected an object", path)
    for key in sorted(d):
        yield key, d[key]


def parse_tour(data: Any, path: str) -> Tour:
    """Typed records of a parsed ``zind_data.json`` (``path`` names it in errors).

    Panoramas keep the official order: complete room, partial room, pano name, each sorted as
    strings. A floor's scale is ``None`` when ZInD has none; see :func:`scaled_floors`.
    """
    if not isinstance(data, dict):
        raise InputError("expected a JSON object at the top level", path)
    merger = _get(data, "merger", "zind_data", path)
    scales = _get(data, "scale_meters_per_coordinate", "zind_data", path)
    if not isinstance(scales, dict):
        raise InputError("scale_meters_per_coordinate: expected an object", path)
    redraw_tf = data.get("floorplan_to_redraw_transformation") or {}
    redraw = data.get("redraw") or {}
    floors = []
    for floor_name, rooms in _iter_sorted(merger, "merger", path):
        scale = scales.get(floor_name)
        if scale is not None:
            scale = _num(scale, f"scale_meters_per_coordinate/{floor_name}", path, positive=True)
        tf = redraw_tf.get(floor_name) or {}
        redraw_rot = _num(tf.get("rotation", 0.0), f"floorplan_to_redraw_transformation/{floor_name}/rotation", path)
        panos = []
        for cr, partials in _iter_sorted(rooms, f"merger/{floor_name}", path):
            for pr, pano_dict in _iter_sorted(partials, f"merger/{floor_name}/{cr}", path):
                for pn, pano in _iter_sorted(pano_dict, f"merger/{floor_name}/{cr}/{pr}", path):
                    panos.append(_pano(pano, (cr, pr, pn), f"merger/{floor_name}/{cr}/{pr}/{pn}", path))
        redraw_rooms = tuple(
            _layout(room, f"redraw/{floor_name}/{rn}", path, pairs=True)
            for rn, room in _iter_sorted(redraw.get(floor_name) or {}, f"redraw/{floor_name}", path)
        )
        floors.append(Floor(floor_name, scale, redraw_rot, tuple(panos), redraw_rooms))
    return Tour(path=os.fspath(path), floors=tuple(floors))


def read_tour(path: str | os.PathLike) -> Tour:
    """Read and parse ``zind_data.json``; any problem is an :class:`InputError` naming the file."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path) from None
    except UnicodeDecodeError as e:
        raise InputError(f"not UTF-8 text ({e.reason})", path) from None
    except json.JSONDecodeError as e:
        raise InputError(f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}", path) from None
    return parse_tour(data, path)


def scaled_floors(tour: Tour) -> tuple[Floor, ...]:
    """The floors with a metric scale and at least one panorama; a tour without any is bad input."""
    floors = tuple(f for f in tour.floors if f.scale_m is not None and f.panos)
    if not floors:
        if not tour.floors:
            raise InputError("no floors under 'merger'", tour.path)
        names = ", ".join(f.name for f in tour.floors)
        raise InputError(f"tour without scale: scale_meters_per_coordinate is null for every floor ({names})", tour.path)
    return floors


# --------------------------------------------------------------------------- metric geometry


def _apply(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """:func:`cf2loc_jax.core.geometry.transform_points` for points of any leading shape ``[..., 2]``."""
    pts = np.asarray(points, dtype=np.float64)
    return G.transform_points(pose, pts.reshape(-1, 2)).reshape(pts.shape)


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """A panorama's camera in the metric floor frame.

    ``heading`` is the official ``theta`` of the pano (``radians(90 - rho')``); the view of
    yaw ``psi`` has ``heading - radians(psi)`` (:func:`view_heading`).
    """

    pano: Pano
    position_m: np.ndarray  # [2]
    heading: float
    height_m: float


@dataclasses.dataclass(frozen=True, eq=False)
class FloorGeometry:
    """One floor in metres, in the redraw-aligned global frame (``row = +y`` is the top view).

    ``rooms``: ``[K, 2]`` polygons; ``doors``, ``openings``, ``windows``: ``[N, 2, 2]``.
    """

    rooms: tuple[np.ndarray, ...]
    room_labels: tuple[str, ...]
    doors: np.ndarray
    openings: np.ndarray
    windows: np.ndarray
    cameras: tuple[Camera, ...]


def floor_geometry(floor: Floor, source: str = "merger", path: str | None = None) -> FloorGeometry:
    """Metric geometry of a scaled floor.

    ``source="merger"`` (official): each complete room's ``layout_complete`` of its first
    partial room's first panorama (sorted names), with that room's doors, openings and windows.
    ``source="redraw"``: ZInD's cleaned-up final floor plan (``redraw``; no openings).
    Cameras always come from ``merger``, in the official order.
    """
    if source not in GEOMETRY_SOURCES:
        raise ValueError(f"source must be one of {GEOMETRY_SOURCES}, got {source!r}")
    if floor.scale_m is None:
        raise InputError(f"{floor.name} has no scale", path)
    scale, rot = floor.scale_m, -floor.redraw_rotation_deg
    align = np.array([0.0, 0.0, math.radians(rot)])  # the official turn onto the redraw axes

    def metric(global_pts: np.ndarray) -> np.ndarray:
        return _apply(align, np.asarray(global_pts, dtype=np.float64) * scale)

    rooms, labels, doors, openings, windows = [], [], [], [], []
    if source == "merger":
        seen = set()
        for pano in floor.panos:
            if pano.complete_room in seen:
                continue
            seen.add(pano.complete_room)
            lay = pano.layout_complete
            if lay is None:
                raise InputError(
                    f"merger/{floor.name}/{pano.complete_room}/{pano.partial_room}/{pano.name}: "
                    "missing key 'layout_complete'",
                    path,
                )
            if len(lay.vertices) >= 3:
                rooms.append(metric(pano.transform.apply(lay.vertices)))
                labels.append(pano.label)
            doors += list(metric(pano.transform.apply(lay.doors)))
            openings += list(metric(pano.transform.apply(lay.openings)))
            windows += list(metric(pano.transform.apply(lay.windows)))
    else:
        for lay in floor.redraw_rooms:
            if len(lay.vertices) >= 3:
                rooms.append(metric(lay.vertices))
                labels.append("")
            doors += list(metric(lay.doors))
            windows += list(metric(lay.windows))
    if not rooms:
        raise InputError(f"{floor.name}: no room with at least 3 vertices in {source!r}", path)
    cameras = tuple(
        Camera(
            pano=p,
            position_m=metric(np.asarray(p.transform.translation)),
            heading=float(G.wrap_angle(math.radians(90.0 - (p.transform.rotation_deg + rot)))),
            height_m=p.camera_height * p.transform.scale * scale,
        )
        for p in floor.panos
    )
    seg = lambda s: np.asarray(s, dtype=np.float64).reshape(-1, 2, 2)  # noqa: E731
    return FloorGeometry(tuple(rooms), tuple(labels), seg(doors), seg(openings), seg(windows), cameras)


def view_heading(camera_heading: float, yaw_deg: float) -> float:
    """Pose ``theta`` of the view of yaw ``yaw_deg`` (official: ``heading - radians(yaw)``)."""
    return float(G.wrap_angle(camera_heading - math.radians(yaw_deg)))


def frame_sign(frame: str) -> float:
    """``y`` multiplier from the metric frame to the map frame: -1 for ``consistent`` (mirror)."""
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    return -1.0 if frame == "consistent" else 1.0


# --------------------------------------------------------------------------- maps


def to_floorplan(
    geom: FloorGeometry,
    frame: str = "consistent",
    resolution: float = DEFAULT_RESOLUTION,
    padding_m: float = DEFAULT_PADDING_M,
    wall_thickness_m: float = DEFAULT_WALL_THICKNESS_M,
) -> tuple[fplan.Floorplan, np.ndarray]:
    """The floor as a :class:`~cf2loc_jax.floorplan.plan.Floorplan` and the cameras in map pixels ``[N, 2]``.

    ``frame`` picks the map's ``y`` direction (module docstring). The raster spans the rooms and
    cameras plus ``padding_m`` on every side (``ceil(extent / res) + 1`` px, as the official
    script). Walls are the room outlines with a gap at every door and opening; each gap is the
    annotated width once :func:`render_gray` draws the walls ``wall_thickness_m`` wide.
    """
    flip = np.array([1.0, frame_sign(frame)])
    rooms = [r * flip for r in geom.rooms]
    cams = np.stack([c.position_m * flip for c in geom.cameras]).reshape(-1, 2)
    pts = np.concatenate(rooms + [cams])
    lo = pts.min(axis=0) - padding_m
    size = pts.max(axis=0) + padding_m - lo
    width, height = (int(math.ceil(v / resolution - 1e-9)) + 1 for v in size)
    rooms = [r - lo for r in rooms]
    shift = lambda segs: np.asarray(segs).reshape(-1, 2, 2) * flip - lo  # noqa: E731
    walls = np.concatenate([np.stack([r, np.roll(r, -1, axis=0)], axis=1) for r in rooms])
    walls = walls[np.linalg.norm(walls[:, 1] - walls[:, 0], axis=-1) > plan_geometry.MIN_SEGMENT_M]
    doors, gaps = shift(geom.doors), shift(np.concatenate([geom.doors, geom.openings]))
    # Extend every gap by half the wall width at both ends: the drawn walls' round caps close
    # that much again.
    d = gaps[:, 1] - gaps[:, 0]
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    ok = n[:, 0] > plan_geometry.MIN_SEGMENT_M
    ext = np.where(ok[:, None], d / np.where(ok[:, None], n, 1.0), 0.0) * (wall_thickness_m / 2.0)
    gaps = np.stack([gaps[:, 0] - ext, gaps[:, 1] + ext], axis=1)[ok]
    cut = fplan.Floorplan(walls=walls, rooms=tuple(rooms), resolution=resolution, width_px=width,
                          height_px=height, doors=gaps).with_door_gaps(tol_m=DOOR_ON_WALL_TOL_M, on_covered="remove")
    fp = dataclasses.replace(
        cut,
        doors=doors,
        windows=shift(geom.windows),
        room_labels=geom.room_labels if any(geom.room_labels) else (),
        wall_thickness=wall_thickness_m,
    )
    return fp, (cams - lo) / resolution


def render_gray(fp: fplan.Floorplan) -> np.ndarray:
    """``map.png``: :func:`cf2loc_jax.floorplan.plan.render_gray`'s 1-px walls widened to
    ``fp.wall_thickness`` (rounded up to an odd pixel count so they stay centred), as the official
    ZInD map draws its room outlines."""
    gray = plan_geometry.render_gray(fp)
    k = int(math.ceil(fp.wall_thickness / fp.resolution - 1e-9)) | 1
    if k > 1:
        gray = cv2.erode(gray, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return gray


# --------------------------------------------------------------------------- panoramas


JPEG_EOI = b"\xff\xd9"
JPEG_SOI = b"\xff\xd8"
TAIL_BYTES = 64  # some writers pad after the end-of-image marker


def _truncation(path: str) -> str | None:
    """Why the image file is cut short, or None. cv2 decodes a truncated JPEG into a gray
    bottom without an error; a JPEG must end with its end-of-image marker, and other formats
    are fully decoded once by PIL (which refuses truncated data)."""
    with open(path, "rb") as f:
        head = f.read(2)
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - TAIL_BYTES))
        tail = f.read()
    if head == JPEG_SOI:
        return None if JPEG_EOI in tail else "panorama is truncated (the JPEG has no end-of-image marker)"
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
    except (OSError, ValueError, SyntaxError) as e:
        return f"panorama is truncated or damaged ({e})"
    return None


def read_panorama(path: str | os.PathLike) -> np.ndarray:
    """BGR uint8 equirectangular panorama; unreadable files and non-2:1 images are bad input."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError("panorama not found", path)
    truncated = _truncation(path)
    if truncated:
        raise InputError(truncated, path)
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise InputError("cannot decode panorama image", path)
    h, w = img.shape[:2]
    if w != 2 * h:
        raise InputError(f"panorama must be equirectangular 2:1, got {w}x{h}", path)
    return img


def perspective_focals(view_hw: tuple[int, int] = DEFAULT_VIEW_HW, fov_deg: float = DEFAULT_FOV_DEG) -> tuple[float, float]:
    """Focal lengths ``(fx, fy)`` in pixels of the official cut.

    The official grid spans ``tan(+-fov/2)`` over ``w - 1`` pixel steps horizontally and
    ``tan(+-vfov/2)`` with ``vfov = h / w * fov`` over ``h - 1`` steps vertically, so its pixels
    are not square (``fx ~ 381``, ``fy ~ 433`` at 360x640, 80 deg).
    """
    h, w = view_hw
    vfov = h / w * fov_deg
    return (w - 1) / (2.0 * math.tan(math.radians(fov_deg) / 2.0)), (h - 1) / (2.0 * math.tan(math.radians(vfov) / 2.0))


@functools.lru_cache(maxsize=32)
def perspective_grid(
    pano_hw: tuple[int, int],
    yaw_deg: float,
    view_hw: tuple[int, int] = DEFAULT_VIEW_HW,
    fov_deg: float = DEFAULT_FOV_DEG,
) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` grids ``(map_x, map_y)`` float32 ``[h, w]`` of the official cut.

    View pixel ``(r, c)`` has the camera ray ``(1, a_c, b_r)`` (forward, right, up) with
    ``a_c = (c - (w-1)/2) / fx`` and ``b_r = -(r - (h-1)/2) / fy`` (:func:`perspective_focals`),
    turned about the vertical by ``yaw - 180 deg``; its longitude ``lon`` in ``(-pi, pi]`` and
    latitude ``lat`` map to panorama pixel ``((lon/pi + 1)(W-1)/2, (1 - 2 lat/pi)(H-1)/2)``.
    """
    h, w = view_hw
    fx, fy = perspective_focals(view_hw, fov_deg)
    a = (np.arange(w) - (w - 1) / 2.0) / fx
    b = -(np.arange(h) - (h - 1) / 2.0) / fy
    alpha = math.radians(yaw_deg - 180.0)
    ca, sa = math.cos(alpha), math.sin(alpha)
    fwd = ca - a * sa  # [w]: the ray's horizontal components after the yaw turn
    side = sa + a * ca
    lon = np.arctan2(side, fwd)
    lat = np.arctan2(b[:, None], np.hypot(fwd, side)[None, :])
    ph, pw = pano_hw
    map_x = np.broadcast_to((lon / math.pi + 1.0) * (pw - 1) / 2.0, (h, w))
    map_y = (1.0 - lat / (math.pi / 2.0)) * (ph - 1) / 2.0
    out = (np.ascontiguousarray(map_x, dtype=np.float32), np.ascontiguousarray(map_y, dtype=np.float32))
    for arr in out:
        arr.flags.writeable = False
    return out


INTERPOLATIONS = {"cubic": cv2.INTER_CUBIC, "linear": cv2.INTER_LINEAR}


def cut_perspective(
    pano: np.ndarray,
    yaw_deg: float,
    view_hw: tuple[int, int] = DEFAULT_VIEW_HW,
    fov_deg: float = DEFAULT_FOV_DEG,
    interpolation: str = "cubic",
) -> np.ndarray:
    """The perspective view of yaw ``yaw_deg`` (``cv2.remap``, wrapping across the seam).

    ``interpolation="cubic"`` is the official (and SemRayLoc's) choice; ``"linear"`` is bilinear.
    """
    map_x, map_y = perspective_grid(tuple(pano.shape[:2]), float(yaw_deg), tuple(view_hw), float(fov_deg))
    return cv2.remap(pano, map_x, map_y, INTERPOLATIONS[interpolation], borderMode=cv2.BORDER_WRAP)


# --------------------------------------------------------------------------- layout check


def ray_polygon_range(origin: np.ndarray, angles: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Range from ``origin`` ``[2]`` along each direction ``(cos a, sin a)`` to the first edge of
    the closed ``polygon`` ``[K, 2]`` (``inf`` where a ray misses)."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=-1)[:, None, :]  # [N, 1, 2]
    e0 = np.asarray(polygon, dtype=np.float64)[None]
    ev = np.roll(e0, -1, axis=1) - e0  # [1, K, 2]
    w = e0 - np.asarray(origin, dtype=np.float64)
    den = d[..., 0] * ev[..., 1] - d[..., 1] * ev[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * ev[..., 1] - w[..., 1] * ev[..., 0]) / den
        s = (w[..., 0] * d[..., 1] - w[..., 1] * d[..., 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
    return np.where(hit, t, np.inf).min(axis=1)


def layout_depth_columns(camera: Camera, yaw_deg: float, column_angles: np.ndarray) -> np.ndarray:
    """z-depth in metres of each depth column of a view, from the panorama's own annotated
    ``layout_complete`` in its local frame (ZInD's pano spec; no map, no pose convention).

    Column ``i`` (angle ``column_angles[i]`` left of the heading, depth40 order) is pano azimuth
    ``phi = yaw - 180 deg - angle``. ``nan`` where the pano has no layout or the ray misses it.
    """
    lay = camera.pano.layout_complete
    c = np.asarray(column_angles, dtype=np.float64)
    if lay is None or len(lay.vertices) < 3:
        return np.full(c.shape, np.nan)
    phi = math.radians(yaw_deg - 180.0) - c
    # Local direction (-sin phi, cos phi) has angle phi + 90 deg in the local x-y plane.
    r = ray_polygon_range(np.zeros(2), phi + math.pi / 2.0, lay.vertices)
    metres_per_unit = camera.height_m / camera.pano.camera_height  # local unit = camera height
    depth = r * metres_per_unit * np.cos(c)
    return np.where(np.isfinite(depth), depth, np.nan)
