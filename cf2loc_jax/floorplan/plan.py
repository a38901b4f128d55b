"""One floorplan model: vector geometry in metres, its rasters, and the refiner's map crops.

A :class:`Floorplan` holds walls, doors and windows as line segments and rooms as polygons, all in
metres in the raster frame: the origin is the raster's top-left corner, ``x`` grows to the right
(``x = col * resolution``) and ``y`` grows downwards (``y = row * resolution``), so a pose in
metres divided by ``resolution`` is the internal pixel pose of REFERENCE.md §1. A pixel
``(row, col)`` covers ``[col, col+1) x [row, row+1)`` in pixel units, as in :mod:`cf2loc_jax.floorplan.rays`.

Rasters follow the public datasets:

* :func:`render_gray` -- Structured3D/F3Loc ``map.png``: walls 0 on 255, 1-px lines. F3Loc's
  ``s3d/process/viewmap_s3d.py`` draws every room polygon's edges, cuts the edges a door
  overlaps (a door is a gap, closed across the wall's thickness by the door polygon's short
  edges) and never draws windows (the wall stays closed). Here the ``walls`` *are* those
  lines: they must already leave gaps at doors (:meth:`Floorplan.with_door_gaps` cuts them for
  a plan drawn with continuous walls); doors and windows are annotations that only the
  semantic map and the renderer use.
* :func:`render_semantic` -- SemRayLoc's ``floorplan_semantic.png`` (``data_utils/s3d/
  create_floorplans.py``): the house footprint black, rooms white with black outlines, doors red
  and windows blue, each filled and outlined, with matplotlib's line widths at SemRayLoc's
  0.005 m/px, 1000 dpi (see the ``SEMANTIC_*`` constants).
* :func:`semantic_labels` / :func:`onehot` -- the official 5-class decoding (free, wall, door,
  window, other) of a colour map.

JSON schema (``"format": "cf2loc-floorplan"``, ``"version": 1``) -- bring your own floorplan
-------------------------------------------------------------------------------------------
A floorplan file is one JSON object (also accepted: an object with the floorplan under the key
``"floorplan"``, e.g. a synthetic ``scene.json``). Lengths are metres in the raster frame above::

    {
      "format": "cf2loc-floorplan", "version": 1,
      "resolution": 0.02,              # metres per pixel of the raster (required, > 0)
      "width_px": 600, "height_px": 450,   # raster size (optional: fitted to the geometry
                                           #   plus a 0.5 m margin when absent)
      "wall_thickness": 0.12,          # optional, metres (0 = thin walls); sizes door and
                                       #   window boxes in the semantic map
      "walls":   [[[x0, y0], [x1, y1]], ...],   # required, >= 1; the obstacle lines, with
                                                #   gaps where doors are
      "doors":   [[[x0, y0], [x1, y1]], ...],   # optional; across the opening, on the
                                                #   wall's centre line
      "windows": [[[x0, y0], [x1, y1]], ...],   # optional; along a wall
      "rooms": [{"polygon": [[x, y], ...], "label": "kitchen"}, ...]
                                       # required, >= 1 simple polygon; the free space
                                       #   where a camera may stand ("label" optional)
    }

:meth:`Floorplan.validate` rejects (with :class:`~cf2loc_jax.core.errors.InputError`, listing every
problem): a non-positive resolution, malformed arrays, zero-length segments, geometry outside the
raster, rooms with fewer than 3 vertices, self-intersections or below ``min_room_area_m2`` (1 m²),
a door or window that is not on a wall (told apart: an end overhanging its wall, a door over an
opening with no wall, a door covering its whole wall piece, a door off the wall line), walls that
run through a doorway (doors must be gaps) and a plan without free space; it warns about rooms
open to the outside. :mod:`cf2loc_jax.floorplan.check` holds these checks and the repairs
(``python -m cf2loc_jax.floorplan check PLAN.json [--fix --out FIXED.json]``).
``docs/floorplan_schema.md`` has an example.

Chance level: :func:`camera_free_space` is the free space a camera may stand in for a dataset's
map: the plan's rooms when the scene folder has a floorplan JSON, else a raster fallback.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import logging
from typing import Any, Sequence

import cv2
import numpy as np

from cf2loc_jax.core.errors import InputError, InputErrors

from cf2loc_jax.floorplan import check as floorplan_check
from cf2loc_jax.floorplan.geometry import (
    _round, write_text_atomic, cut_door_gaps, _draw_segments, _fill_polygons, polygon_mask, opening_boxes, MAX_RASTER_PX,
)

log = logging.getLogger(__name__)

FORMAT_NAME = "cf2loc-floorplan"
FORMAT_VERSION = 1

S3D_RESOLUTION = 0.02  # m/px of Structured3D's (F3Loc) map.png
DEFAULT_MARGIN_M = 0.5  # F3Loc's map bounds reserve 0.5 m around the geometry

# SemRayLoc draws with matplotlib's default 1.5 pt lines (3 pt for doors) at 1000 dpi on a
# 0.005 m/px canvas: 1.5 / 72 * 1000 px * 0.005 m/px = 0.104 m.
SEMANTIC_LINE_M = 1.5 / 72.0 * 1000.0 * 0.005
SEMANTIC_DOOR_LINE_M = 3.0 / 72.0 * 1000.0 * 0.005

# Colours (RGB) and the official 5-class label ids.
COLOR_FREE = (255, 255, 255)
COLOR_WALL = (0, 0, 0)
COLOR_DOOR = (255, 0, 0)
COLOR_WINDOW = (0, 0, 255)
LABEL_FREE, LABEL_WALL, LABEL_DOOR, LABEL_WINDOW, LABEL_OTHER = range(5)
NUM_LABELS = 5

# Official refiner crop (configs/PoseLocalRefiner_S3D_Dense.yaml).
CROP_SIZE_M = 5.0
CROP_OUT_SIZE = 256



# --------------------------------------------------------------------------- model


def _segments(value: Any, name: str, path: str | None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a list of [[x0, y0], [x1, y1]] segments", path) from None
    if arr.size == 0:
        return np.zeros((0, 2, 2))
    if arr.ndim != 3 or arr.shape[1:] != (2, 2):
        raise InputError(
            f"{name} must be a list of [[x0, y0], [x1, y1]] segments, got shape {arr.shape}", path
        )
    return arr


def _freeze(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=np.float64)
    arr.flags.writeable = False
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class Floorplan:
    """Vector floorplan in metres (raster frame, see the module docstring).

    ``walls``, ``doors``, ``windows``: ``[N, 2, 2]`` segments; ``rooms``: ``[K, 2]`` polygons;
    ``room_labels``: one string per room or empty; ``resolution``: m/px of the raster of
    ``width_px x height_px`` pixels; ``wall_thickness``: metres (0 = thin walls).
    """

    walls: np.ndarray
    rooms: tuple[np.ndarray, ...]
    resolution: float
    width_px: int
    height_px: int
    doors: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2, 2)))
    windows: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2, 2)))
    room_labels: tuple[str, ...] = ()
    wall_thickness: float = 0.0

    def __post_init__(self):
        set_ = object.__setattr__
        for name in ("walls", "doors", "windows"):
            set_(self, name, _freeze(_segments(getattr(self, name), name, None)))
        set_(self, "rooms", tuple(_freeze(np.asarray(r, dtype=np.float64)) for r in self.rooms))
        set_(self, "room_labels", tuple(str(s) for s in self.room_labels))
        set_(self, "resolution", float(self.resolution))
        set_(self, "width_px", int(self.width_px))
        set_(self, "height_px", int(self.height_px))
        set_(self, "wall_thickness", float(self.wall_thickness))

    # ---------------------------------------------------------------- construction

    @classmethod
    def fit(
        cls,
        walls: Any,
        rooms: Sequence[Any],
        resolution: float = S3D_RESOLUTION,
        margin_m: float = DEFAULT_MARGIN_M,
        **kwargs: Any,
    ) -> "Floorplan":
        """A floorplan whose raster covers the geometry plus ``margin_m`` right and below.

        The geometry is used as given (not shifted); give it a margin from the origin too.
        """
        pts = [np.asarray(walls, dtype=np.float64).reshape(-1, 2)]
        pts += [np.asarray(r, dtype=np.float64).reshape(-1, 2) for r in rooms]
        for key in ("doors", "windows"):
            if key in kwargs:
                pts.append(np.asarray(kwargs[key], dtype=np.float64).reshape(-1, 2))
        hi = np.concatenate(pts).max(axis=0) + margin_m
        w, h = (int(math.ceil(v / resolution - 1e-9)) for v in hi)
        return cls(walls=walls, rooms=tuple(rooms), resolution=resolution, width_px=w, height_px=h, **kwargs)

    @property
    def width_m(self) -> float:
        return self.width_px * self.resolution

    @property
    def height_m(self) -> float:
        return self.height_px * self.resolution

    def with_resolution(self, resolution: float) -> "Floorplan":
        """The same metric geometry on a raster of ``resolution`` m/px (same extent in metres)."""
        if not (math.isfinite(resolution) and resolution > 0):
            raise InputError(f"resolution must be a positive number, got {resolution}")
        w = int(math.ceil(self.width_m / resolution - 1e-9))
        h = int(math.ceil(self.height_m / resolution - 1e-9))
        return dataclasses.replace(self, resolution=resolution, width_px=w, height_px=h)

    def with_door_gaps(self, tol_m: float | None = None, on_covered: str = "error") -> "Floorplan":
        """Cut every wall that a door lies along, so that the door becomes a gap (S3D style).

        For plans drawn with continuous walls through the doorways; :func:`cut_door_gaps` says
        how. A wall lying entirely under a door raises :class:`InputError` unless
        ``on_covered="remove"`` (then it is removed; ``cut_door_gaps`` lists what changed).
        """
        return cut_door_gaps(self, tol_m, on_covered)[0]

    # ---------------------------------------------------------------- JSON

    def to_dict(self) -> dict:
        rooms = []
        for i, poly in enumerate(self.rooms):
            entry: dict[str, Any] = {"polygon": _round(poly)}
            if self.room_labels:
                entry["label"] = self.room_labels[i]
            rooms.append(entry)
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "resolution": self.resolution,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "wall_thickness": self.wall_thickness,
            "walls": _round(self.walls),
            "doors": _round(self.doors),
            "windows": _round(self.windows),
            "rooms": rooms,
        }

    @classmethod
    def from_dict(cls, d: Any, path: str | os.PathLike | None = None, validate: bool = True) -> "Floorplan":
        """Parse the JSON schema of the module docstring; :class:`InputError` on bad input."""
        p = None if path is None else os.fspath(path)
        if isinstance(d, dict) and isinstance(d.get("floorplan"), dict):
            d = d["floorplan"]
        if not isinstance(d, dict):
            raise InputError("a floorplan must be a JSON object", p)
        fmt = d.get("format", FORMAT_NAME)
        if fmt != FORMAT_NAME:
            raise InputError(f"unknown format {fmt!r} (expected {FORMAT_NAME!r})", p)
        version = d.get("version", FORMAT_VERSION)
        if version != FORMAT_VERSION:
            raise InputError(f"unsupported version {version!r} (this reader knows {FORMAT_VERSION})", p)
        for key in ("resolution", "walls", "rooms"):
            if key not in d:
                raise InputError(f"missing required key {key!r}", p)
        res = d["resolution"]
        if isinstance(res, bool) or not isinstance(res, (int, float)) or not (math.isfinite(res) and res > 0):
            raise InputError(f"resolution must be a positive number, got {res!r}", p)
        walls = _segments(d["walls"], "walls", p)
        doors = _segments(d.get("doors", []), "doors", p)
        windows = _segments(d.get("windows", []), "windows", p)
        if not isinstance(d["rooms"], list):
            raise InputError("rooms must be a list of {\"polygon\": [[x, y], ...]} objects", p)
        polys, labels = [], []
        for i, room in enumerate(d["rooms"]):
            poly = room.get("polygon") if isinstance(room, dict) else None
            try:
                arr = np.asarray(poly, dtype=np.float64)
            except (TypeError, ValueError):
                arr = np.zeros((0,))
            if arr.ndim != 2 or arr.shape[-1] != 2:
                raise InputError(f"room {i} needs a \"polygon\": [[x, y], ...]", p)
            polys.append(arr)
            labels.append(str(room.get("label", "")))
        limit_m = MAX_RASTER_PX * float(res)  # the largest raster's extent
        for kind, arr in (("walls", walls), ("doors", doors), ("windows", windows),
                          *((f"room {i}", poly) for i, poly in enumerate(polys))):
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{kind} has a non-finite coordinate (NaN or infinity)", p)
            if arr.size and np.abs(arr).max() > limit_m:
                raise InputError(f"{kind} has a coordinate of {np.abs(arr).max():.3g} m, beyond the largest raster "
                                 f"({MAX_RASTER_PX} px x {float(res):g} m/px = {limit_m:g} m)", p)
        thickness = d.get("wall_thickness", 0.0)
        if isinstance(thickness, bool) or not isinstance(thickness, (int, float)) or not thickness >= 0:
            raise InputError(f"wall_thickness must be a number >= 0, got {thickness!r}", p)
        kwargs = dict(doors=doors, windows=windows, room_labels=tuple(labels) if any(labels) else (),
                      wall_thickness=float(thickness))
        size = [d.get("width_px"), d.get("height_px")]
        if size == [None, None]:
            if walls.size == 0:
                raise InputError("no walls", p)
            fp = cls.fit(walls, polys, float(res), **kwargs)
        else:
            for key, v in zip(("width_px", "height_px"), size):
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise InputError(f"{key} must be a positive integer, got {v!r}", p)
            fp = cls(walls=walls, rooms=tuple(polys), resolution=float(res), width_px=size[0],
                     height_px=size[1], **kwargs)
        if validate:
            fp.validate(p)
        return fp

    @classmethod
    def from_json(cls, path: str | os.PathLike, validate: bool = True) -> "Floorplan":
        """Read (and by default validate) a floorplan JSON file."""
        try:
            with open(path, encoding="utf-8") as f:
                d = json.load(f)
        except OSError as e:
            raise InputError(f"cannot read floorplan: {e.strerror}", path) from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(f"not valid JSON ({e})", path) from None
        return cls.from_dict(d, path, validate)

    def to_json(self, path: str | os.PathLike, extra: dict | None = None) -> None:
        """Write the schema (plus ``extra`` top-level keys) atomically (temp file, rename)."""
        d = self.to_dict()
        if extra:
            d.update(extra)
        write_text_atomic(path, json.dumps(d, indent=1) + "\n")

    # ---------------------------------------------------------------- checks

    def validate(self, path: str | os.PathLike | None = None, config: "floorplan_check.CheckConfig | None" = None,
                 warn: bool = True) -> "Floorplan":
        """Raise :class:`InputError` (:class:`InputErrors` when there are several) naming every
        problem that :func:`cf2loc_jax.floorplan.check.find_problems` finds; log its warnings
        (rooms open to the outside) unless ``warn`` is false. Returns ``self`` when valid.
        ``config`` is a :class:`~cf2loc_jax.floorplan.check.CheckConfig` (default: its defaults,
        e.g. rooms of at least 1 m²)."""

        found = floorplan_check.find_problems(self, config or floorplan_check.CheckConfig())
        bad = [InputError(f.text(), path) for f in found if f.severity == floorplan_check.ERROR]
        if warn:
            for f in found:
                if f.severity != floorplan_check.ERROR:
                    log.warning("warning: %s%s", f"{os.fspath(path)}: " if path is not None else "", f.text())
        if len(bad) == 1:
            raise bad[0]
        if bad:
            raise InputErrors(bad)
        return self


def render_semantic(fp: Floorplan) -> np.ndarray:
    """SemRayLoc-style ``floorplan_semantic.png``: uint8 RGB ``[H, W, 3]``.

    Drawing order follows matplotlib's (all fills, then all outlines): footprint (rooms grown
    by the wall thickness) black; rooms white; door boxes red; window boxes blue; room outlines
    and walls black (``SEMANTIC_LINE_M``); door outlines red (``SEMANTIC_DOOR_LINE_M``); window
    outlines blue (``SEMANTIC_LINE_M``).
    """
    res = fp.resolution
    img = np.full((fp.height_px, fp.width_px, 3), 255, dtype=np.uint8)
    doors = opening_boxes(fp.doors, fp.wall_thickness)
    windows = opening_boxes(fp.windows, fp.wall_thickness)
    foot = np.zeros((fp.height_px, fp.width_px), dtype=np.uint8)
    _fill_polygons(foot, fp.rooms, res, 1)
    _fill_polygons(foot, doors, res, 1)
    grow = int(round(fp.wall_thickness / res))
    if grow > 0:
        foot = cv2.dilate(foot, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    img[foot > 0] = COLOR_WALL
    _fill_polygons(img, fp.rooms, res, COLOR_FREE)
    _fill_polygons(img, doors, res, COLOR_DOOR)
    _fill_polygons(img, windows, res, COLOR_WINDOW)
    outlines = [np.stack([r, np.roll(r, -1, axis=0)], axis=1) for r in fp.rooms]
    _draw_segments(img, np.concatenate(outlines + [fp.walls]), res, COLOR_WALL, SEMANTIC_LINE_M)
    for boxes, color, width in ((doors, COLOR_DOOR, SEMANTIC_DOOR_LINE_M), (windows, COLOR_WINDOW, SEMANTIC_LINE_M)):
        if boxes:
            edges = np.concatenate([np.stack([b, np.roll(b, -1, axis=0)], axis=1) for b in boxes])
            _draw_segments(img, edges, res, color, width)
    return img


def semantic_labels(rgb: np.ndarray) -> np.ndarray:
    """The official 5-class decoding of an RGB floorplan: uint8 ``[H, W]`` of
    free 0, wall 1, door 2, window 3, other 4 (REFERENCE.md §2 thresholds)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"expected an RGB image [H, W, 3], got shape {rgb.shape}")
    c = rgb.astype(np.int16)
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    mean = c.mean(axis=-1)
    door = (r > 120) & ((r - np.maximum(g, b)) > 50)
    window = (b > 120) & ((b - np.maximum(r, g)) > 50)
    wall = (mean < 120) & ~door & ~window
    free = (mean > 220) & ~door & ~window
    labels = np.full(rgb.shape[:2], LABEL_OTHER, dtype=np.uint8)
    labels[free] = LABEL_FREE
    labels[wall] = LABEL_WALL
    labels[door] = LABEL_DOOR
    labels[window] = LABEL_WINDOW
    return labels


def onehot(labels: np.ndarray) -> np.ndarray:
    """float32 ``[H, W, 5]`` one-hot of ``semantic_labels`` (channel order free, wall, door, window, other)."""
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() >= NUM_LABELS):
        raise ValueError(f"labels must lie in 0..{NUM_LABELS - 1}")
    return np.eye(NUM_LABELS, dtype=np.float32)[labels]


def read_floorplan_png(
    path: str | os.PathLike,
    mode: str = "gray",
    resolution: float | None = None,
    target_resolution: float | None = None,
) -> np.ndarray:
    """Read a raster floorplan: ``mode`` ``"gray"`` (uint8 ``[H, W]``, walls dark on 255, as
    ``cv2.IMREAD_GRAYSCALE`` like the official loader), ``"rgb"`` (uint8 ``[H, W, 3]``) or
    ``"labels"`` (:func:`semantic_labels` of the colours).

    With ``resolution`` (the file's m/px) and ``target_resolution`` the raster is resampled so
    that one pixel is ``target_resolution`` metres: area averaging for a gray map shrunk
    (a wall keeps every pixel it touches below 255), nearest otherwise.
    """
    if mode not in ("gray", "rgb", "labels"):
        raise ValueError(f"mode must be 'gray', 'rgb' or 'labels', got {mode!r}")
    if not os.path.isfile(path):
        raise InputError("floorplan image not found", path)
    flag = cv2.IMREAD_GRAYSCALE if mode == "gray" else cv2.IMREAD_COLOR
    img = cv2.imread(os.fspath(path), flag)
    if img is None or img.size == 0:
        raise InputError("cannot decode floorplan image", path)
    if mode != "gray":
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if (resolution is None) != (target_resolution is None):
        raise ValueError("give both resolution and target_resolution, or neither")
    if resolution is not None and target_resolution is not None:
        for name, v in (("resolution", resolution), ("target_resolution", target_resolution)):
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive number, got {v}", path)
        scale = resolution / target_resolution
        h, w = img.shape[:2]
        size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
        interp = cv2.INTER_AREA if (mode == "gray" and scale < 1) else cv2.INTER_NEAREST
        img = cv2.resize(img, size, interpolation=interp)
        if mode == "gray" and scale < 1:
            img = np.where(img < 255, np.minimum(img, 254), 255).astype(np.uint8)
    if mode == "labels":
        img = semantic_labels(img)
    return img


# --------------------------------------------------------------------------- refiner crops


def crop_side_px(resolution: float, size_m: float = CROP_SIZE_M) -> int:
    """Side of the raw crop in map pixels: ``max(1, round(size_m / resolution))`` (official)."""
    return max(1, int(round(size_m / resolution)))


def _crop(map_img, pose_px, resolution, size_m, out_size, nearest, border_value, oriented):
    img = np.asarray(map_img)
    x, y, theta = (float(v) for v in np.asarray(pose_px, dtype=np.float64).reshape(-1)[:3])
    c = crop_side_px(resolution, size_m)
    angle = math.degrees(theta) + 90.0 if oriented else 0.0
    # As the official code: pad by c px, rotate about the padded centre (folding the pad into
    # the affine map changes OpenCV's float rounding by a grey level in a few pixels).
    n_ch = 1 if img.ndim == 2 else img.shape[2]
    border = (float(border_value),) * min(n_ch, 4)
    padded = cv2.copyMakeBorder(img, c, c, c, c, cv2.BORDER_CONSTANT, value=border)
    centre = (x + c, y + c)
    m = cv2.getRotationMatrix2D(centre, angle, 1.0)
    m[0, 2] += c / 2.0 - centre[0]
    m[1, 2] += c / 2.0 - centre[1]
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    out = cv2.warpAffine(padded, m, (c, c), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    if img.ndim == 3 and out.ndim == 2:
        out = out[..., None]
    if c != out_size:
        out = cv2.resize(out, (out_size, out_size), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)
        if img.ndim == 3 and out.ndim == 2:
            out = out[..., None]
    return out


def crop_oriented(
    map_img: np.ndarray,
    pose_px: np.ndarray,
    resolution: float,
    size_m: float = CROP_SIZE_M,
    out_size: int = CROP_OUT_SIZE,
    nearest: bool = False,
    border_value: float = 255,
) -> np.ndarray:
    """The official refiner crop (``pose_local_refiner.crop_local_map_np``, oriented).

    Rotates the map by ``deg(theta) + 90`` about the pose (``cv2.getRotationMatrix2D``), cuts
    ``crop_side_px`` pixels so the heading points image-up and the pose's local ``+y`` (on-screen
    right) points image-right, then resizes to ``out_size`` (area; ``nearest=True`` for label
    maps, where the official code uses ``border_value=4``, "other"). Like the official code the
    pose is read in cv2's pixel-centre coordinates. Any channel count.
    """
    return _crop(map_img, pose_px, resolution, size_m, out_size, nearest, border_value, True)


def crop_axis_aligned(
    map_img: np.ndarray,
    pose_px: np.ndarray,
    resolution: float,
    size_m: float = CROP_SIZE_M,
    out_size: int = CROP_OUT_SIZE,
    nearest: bool = False,
    border_value: float = 255,
) -> np.ndarray:
    """The official axis-aligned ablation (``refiner_oriented_crop: false``): no rotation."""
    return _crop(map_img, pose_px, resolution, size_m, out_size, nearest, border_value, False)


def crop_pixel_from_local(
    local_m: np.ndarray,
    resolution: float,
    size_m: float = CROP_SIZE_M,
    out_size: int = CROP_OUT_SIZE,
    oriented: bool = True,
) -> np.ndarray:
    """Crop pixel ``[..., 2]`` (col, row; cv2 pixel-centre coordinates) of a point at ``local_m``.

    ``local_m`` ``[..., 2]`` is (forward, right) metres in the pose's frame for the oriented
    crop (geometry's local ``+x``, ``+y``), and (dx, dy) metres along the map axes for the
    axis-aligned crop.
    """
    local = np.asarray(local_m, dtype=np.float64)
    c = crop_side_px(resolution, size_m)
    if oriented:
        du, dv = local[..., 1], -local[..., 0]
    else:
        du, dv = local[..., 0], local[..., 1]
    s = out_size / c
    u = (c / 2.0 + du / resolution + 0.5) * s - 0.5
    v = (c / 2.0 + dv / resolution + 0.5) * s - 0.5
    return np.stack([u, v], axis=-1)


def local_from_crop_pixel(
    uv: np.ndarray,
    resolution: float,
    size_m: float = CROP_SIZE_M,
    out_size: int = CROP_OUT_SIZE,
    oriented: bool = True,
) -> np.ndarray:
    """Inverse of :func:`crop_pixel_from_local`."""
    uv = np.asarray(uv, dtype=np.float64)
    c = crop_side_px(resolution, size_m)
    s = out_size / c
    du = ((uv[..., 0] + 0.5) / s - 0.5 - c / 2.0) * resolution
    dv = ((uv[..., 1] + 0.5) / s - 0.5 - c / 2.0) * resolution
    if oriented:
        return np.stack([-dv, du], axis=-1)
    return np.stack([du, dv], axis=-1)


def crop_grid_local_m(n: int, size_m: float = CROP_SIZE_M) -> np.ndarray:
    """Local metres ``[n * n, 2]`` (forward, right) of the centres of an ``n x n`` grid over the
    oriented crop, row-major: the official dense refiner's token coordinates
    (``build_dense_coordinates`` + ``coordinates_to_local_m``). They place the pose at the grid's
    centre; the cv2 crop puts it half a raw pixel right of and below that (0.01 m at 0.02 m/px).
    """
    g = (np.arange(n, dtype=np.float64) + 0.5) / n * 2.0 - 1.0
    gy, gx = np.meshgrid(g, g, indexing="ij")
    return np.stack([-gy.ravel(), gx.ravel()], axis=-1) * (size_m / 2.0)


# --------------------------------------------------------------------------- free space of a scene

SCENE_PLAN_FILES = ("floorplan.json", "scene.json")  # a scene folder's vector plan, when it has one
FREE_SPACE_ROOMS = "rooms of the floorplan JSON"
FREE_SPACE_FLOOD = "flood fill of the raster from the true poses (no floorplan JSON)"


def scene_plan_path(scene_dir: str | os.PathLike) -> str | None:
    """The floorplan JSON of a scene folder (``SCENE_PLAN_FILES``, first found), or ``None``."""
    for name in SCENE_PLAN_FILES:
        path = os.path.join(scene_dir, name)
        if os.path.isfile(path):
            return path
    return None


def flood_free_space(gray: np.ndarray, true_px: np.ndarray) -> np.ndarray:
    """bool ``[H, W]``: the white 4-connected regions of a gray map that hold a true position
    (all white pixels when none does). Leaks wherever the walls have a hole."""
    _, comp = cv2.connectedComponents((gray == 255).astype(np.uint8), connectivity=4)
    r = np.clip(true_px[:, 1].astype(int), 0, gray.shape[0] - 1)
    c = np.clip(true_px[:, 0].astype(int), 0, gray.shape[1] - 1)
    labels = sorted({int(v) for v in comp[r, c] if v > 0})
    return np.isin(comp, labels) if labels else gray == 255


DOOR_PASSAGE_MARGIN_M = 0.05  # a door's passage reaches this far beyond each face of its wall


def room_free_space(fp: Floorplan, gray: np.ndarray) -> np.ndarray:
    """bool ``[H, W]`` where a camera inside the home may stand: the white 4-connected regions
    of the plan's gray map ``gray`` that hold a pixel of its rooms, kept to the rooms and the
    door passages between them (each door's box, ``DOOR_PASSAGE_MARGIN_M`` beyond the wall's
    faces). Neither the closed strips inside thick walls nor the outside of the house, which
    the white map reaches through an entrance left open in the outer wall (apartments)."""
    h, w = gray.shape[:2]
    rooms = polygon_mask(fp.rooms, fp.resolution, h, w)
    passages = polygon_mask(opening_boxes(fp.doors, fp.wall_thickness + 2 * DOOR_PASSAGE_MARGIN_M), fp.resolution, h, w)
    _, comp = cv2.connectedComponents((gray == 255).astype(np.uint8), connectivity=4)
    labels = np.unique(comp[rooms & (comp > 0)])
    return np.isin(comp, labels) & (rooms | passages)


def camera_free_space(gray: np.ndarray, resolution: float, true_px: np.ndarray,
                      plan_path: str | None = None) -> tuple[np.ndarray, str]:
    """bool ``[H, W]`` free space a camera may stand in on a dataset map, and where it came from.

    With ``plan_path`` (a floorplan JSON of this map): the pixels inside its rooms that are not
    wall (:data:`FREE_SPACE_ROOMS`), independent of how the walls close. Without one (raster-only
    datasets: Structured3D, ZInD) :func:`flood_free_space` of the gray map
    (:data:`FREE_SPACE_FLOOD`), which grows past any hole in the walls.
    """
    h, w = gray.shape[:2]
    if plan_path is not None:
        fp = Floorplan.from_json(plan_path, validate=False)
        fp = fp.with_resolution(resolution) if not math.isclose(fp.resolution, resolution) else fp
        if (fp.height_px, fp.width_px) != (h, w):
            raise InputError(f"the floorplan is {fp.width_px} x {fp.height_px} px at {resolution} m/px, "
                             f"its map {w} x {h} px", plan_path)
        rooms = [r for r in fp.rooms if r.ndim == 2 and len(r) >= 3 and np.all(np.isfinite(r))]
        return polygon_mask(rooms, resolution, h, w) & (gray == 255), FREE_SPACE_ROOMS
    return flood_free_space(gray, true_px), FREE_SPACE_FLOOD
