"""The camera a model's photos were taken with, recorded in its run as ``camera.json``.

A model only knows the photos of its dataset: their horizontal field of view, aspect and
principal point, taken by a level camera (up to the datasets' small roll and pitch). ``localize``
resamples a user's photo to that camera (:mod:`cf2loc_jax.localization.camera`), so every run
records it: training and ``convert`` write :func:`dataset_camera` of the run's config, and a run
written before the record existed gets the same function's answer when it is read.

Intrinsics follow OpenCV: pixel centres at integer coordinates, so a ``W``-pixel-wide image
spans ``[-0.5, W - 0.5]`` and a centred principal point is ``(W - 1) / 2``.

Where the numbers come from (``docs/cameras.md``):

- our synthetic world: the renderer's camera (``generator.json``'s ``spec.camera``: size and
  horizontal field of view, square pixels, the image's edges at +-fov/2);
- Structured3D (F3Loc's format, SemRayLoc's copy): 80 deg, 360x640, square pixels (F3Loc's
  ``F_W = 1 / tan(40 deg) / 2``);
- ZInD: the official perspective cut of the panoramas (80 deg, 360x640; the field of view from
  the scenes' ``metadata.json`` when there), whose pixels are not square
  (:func:`cf2loc_jax.data.zind.perspective_focals`);
- F3Loc's Gibson: ``F_W = 3 / 8`` (F3Loc ``eval_observation.py``: 106.3 deg), 360x640 assumed.

A user's camera (:class:`UserCamera`) is what they told of their photos' camera: ``localize`` and
``track``'s flags, or a walk's ``sequence.json`` (:mod:`cf2loc_jax.data.sequences`). It lives here,
below both, so that the sequence reader and ``data.check`` refuse a bad one by the flags' rules.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os

import ml_collections

from cf2loc_jax.core import validate
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.data import zind
from cf2loc_jax.floorplan import rays

CAMERA_FILE = "camera.json"
FORMAT = "cf2loc-camera"
VERSION = 1
SYNTHETIC_SPEC = "generator.json"  # what cf2loc_jax.synthetic writes at a dataset's root
ZIND_METADATA = "metadata.json"  # what prepare_zind writes per scene
DATASET_HW = (360, 640)  # the benchmarks' perspective photos (S3D, ZInD, Gibson)
GIBSON_FOCAL_WIDTH = 3.0 / 8.0  # F3Loc's F_W for Gibson: focal length / image width


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera on a ``width_px`` x ``height_px`` image (OpenCV pixel convention)."""

    width_px: int
    height_px: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_hfov(cls, width_px: int, height_px: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, centred, the image's left and right edges at -+``hfov_deg / 2``."""
        f = width_px / 2.0 / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width_px, height_px, f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0)

    @property
    def hfov_deg(self) -> float:
        """The angle between the image's left and right edges through the principal point's row."""
        left, right = self.cx + 0.5, self.width_px - 0.5 - self.cx
        return math.degrees(math.atan(left / self.fx) + math.atan(right / self.fx))

    @property
    def vfov_deg(self) -> float:
        top, bottom = self.cy + 0.5, self.height_px - 0.5 - self.cy
        return math.degrees(math.atan(top / self.fy) + math.atan(bottom / self.fy))

    def resized(self, width_px: int, height_px: int) -> Intrinsics:
        """The same camera after resizing its image to ``width_px`` x ``height_px`` (each axis on its own)."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        return Intrinsics(width_px, height_px, self.fx * sx, self.fy * sy,
                          (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5)


@dataclasses.dataclass(frozen=True)
class ModelCamera:
    """The camera of a model's training photos: intrinsics at the photos' own size (the input
    pipeline then resizes them to ``data.image_size``), whether it was level, where it came from."""

    intrinsics: Intrinsics
    level: bool
    source: str

    def to_json(self) -> str:
        k = self.intrinsics
        return json.dumps({"format": FORMAT, "version": VERSION, **dataclasses.asdict(k),
                           "hfov_deg": round(k.hfov_deg, 4), "vfov_deg": round(k.vfov_deg, 4),
                           "level": self.level, "source": self.source}, indent=1) + "\n"

    @classmethod
    def from_json(cls, text: str, path: str) -> ModelCamera:
        """Parse ``camera.json`` (``hfov_deg`` / ``vfov_deg`` are written for people and not read)."""
        try:
            d = json.loads(text)
            if d.get("format") != FORMAT:
                raise ValueError(f"format is {d.get('format')!r}, not {FORMAT!r}")
            names = [f.name for f in dataclasses.fields(Intrinsics)]
            k = Intrinsics(int(d["width_px"]), int(d["height_px"]), *(float(d[n]) for n in names[2:]))
            return cls(k, bool(d["level"]), str(d["source"]))
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"unreadable camera record ({e})", path) from None


def _synthetic_camera(root: str) -> ModelCamera | None:
    path = os.path.join(root, SYNTHETIC_SPEC)
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            cam = json.load(f)["spec"]["camera"]
        k = Intrinsics.from_hfov(int(cam["width_px"]), int(cam["height_px"]), float(cam["fov_deg"]))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(f"unreadable synthetic dataset spec ({e})", path) from None
    return ModelCamera(k, True, f"synthetic renderer ({SYNTHETIC_SPEC})")


def _zind_fov(root: str) -> float:
    """The field of view ``prepare_zind`` cut the views with (the first scene's metadata), else its default."""
    for path in sorted(glob.glob(os.path.join(glob.escape(root), "*", ZIND_METADATA)))[:1]:
        try:
            with open(path) as f:
                return float(json.load(f)["fov_degrees"])
        except (OSError, ValueError, KeyError, TypeError):
            break
    return zind.DEFAULT_FOV_DEG


def dataset_camera(config: ml_collections.ConfigDict) -> ModelCamera:
    """The camera of the photos of ``config``'s dataset (``config.dataset.layout`` and ``root``)."""
    layout, root = config.dataset.layout, config.dataset.get("root", "") or ""
    h, w = DATASET_HW
    if layout in ("s3d", "semrayloc"):
        synthetic = _synthetic_camera(root) if layout == "s3d" and root else None
        return synthetic or ModelCamera(Intrinsics.from_hfov(w, h, rays.DEFAULT_FOV_DEG), True,
                                        "Structured3D perspective camera (F3Loc format)")
    if layout == "zind":
        fov = _zind_fov(root) if root else zind.DEFAULT_FOV_DEG
        fx, fy = zind.perspective_focals((h, w), fov)
        return ModelCamera(Intrinsics(w, h, fx, fy, (w - 1) / 2.0, (h - 1) / 2.0), True,
                           "ZInD official perspective cut")
    if layout == "gibson":
        hfov = math.degrees(2.0 * math.atan(0.5 / GIBSON_FOCAL_WIDTH))
        return ModelCamera(Intrinsics.from_hfov(w, h, hfov), True, "F3Loc Gibson (F_W = 3/8)")
    raise InputError(f"no known camera for dataset layout {layout!r}")


def write_camera(run_dir: str, camera: ModelCamera) -> None:
    """``run_dir/camera.json``, written atomically."""
    path = os.path.join(run_dir, CAMERA_FILE)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(camera.to_json())
    os.replace(tmp, path)


def read_camera(run_dir: str, config: ml_collections.ConfigDict) -> ModelCamera:
    """The run's recorded camera; a run without the record gets :func:`dataset_camera` of its config."""
    path = os.path.join(run_dir, CAMERA_FILE)
    if not os.path.isfile(path):
        return dataset_camera(config)
    with open(path) as f:
        return ModelCamera.from_json(f.read(), path)


# --------------------------------------------------------------------------- a user's camera

MAX_PITCH_DEG = 89.0  # beyond this the level view's forward direction is behind the photo
MAX_ROLL_DEG = 180.0


@dataclasses.dataclass(frozen=True)
class CameraKeys:
    """Where a user's camera was told and what its values are called there, so that a refusal and
    the stderr line name them: the command line's flags (``path`` None), or a file's keys."""

    hfov: str = "--hfov"
    intrinsics: str = "--intrinsics"
    pitch: str = "--pitch"
    roll: str = "--roll"
    path: str | None = None  # the file that holds them
    over: str | None = None  # a file whose camera these replace (track's flags over sequence.json's)

    def source(self, key: str) -> str:
        """``key`` as the stderr line names it: the flag, or ``sequence.json camera.hfov_deg``, and
        the file it replaces."""
        named = key if self.path is None else f"{os.path.basename(self.path)} {key}"
        return named if self.over is None else f"{named}, not {os.path.basename(self.over)}'s camera"


FLAGS = CameraKeys()


@dataclasses.dataclass(frozen=True)
class UserCamera:
    """What the user told about the photo's camera: at most one of ``hfov_deg`` and ``intrinsics``
    (fx, fy, cx, cy in pixels of the photo as shown), its tilt in degrees, and where it was told."""

    hfov_deg: float | None = None
    intrinsics: tuple[float, float, float, float] | None = None
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    told: CameraKeys = FLAGS

    @property
    def tilted(self) -> bool:
        return self.pitch_deg != 0.0 or self.roll_deg != 0.0


NO_CAMERA = UserCamera()  # nothing told: EXIF, else the resize of old


def check_user_camera(hfov_deg: float | None, intrinsics: list[float] | None, pitch_deg: float,
                      roll_deg: float, told: CameraKeys = FLAGS) -> UserCamera:
    """The values as a :class:`UserCamera`, or one :class:`InputError` line for a bad one (named as
    ``told`` names it, with its file)."""
    hfov = k = None
    try:
        if hfov_deg is not None and intrinsics is not None:
            raise InputError(f"give {told.hfov} or {told.intrinsics}, not both")
        if hfov_deg is not None:
            hfov = validate.positive(hfov_deg, told.hfov)
            if hfov >= 180.0:
                raise InputError(f"{told.hfov} must be below 180 degrees, got {hfov:g}")
        if intrinsics is not None:
            k = tuple(validate.finite_all(intrinsics, told.intrinsics))
            if k[0] <= 0 or k[1] <= 0:
                raise InputError(f"{told.intrinsics}: the focal lengths FX FY must be positive, got {k[0]:g} {k[1]:g}")
        pitch, roll = validate.finite(pitch_deg, told.pitch), validate.finite(roll_deg, told.roll)
        if abs(pitch) > MAX_PITCH_DEG:
            raise InputError(f"{told.pitch} must lie within +-{MAX_PITCH_DEG:g} degrees, got {pitch:g}")
        if abs(roll) > MAX_ROLL_DEG:
            raise InputError(f"{told.roll} must lie within +-{MAX_ROLL_DEG:g} degrees, got {roll:g}")
    except InputError as e:
        raise InputError(e.message, told.path) from None
    return UserCamera(hfov, k, pitch, roll, told)
