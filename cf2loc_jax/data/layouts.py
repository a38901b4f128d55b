"""Dataset layouts on disk and the lazy frame index that reads any of them.

Four layouts, as the official loader's ``DisCo_model/disco_dataset.py::_scene_format`` reads
them (checked against F3Loc, SemRayLoc and the official ``scripts/prepare_zind.py``):

========== ============== ===== ====================== ====== ====== ========= ===== ============ ====
layout     pose file      rgb   map file               m/px   unit   origin    theta depth file   rays
========== ============== ===== ====================== ====== ====== ========= ===== ============ ====
s3d        poses_map.txt  imgs  map.png                0.02   px     -         +1    depth40.txt  +1
gibson     poses.txt      rgb   map.png                0.01   m      centre    +1    depth40.txt  +1
zind       poses_map.txt  rgb   map.png                0.01   px     -         +1    depth40.txt  +1
semrayloc  poses.txt      rgb   floorplan_semantic.png 0.01   m      top-left  -1    depth.txt    -1
========== ============== ===== ====================== ====== ====== ========= ===== ============ ====

Every layout is converted at load time into the internal convention (REFERENCE.md §1):
``(x_px, y_px, theta)`` in the full-resolution map's pixel frame, ``theta`` in ``[0, 2*pi)``.
Metre poses become ``x / res`` (plus ``W/2``, ``H/2`` for a centre origin, F3Loc's Gibson
``x / 0.01 + w / 2``); ``theta`` becomes ``(sign * theta) mod 2*pi``.

Further facts the table cannot hold:

* Images: ``.png``/``.jpg``/``.jpeg`` files of the rgb folder sorted by integer stem, with
  ``major-minor`` stems (ZInD ``00003-2.jpg``, F3Loc Gibson ``00003-2.png``) sorted as
  ``(major, minor)`` -- the official ``_sort_key``. S3D names are ``0.png`` (F3Loc's
  ``gather_data_s3d.py``) or ``000.png`` (its README); both sort the same.
* Semantic colour maps (SemRayLoc's ``floorplan_semantic.png``: walls black, doors red, windows
  blue, free white) come with ``semrayloc`` (it *is* the map) and, when present in the scene
  folder, with ``zind`` (the official SemRayLoc-based prepare copies it there) and ``s3d`` (our
  synthetic world writes it; F3Loc's real S3D has none). It must have the map's size.
* Semantic rays: one class per depth ray, returned as :mod:`cf2loc_jax.floorplan` label ids
  (1 wall, 2 door, 3 window, 4 other). ``semrayloc`` requires ``semantic.txt`` (SemRayLoc's
  ``ObjectType`` codes 0 wall, 1 window, 2 door, 3 unknown, translated); ``s3d`` reads
  ``semantic40.txt`` (label ids, written by our synthetic world) when present.
* Ray handedness (``Layout.ray_sign``): depth column ``j`` (image left to right) looks along
  ``theta + ray_sign * rays.column_angles()[j]`` in the pixel frame. F3Loc casts S3D/Gibson
  rays with ``(cos, sin)`` in ``(col, row)``, so column 0 is at ``theta + fov/2`` (+1); the
  official ZInD prepare does the same (+1). SemRayLoc casts ``(cos, -sin)`` with its own
  (un-negated) theta, which in the pixel frame puts column 0 at ``theta - fov/2`` (-1): its
  maps have ``y`` flipped (``vy = -y / res - bbox``), F3Loc's do not. Depth values are passed
  through unchanged.
* ``split.yaml``: a mapping ``split -> [scene, ...]``; whitespace inside names is dropped,
  duplicates and scenes shared by two splits are refused, and so are listed scenes whose folder
  is missing (an evaluation would silently cover less than its split says) unless the caller
  asks to skip them (``skip_missing``; ``config.dataset.skip_missing_scenes``), as the official
  loader does: the released S3D split lists unavailable training scenes. SemRayLoc keeps its
  split outside the data folder (``datasets_semrayloc/split.yaml``): pass ``split_file``.

Where REFERENCE.md §2 and the sources differ: SemRayLoc's depth file is ``depth.txt`` (the
official SemRayLoc config sets ``depth_file: depth.txt``), not ``depth40.txt``; its S3D scenes
are named ``scene_<int>`` without zero padding; and F3Loc's own S3D loader reads ``rgb/``
while the official code (and F3Loc's process README) use ``imgs/`` -- we follow the official.

A :class:`FrameDataset` reads the text files of its scenes eagerly (as the official loader
does) and decodes images and maps only on access, so ``len`` and random access by index are
cheap: what grain's ``MapDataset`` needs.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import warnings as warnings_lib
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import yaml
from PIL import Image

from cf2loc_jax.core import validate
from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.floorplan.geometry import render_gray
from cf2loc_jax.core.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
TWO_PI = 2.0 * math.pi
MISSING_SHOWN = 5  # scene folders a missing-folders line names (then "...")


@dataclasses.dataclass(frozen=True)
class Layout:
    """How one dataset layout stores a scene (see the module table)."""

    name: str
    pose_file: str
    rgb_dir: str
    map_file: str
    resolution: float  # m/px of the map
    pose_in_metres: bool
    origin: str  # "center" or "top_left"; only used for metre poses
    theta_sign: float
    depth_file: str
    semantic_map_file: str | None  # read when present in the scene folder
    semantic_ray_file: str | None
    semantic_rays_required: bool  # else read when present
    semantic_ray_labels: tuple[int, ...] | None  # file code -> floorplan label id (None: same)
    ray_sign: int

    def poses_to_internal(self, raw: np.ndarray, wh: tuple[int, int], resolution: float) -> np.ndarray:
        """Layout poses ``[N, >=3]`` -> internal ``(x_px, y_px, theta)`` float64 ``[N, 3]``."""
        p = np.array(raw[:, :3], dtype=np.float64)
        if self.pose_in_metres:
            p[:, :2] /= resolution
            if self.origin == "center":
                p[:, 0] += wh[0] / 2.0
                p[:, 1] += wh[1] / 2.0
        p[:, 2] = np.mod(self.theta_sign * p[:, 2], TWO_PI)
        return p

    def ray_labels_to_internal(self, codes: np.ndarray) -> np.ndarray:
        """Semantic ray codes of the file -> :mod:`cf2loc_jax.floorplan` label ids."""
        codes = codes.astype(np.int64)
        if self.semantic_ray_labels is None:
            return codes.astype(np.int32)
        return np.asarray(self.semantic_ray_labels, np.int32)[codes]

    def ray_labels_from_internal(self, labels: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`ray_labels_to_internal` (what a writer of this layout stores)."""
        labels = np.asarray(labels, np.int64)
        if self.semantic_ray_labels is None:
            return labels
        inverse = {lab: code for code, lab in enumerate(self.semantic_ray_labels)}
        bad = sorted(set(labels.ravel().tolist()) - set(inverse))
        if bad:
            raise ValueError(f"layout {self.name} stores no ray label {bad}")
        return np.vectorize(inverse.__getitem__)(labels)

    def poses_from_internal(self, poses: np.ndarray, wh: tuple[int, int], resolution: float) -> np.ndarray:
        """Inverse of :meth:`poses_to_internal` (what a writer of this layout stores)."""
        p = np.array(poses[:, :3], dtype=np.float64)
        if self.pose_in_metres:
            if self.origin == "center":
                p[:, 0] -= wh[0] / 2.0
                p[:, 1] -= wh[1] / 2.0
            p[:, :2] *= resolution
        p[:, 2] = np.mod(self.theta_sign * p[:, 2], TWO_PI)
        return p


# SemRayLoc's ObjectType (0 wall, 1 window, 2 door, 3 unknown) as floorplan label ids.
SEMRAYLOC_RAY_LABELS = (floorplan.LABEL_WALL, floorplan.LABEL_WINDOW, floorplan.LABEL_DOOR, floorplan.LABEL_OTHER)

LAYOUTS: dict[str, Layout] = {
    "s3d": Layout("s3d", "poses_map.txt", "imgs", "map.png", 0.02, False, "top_left", 1.0,
                  "depth40.txt", "floorplan_semantic.png", "semantic40.txt", False, None, 1),
    "gibson": Layout("gibson", "poses.txt", "rgb", "map.png", 0.01, True, "center", 1.0,
                     "depth40.txt", None, None, False, None, 1),
    "zind": Layout("zind", "poses_map.txt", "rgb", "map.png", 0.01, False, "top_left", 1.0,
                   "depth40.txt", "floorplan_semantic.png", None, False, None, 1),
    "semrayloc": Layout("semrayloc", "poses.txt", "rgb", "floorplan_semantic.png", 0.01, True, "top_left",
                        -1.0, "depth.txt", "floorplan_semantic.png", "semantic.txt", True, SEMRAYLOC_RAY_LABELS, -1),
}


def get_layout(name: str) -> Layout:
    """The layout called ``name``, or an :class:`InputError` listing the known ones."""
    try:
        return LAYOUTS[name]
    except KeyError:
        raise InputError(f"unknown layout {name!r}; expected one of {', '.join(LAYOUTS)}") from None


# --------------------------------------------------------------------------- problems


@dataclasses.dataclass(frozen=True)
class Problem:
    """One integrity finding: which scene, which file (and line), what is wrong."""

    scene: str
    path: str
    message: str
    line: int | None = None

    def to_error(self) -> InputError:
        where = f"line {self.line}: " if self.line is not None else ""
        return InputError(where + self.message, self.path)


# --------------------------------------------------------------------------- splits


def read_splits(path: str | os.PathLike) -> dict[str, list[str]]:
    """``split.yaml`` -> ``{split: [scene, ...]}`` with the official validation."""
    path = Path(path)
    if not path.is_file():
        raise InputError("split file not found (each dataset root needs a split.yaml)", path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise InputError(f"not valid YAML ({type(e).__name__})", path) from None
    if not isinstance(data, dict):
        raise InputError("must be a mapping of split name to a list of scene names", path)
    splits: dict[str, list[str]] = {}
    for name, scenes in data.items():
        if not isinstance(scenes, list):
            raise InputError(f"split {name!r} must be a list of scene names", path)
        names = ["".join(str(s).split()) for s in scenes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise InputError(f"split {name!r} lists scenes twice: {', '.join(dup[:5])}", path)
        splits[str(name)] = names
    keys = list(splits)
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            both = sorted(set(splits[a]) & set(splits[b]))
            if both:
                raise InputError(f"scenes in both {a!r} and {b!r}: {', '.join(both[:5])}", path)
    return splits


# --------------------------------------------------------------------------- text tables


def read_table(path: Path, scene: str, min_cols: int, what: str) -> tuple[np.ndarray, list[int], list[Problem]]:
    """Whitespace-separated numbers per line -> ``[N, C]`` float64, their line numbers, problems.

    Blank lines are skipped (as the official loader does). A line with fewer than ``min_cols``
    numbers, or fewer than the first line, is truncated; a line that does not parse or holds
    NaN/inf is bad. Bad lines are left out of the array.
    """
    problems: list[Problem] = []
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return np.zeros((0, min_cols)), [], [Problem(scene, str(path), f"{what} file missing")]
    except (OSError, UnicodeDecodeError) as e:
        return np.zeros((0, min_cols)), [], [Problem(scene, str(path), f"{what} file unreadable ({e})")]
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    width: int | None = None
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            problems.append(Problem(scene, str(path), f"not a list of numbers: {line.strip()[:40]!r}", number))
            continue
        need = max(min_cols, width or 0)
        if len(values) < need:
            problems.append(Problem(scene, str(path), f"truncated {what} line ({len(values)} values, expected {need})", number))
            continue
        if not all(math.isfinite(v) for v in values):
            problems.append(Problem(scene, str(path), f"NaN or infinite value in {what} line", number))
            continue
        width = width or len(values)
        rows.append(values[:width])
        line_numbers.append(number)
    array = np.array(rows, dtype=np.float64).reshape(len(rows), width or min_cols)
    return array, line_numbers, problems


# --------------------------------------------------------------------------- images


def image_sort_key(path: Path) -> tuple[int, int]:
    """The official ``_sort_key``: integer stem, or ``(major, minor)`` for ``major-minor``."""
    stem = path.stem
    major, _, minor = stem.partition("-")
    return int(major), int(minor) if minor else 0


def list_images(rgb_dir: Path, scene: str) -> tuple[list[Path], list[Problem]]:
    """Images of a scene in the official order, and the problems of the folder."""
    if not rgb_dir.is_dir():
        return [], [Problem(scene, str(rgb_dir), "image folder missing")]
    problems: list[Problem] = []
    keyed: dict[tuple[int, int], Path] = {}
    for p in sorted(rgb_dir.iterdir()):
        if not (p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES):
            continue
        try:
            key = image_sort_key(p)
        except ValueError:
            problems.append(Problem(scene, str(p), "image name is not an integer (or major-minor) stem"))
            continue
        if key in keyed:
            problems.append(Problem(scene, str(p), f"same frame number as {keyed[key].name}"))
            continue
        keyed[key] = p
    if not keyed and not problems:
        problems.append(Problem(scene, str(rgb_dir), "no images (.png/.jpg/.jpeg)"))
    return [keyed[k] for k in sorted(keyed)], problems


MIN_IMAGE_SIDE_PX = 8  # a photo smaller than this on a side holds no view to localize (synthetic: >= 8)
GRAY_MODES = ("1", "L", "LA", "La", "I;16", "I;16L", "I;16B", "I;16N", "I", "F")
SIXTEEN_BIT_MAX = 65535.0


def _pixels(im: Image.Image, gray: bool) -> np.ndarray:
    """uint8 pixels of a decoded image: ``[H, W]`` if ``gray`` else ``[H, W, 3]`` RGB.

    16-bit (and 32-bit integer) gray is scaled from 0..65535, not clipped (PIL's ``convert``
    would make every value above 255 white); float images are read as 0..1 when they lie in
    it; transparency is composited onto white (a transparent map background is free space).
    """
    mode = im.mode
    if mode.startswith("I") or mode == "F":
        a = np.asarray(im, dtype=np.float64)
        finite = a[np.isfinite(a)]
        top = finite.max() if finite.size else 0.0
        scale = 255.0 / SIXTEEN_BIT_MAX if mode.startswith("I") else (255.0 if top <= 1.0 else 1.0)
        g = np.rint(np.clip(np.nan_to_num(a) * scale, 0, 255)).astype(np.uint8)
        return g if gray else np.repeat(g[..., None], 3, axis=-1)
    if mode in ("RGBA", "LA", "PA", "RGBa", "La") or "transparency" in im.info:
        rgba = im.convert("RGBA")
        im = Image.alpha_composite(Image.new("RGBA", rgba.size, (255, 255, 255, 255)), rgba)
    return np.asarray(im.convert("L" if gray else "RGB"), dtype=np.uint8)


def _decode_photo(path: str | os.PathLike, pixels: Callable[[Image.Image], Any]) -> Any:
    """``pixels(image)`` of a decoded photo; photos under ``MIN_IMAGE_SIDE_PX`` on a side are refused."""
    try:
        with Image.open(path) as im:
            im.load()
            if min(im.size) < MIN_IMAGE_SIDE_PX:
                raise InputError(f"image is {im.size[0]}x{im.size[1]} px; a photo needs at least "
                                 f"{MIN_IMAGE_SIDE_PX} px on each side", path)
            return pixels(im)
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, ValueError, Image.DecompressionBombError, SyntaxError) as e:
        raise InputError(f"cannot decode image ({e})", path) from None


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Decode a photo to uint8 RGB ``[H, W, 3]`` as stored (PIL ``convert("RGB")``, as official;
    16-bit scaled, transparency on white); photos under ``MIN_IMAGE_SIDE_PX`` on a side are refused."""
    return _decode_photo(path, lambda im: _pixels(im, gray=False))


EXIF_ORIENTATION = 0x0112  # IFD0: how the stored pixels must be turned to be shown (1..8)
EXIF_IFD = 0x8769  # IFD0's pointer to the Exif sub-IFD
EXIF_FOCAL_35MM = 0xA405  # Exif IFD: FocalLengthIn35mmFilm (mm; 0 = unknown)
FOCAL_35MM_RANGE = (8.0, 1200.0)  # mm: a fisheye to a long telephoto; outside it the tag is junk

# EXIF orientation -> the turn that shows the stored pixels upright (TIFF 6.0 / EXIF 2.32).
_ORIENT: dict[int, Callable[[np.ndarray], np.ndarray]] = {
    1: lambda a: a,
    2: lambda a: a[:, ::-1],
    3: lambda a: a[::-1, ::-1],
    4: lambda a: a[::-1],
    5: lambda a: a.transpose(1, 0, 2),
    6: lambda a: np.rot90(a, -1),
    7: lambda a: np.rot90(a, -1)[::-1],
    8: lambda a: np.rot90(a, 1),
}


@dataclasses.dataclass(frozen=True)
class Photo:
    """A user's photo as shown: pixels with the EXIF orientation applied, the EXIF 35 mm-equivalent
    focal length when present and plausible, and the warnings about EXIF that was not."""

    rgb: np.ndarray  # uint8 [H, W, 3]
    orientation: int  # the EXIF orientation that was applied (1: none)
    focal_35mm: float | None
    warnings: tuple[str, ...]


def _exif_fields(im: Image.Image) -> tuple[int, float | None, list[str]]:
    """``(orientation, focal_35mm, warnings)`` from the image's raw EXIF (Pillow's TIFF reader:
    both byte orders)."""
    warnings: list[str] = []
    try:
        with warnings_lib.catch_warnings(record=True) as caught:  # Pillow warns of damage it skips
            warnings_lib.simplefilter("always")
            exif = Image.Exif()
            exif.load(im.info.get("exif", b""))  # parsed here, so that its warnings are caught here
            raw_orient = exif.get(EXIF_ORIENTATION, 1)
            raw_focal = exif.get_ifd(EXIF_IFD).get(EXIF_FOCAL_35MM)
    except Exception as e:  # noqa: BLE001  Pillow raises many kinds on a damaged APP1 segment
        return 1, None, [f"unreadable EXIF ({type(e).__name__}: {e}); read as if it had none"]
    if caught:
        return 1, None, [f"unreadable EXIF ({str(caught[0].message).strip()}); read as if it had none"]
    orientation = raw_orient if isinstance(raw_orient, int) and raw_orient in _ORIENT else 1
    if orientation != raw_orient:
        warnings.append(f"EXIF orientation {raw_orient!r} is not one of 1..8; the photo is read as stored")
    focal = None
    if raw_focal is not None:
        try:
            value = float(raw_focal[0] if isinstance(raw_focal, tuple) else raw_focal)
        except (TypeError, ValueError, IndexError):
            value = math.nan
        lo, hi = FOCAL_35MM_RANGE
        if lo <= value <= hi:
            focal = value
        elif value != 0:  # 0 means unknown (EXIF 2.32)
            warnings.append(f"EXIF 35 mm-equivalent focal length {raw_focal!r} is outside {lo:g}..{hi:g} mm; ignored")
    return orientation, focal, warnings


def _upright(im: Image.Image) -> Photo:
    orientation, focal, warnings = _exif_fields(im)
    rgb = np.ascontiguousarray(_ORIENT[orientation](_pixels(im, gray=False)))
    return Photo(rgb, orientation, focal, tuple(warnings))


def read_photo(path: str | os.PathLike) -> Photo:
    """Decode a user's photo (:func:`read_rgb`'s rules) upright, with its EXIF camera facts.
    Datasets are read with :func:`read_rgb` (as stored, as the official loader does)."""
    with warnings_lib.catch_warnings():  # Pillow's own EXIF warnings at open: _exif_fields says them in one line
        warnings_lib.simplefilter("ignore", UserWarning)
        return _decode_photo(path, _upright)


def read_map_file(path: str | os.PathLike) -> np.ndarray:
    """Decode a floorplan: uint8 ``[H, W]`` for single-channel files, ``[H, W, 3]`` RGB else
    (16-bit scaled, transparency composited onto white); a floorplan JSON
    (docs/floorplan_schema.md) is rendered as its ``map.png`` at its own resolution."""
    if os.fspath(path).lower().endswith(".json"):
        return render_gray(floorplan.Floorplan.from_json(path))
    try:
        with Image.open(path) as im:
            im.load()
            return _pixels(im, gray=im.mode in GRAY_MODES)
    except FileNotFoundError:
        raise InputError("floorplan not found", path) from None
    except (OSError, ValueError, Image.DecompressionBombError, SyntaxError) as e:
        raise InputError(f"cannot decode floorplan ({e})", path) from None


def gray_of(map_img: np.ndarray) -> np.ndarray:
    """uint8 ``[H, W]``: a single-channel map as is, a colour map's rounded channel mean.

    The mean is what the official ``rgb`` representation feeds the gray encoder.
    """
    if map_img.ndim == 2:
        return map_img
    return np.rint(map_img.astype(np.float32).mean(axis=-1)).astype(np.uint8)


def image_size(path: Path) -> tuple[int, int]:
    """``(W, H)`` from the file header (no pixel decoding)."""
    try:
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except (OSError, ValueError, Image.DecompressionBombError, SyntaxError) as e:
        raise InputError(f"not a readable image ({e})", path) from None


# --------------------------------------------------------------------------- scenes


@dataclasses.dataclass(frozen=True)
class Scene:
    """One scene's index: files, poses in the internal convention, ray tables; no pixels."""

    name: str
    dir: str
    layout: Layout
    resolution: float
    map_path: str
    map_wh: tuple[int, int]
    semantic_path: str | None
    image_paths: tuple[str, ...]
    poses: np.ndarray  # float64 [N, 3] internal
    depth: np.ndarray  # float32 [N, D]
    semantic_rays: np.ndarray | None  # int32 [N, D] floorplan label ids
    pose_lines: tuple[int, ...]  # line number of each pose in the pose file

    def __len__(self) -> int:
        return len(self.image_paths)


def scan_scene(root: Path, name: str, layout: Layout, resolution: float | None = None) -> tuple[Scene | None, list[Problem]]:
    """Index one scene folder; ``None`` (with the reasons) when it cannot be used."""
    d = root / name
    res = float(resolution if resolution is not None else layout.resolution)
    problems: list[Problem] = []
    map_path = d / layout.map_file
    wh: tuple[int, int] | None = None
    if not map_path.is_file():
        problems.append(Problem(name, str(map_path), "map file missing"))
    else:
        try:
            wh = image_size(map_path)
        except InputError as e:
            problems.append(Problem(name, str(map_path), e.message))
    semantic_path: Path | None = None
    if layout.semantic_map_file is not None and (d / layout.semantic_map_file).is_file():
        semantic_path = d / layout.semantic_map_file
        if semantic_path != map_path and wh is not None:
            try:
                swh = image_size(semantic_path)
                if swh != wh:
                    problems.append(Problem(name, str(semantic_path),
                                            f"semantic map is {swh[0]}x{swh[1]} px, {layout.map_file} is {wh[0]}x{wh[1]}"))
            except InputError as e:
                problems.append(Problem(name, str(semantic_path), e.message))
    images, image_problems = list_images(d / layout.rgb_dir, name)
    problems += image_problems
    raw_poses, pose_lines, pose_problems = read_table(d / layout.pose_file, name, 3, "pose")
    problems += pose_problems
    depth, _, depth_problems = read_table(d / layout.depth_file, name, 1, "depth")
    problems += depth_problems
    sem_rays = None
    counts = {"images": len(images), "poses": len(raw_poses), "depth rows": len(depth)}
    ray_path = d / layout.semantic_ray_file if layout.semantic_ray_file else None
    if ray_path is not None and (layout.semantic_rays_required or ray_path.is_file()):
        sem_rays, ray_lines, sem_problems = read_table(ray_path, name, 1, "semantic ray")
        problems += sem_problems
        counts["semantic ray rows"] = len(sem_rays)
        n_codes = len(layout.semantic_ray_labels) if layout.semantic_ray_labels else floorplan.NUM_LABELS
        for row, line in zip(sem_rays, ray_lines):
            if not np.all((row == np.round(row)) & (row >= 0) & (row < n_codes)):
                problems.append(Problem(name, str(ray_path), f"semantic ray classes must be integers 0..{n_codes - 1}", line))
                break
    if not problems and len(set(counts.values())) != 1:
        summary = ", ".join(f"{k}={v}" for k, v in counts.items())
        problems.append(Problem(name, str(d), f"mismatched sample counts: {summary}"))
    if problems or wh is None:
        return None, problems
    scene = Scene(
        name=name,
        dir=str(d),
        layout=layout,
        resolution=res,
        map_path=str(map_path),
        map_wh=wh,
        semantic_path=None if semantic_path is None else str(semantic_path),
        image_paths=tuple(str(p) for p in images),
        poses=layout.poses_to_internal(raw_poses, wh, res),
        depth=depth.astype(np.float32),
        semantic_rays=None if sem_rays is None else layout.ray_labels_to_internal(sem_rays),
        pose_lines=tuple(pose_lines),
    )
    return scene, []


WALL_GRAY_BELOW = 128  # official prepare_zind ray cast: a pixel < 128 is a wall


def pose_problems(scene: Scene, map_gray: np.ndarray | None, labels: np.ndarray | None,
                  colour_map: bool) -> list[Problem]:
    """Poses outside the map, or on a wall pixel (gray < 128; the wall class for colour maps).
    With ``map_gray`` None only the map size (from the file header) is checked. A scene without
    pose lines (a user's sequence without ground truth, :mod:`cf2loc_jax.data.sequences`) has none."""
    w, h = scene.map_wh if map_gray is None else map_gray.shape[::-1]
    pose_path = str(Path(scene.dir) / scene.layout.pose_file)
    found = []
    for (x, y, _), line in zip(scene.poses, scene.pose_lines):
        if not (0.0 <= x < w and 0.0 <= y < h):
            found.append(Problem(scene.name, pose_path, f"pose ({x:.1f}, {y:.1f}) px outside the {w}x{h} px map", line))
            continue
        if map_gray is None:
            continue
        r, c = int(math.floor(y)), int(math.floor(x))
        if colour_map and labels is not None:
            on_wall = labels[r, c] == floorplan.LABEL_WALL
        else:
            on_wall = map_gray[r, c] < WALL_GRAY_BELOW
        if on_wall:
            found.append(Problem(scene.name, pose_path, f"pose ({x:.1f}, {y:.1f}) px lies on a wall pixel", line))
    return found


def scan_split(
    root: str | os.PathLike,
    layout: Layout,
    split: str,
    split_file: str | os.PathLike | None = None,
    resolution: float | None = None,
    progress: Callable[[Iterable[str]], Iterable[str]] | None = None,
    scan: Callable[..., tuple[Any, list[Problem]]] | None = None,
) -> tuple[list[Any], list[str], list[Problem]]:
    """Scan every scene of ``split``: usable scenes, listed scenes without a folder, problems.
    ``scan(root, name, layout, resolution)`` reads one folder (default :func:`scan_scene`; the
    sequence reader passes its own)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset root is not a folder", root)
    if resolution is not None:
        validate.positive(resolution, "resolution")
    split_path = Path(split_file) if split_file is not None else root / "split.yaml"
    splits = read_splits(split_path)
    if split not in splits:
        raise InputError(f"split {split!r} not defined (it has {', '.join(splits) or 'none'})", split_path)
    names = splits[split]
    scenes: list[Any] = []
    missing: list[str] = []
    problems: list[Problem] = []
    for name in progress(names) if progress else names:
        if not (root / name).is_dir():
            missing.append(name)
            continue
        scene, found = (scan or scan_scene)(root, name, layout, resolution)
        problems += found
        if scene is not None:
            scenes.append(scene)
    return scenes, missing, problems


# --------------------------------------------------------------------------- samples


@dataclasses.dataclass(frozen=True)
class Sample:
    """One frame in the internal convention (REFERENCE.md §1)."""

    image: np.ndarray  # uint8 [H, W, 3] RGB
    pose: np.ndarray  # float64 [3] (x_px, y_px, theta), theta in [0, 2*pi)
    map_gray: np.ndarray  # uint8 [Hm, Wm], walls dark on 255
    semantic: np.ndarray | None  # uint8 [Hm, Wm, 3] RGB colour map, when the layout has one
    labels: np.ndarray | None  # uint8 [Hm, Wm] official 5 classes of ``semantic``
    resolution: float  # m/px of the map
    depth: np.ndarray  # float32 [D] metres, column 0 = image left
    ray_sign: int  # column j looks along theta + ray_sign * rays.column_angles()[j]
    semantic_rays: np.ndarray | None  # int32 [D] floorplan label id of what each ray hits
    scene: str
    frame: int  # index in the scene's sorted image list
    image_path: str


class FrameDataset:
    """All frames of one split of one dataset, indexed lazily (random access by index).

    ``maps(scene_index, kind)`` decodes a scene's map once per process and keeps the last
    ``map_cache_size`` scenes; the cache is not pickled (grain copies the dataset into its
    worker processes). With ``check_poses``, the first decoding of a scene's map checks its
    poses against it (:func:`pose_problems`, the rule of ``data.check``): a pose on a wall is
    an InputError naming the scene, file and line, when the scene is first used -- checking at
    open time would decode every map of the split before the first step.
    """

    def __init__(self, root: str | os.PathLike, layout: Layout, split: str, scenes: Sequence[Scene],
                 map_cache_size: int = 8, check_poses: bool = True):
        if not scenes:
            raise InputError(f"split {split!r} has no usable scene", root)
        self.root = str(root)
        self.layout = layout
        self.split = split
        self.scenes = tuple(scenes)
        sizes = np.array([len(s) for s in self.scenes], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(sizes)])
        self.map_cache_size = int(map_cache_size)
        self.check_poses = check_poses
        self._cache: collections.OrderedDict = collections.OrderedDict()

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_cache"] = collections.OrderedDict()
        return state

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """Global frame index -> ``(scene index, frame index in that scene)``."""
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range 0..{len(self) - 1}")
        s = int(np.searchsorted(self._starts, index, side="right")) - 1
        return s, index - int(self._starts[s])

    def pose(self, index: int) -> np.ndarray:
        s, f = self.locate(index)
        return self.scenes[s].poses[f]

    def read_image(self, index: int) -> np.ndarray:
        s, f = self.locate(index)
        return read_rgb(self.scenes[s].image_paths[f])

    def maps(self, scene_index: int, kind: str) -> np.ndarray | None:
        """A scene's map: ``"file"`` (the layout's map file as decoded: [H, W] or [H, W, 3]),
        ``"gray"`` ([H, W]), ``"semantic"`` (RGB colour map or ``None``), ``"labels"``
        (:func:`cf2loc_jax.floorplan.plan.semantic_labels` of the colour map, or ``None``)."""
        key = (scene_index, kind)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        scene = self.scenes[scene_index]
        if kind == "file":
            value = read_map_file(scene.map_path)
            if self.check_poses:
                gray = gray_of(value)
                labels = floorplan.semantic_labels(value) if value.ndim == 3 else None
                bad = pose_problems(scene, gray, labels, value.ndim == 3)
                if bad:
                    raise InputError(f"scene {scene.name}, frame {scene.pose_lines.index(bad[0].line)}: "
                                     f"{bad[0].to_error().message} (python -m cf2loc_jax.data.check lists all)",
                                     bad[0].path)
        elif kind == "gray":
            value = gray_of(self.maps(scene_index, "file"))
        elif kind == "semantic":
            if scene.semantic_path is None:
                value = None
            else:
                same = scene.semantic_path == scene.map_path
                value = self.maps(scene_index, "file") if same else read_map_file(scene.semantic_path)
                if value.ndim == 2:
                    value = np.repeat(value[..., None], 3, axis=-1)
        elif kind == "labels":
            rgb = self.maps(scene_index, "semantic")
            value = None if rgb is None else floorplan.semantic_labels(rgb)
        else:
            raise ValueError(f"unknown map kind {kind!r}")
        self._cache[key] = value
        while len(self._cache) > 4 * self.map_cache_size:
            self._cache.popitem(last=False)
        return value

    def __getitem__(self, index: int) -> Sample:
        s, f = self.locate(index)
        scene = self.scenes[s]
        return Sample(
            image=read_rgb(scene.image_paths[f]),
            pose=scene.poses[f].copy(),
            map_gray=self.maps(s, "gray"),
            semantic=self.maps(s, "semantic"),
            labels=self.maps(s, "labels"),
            resolution=scene.resolution,
            depth=scene.depth[f].copy(),
            ray_sign=scene.layout.ray_sign,
            semantic_rays=None if scene.semantic_rays is None else scene.semantic_rays[f].copy(),
            scene=scene.name,
            frame=f,
            image_path=scene.image_paths[f],
        )


def open_dataset(
    root: str | os.PathLike,
    layout: str,
    split: str = "train",
    split_file: str | os.PathLike | None = None,
    resolution: float | None = None,
    map_cache_size: int = 8,
    progress: bool = False,
    skip_missing: bool = False,
) -> FrameDataset:
    """Index ``split`` of the dataset at ``root`` in ``layout``; strict like the official loader.

    Any problem in a listed scene (missing or unreadable file, truncated or NaN line, count
    mismatch) raises an :class:`InputError` naming the file and line; so do listed scenes
    without a folder (one line naming them), which ``skip_missing`` skips with a logged warning
    instead. ``resolution`` overrides the layout's m/px.
    """
    spec = get_layout(layout)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = lambda names: tqdm(names, desc=f"index {split}", unit="scene")  # noqa: E731
    scenes, missing, problems = scan_split(root, spec, split, split_file, resolution, bar)
    for scene in scenes:  # poses outside the map: the header gives its size, so this is free
        problems += pose_problems(scene, None, None, False)
    if problems:
        raise problems[0].to_error()
    if missing:
        shown = ", ".join(missing[:MISSING_SHOWN]) + (", ..." if len(missing) > MISSING_SHOWN else "")
        one = len(missing) == 1
        what = (f"split {split!r} lists {len(missing)} scene folder{'' if one else 's'} that "
                f"{'does' if one else 'do'} not exist")
        if not skip_missing:
            split_path = Path(split_file) if split_file is not None else Path(root) / "split.yaml"
            raise InputError(f"{what} under {root}: {shown} (fix the split, or skip them with "
                             "config.dataset.skip_missing_scenes=true)", split_path)
        log.warning("warning: %s under %s; skipped: %s", what, root, shown)
    return FrameDataset(root, spec, split, scenes, map_cache_size)
