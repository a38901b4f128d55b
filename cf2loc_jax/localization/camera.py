"""A user's photo resampled to the model's camera (docs/cameras.md).

A model knows one camera: its training photos' (:class:`cf2loc_jax.data.camera.ModelCamera`,
recorded in the run). A photo from another camera is mapped onto it by one homography,
``H = K_model @ R @ K_photo^-1``: the photo's pixel rays (its intrinsics ``K_photo``), turned by
the photo's tilt into the level frame (``R``, the renderer's and F3Loc's ``gravity_align``
convention: positive pitch looks down), seen by the model's level camera at its input size
(``K_model``). Where the photo covers less than the model's view the rest is padded (zero after
normalisation, the mean colour: the image encoders take no mask, so the padding is seen as a
flat grey area); where it covers more the rest is cropped. One :class:`Conversion` per photo
says which.

The photo's intrinsics come from ``--intrinsics FX FY CX CY`` (pixels of the photo as shown,
i.e. after its EXIF orientation), ``--hfov DEG`` (square pixels, centred), a walk's
``sequence.json`` ``camera`` (the same values, :class:`cf2loc_jax.data.camera.UserCamera`), or the
EXIF 35 mm-equivalent focal length (over the diagonal of a 36 x 24 mm frame). Without any of them
the photo is resized to the model's input as before, with a warning.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from cf2loc_jax.core.errors import InputError
from cf2loc_jax.data.camera import NO_CAMERA as NO_CAMERA, Intrinsics, ModelCamera, UserCamera
from cf2loc_jax.data.camera import check_user_camera as check_user_camera  # re-exported for the commands' flags
from cf2loc_jax.synthetic.render import gravity_rotation

FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)  # the 35 mm frame the EXIF equivalent focal length refers to
ANTIALIAS_SIGMA = 0.5  # Gaussian sigma per unit of downscaling (in photo pixels) before the warp
REPORT_PERCENT = 0.5  # padding or cropping below this share (%) is interpolation, not said


def focal35_intrinsics(width_px: int, height_px: int, focal_35mm: float) -> Intrinsics:
    """Square pixels, centred, the focal length ``focal_35mm`` of a 36 x 24 mm frame scaled to the
    photo's diagonal (how cameras compute the EXIF ``FocalLengthIn35mmFilm``)."""
    f = focal_35mm * math.hypot(width_px, height_px) / FILM_DIAGONAL_MM
    return Intrinsics(width_px, height_px, f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0)


def photo_intrinsics(width_px: int, height_px: int, user: UserCamera,
                     focal_35mm: float | None) -> tuple[Intrinsics | None, str]:
    """The photo's intrinsics and where they came from (flags first, then EXIF), or ``None``."""
    told = user.told
    if user.intrinsics is not None:
        fx, fy, cx, cy = user.intrinsics
        if not (0.0 <= cx <= width_px - 1 and 0.0 <= cy <= height_px - 1):
            raise InputError(f"{told.intrinsics}: the principal point ({cx:g}, {cy:g}) lies outside the "
                             f"{width_px} x {height_px} px photo", told.path)
        return Intrinsics(width_px, height_px, fx, fy, cx, cy), told.source(told.intrinsics)
    if user.hfov_deg is not None:
        return Intrinsics.from_hfov(width_px, height_px, user.hfov_deg), told.source(told.hfov)
    if focal_35mm is not None:
        return focal35_intrinsics(width_px, height_px, focal_35mm), f"EXIF {focal_35mm:g} mm equivalent"
    return None, ""


@dataclasses.dataclass(frozen=True)
class Conversion:
    """How one photo maps onto the model's input: the homography (photo px -> input px), which
    input pixels the photo covers, the shares padded and cropped, and whether it is only the resize
    (the model's own camera at another size, level), which is then done as in training."""

    homography: np.ndarray  # [3, 3]
    covered: np.ndarray  # bool [h, w] at the model's input size
    padded: float  # share of the model's view the photo does not cover
    cropped: float  # share of the photo outside the model's view
    scale: tuple[float, float]  # photo pixels per input pixel (x, y) at the centre
    resize_only: bool = False  # the homography is the resize of the photo onto the input

    def describe(self, photo: Intrinsics, source: str, model: ModelCamera, user: UserCamera) -> str:
        """The one line said on stderr."""
        tilt = f", pitch {user.pitch_deg:g}, roll {user.roll_deg:g} deg" if user.tilted else ""
        k = model.intrinsics
        what = [f"{100 * self.padded:.0f} % of the model's view padded (mean colour: the model takes no mask)"
                if 100 * self.padded >= REPORT_PERCENT else "",
                f"{100 * self.cropped:.0f} % of the photo cropped" if 100 * self.cropped >= REPORT_PERCENT else ""]
        said = "; ".join(w for w in what if w) or "the photo covers the model's view exactly"
        seen = f"camera {photo.hfov_deg:.1f} x {photo.vfov_deg:.1f} deg ({source}{tilt})"
        if self.resize_only:
            return f"{seen} is the model's own camera: resized as in training"
        return f"{seen} resampled to the model's {k.hfov_deg:.1f} x {k.vfov_deg:.1f} deg level camera: {said}"


def _project(h: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[N, 2]`` through ``h``: image points ``[N, 2]`` and whether each is in front (w > 0)."""
    p = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ h.T
    front = p[:, 2] > 1e-9
    return p[:, :2] / np.where(front, p[:, 2], 1.0)[:, None], front


def _inside(xy: np.ndarray, front: np.ndarray, width: int, height: int) -> np.ndarray:
    return front & (xy[:, 0] >= -0.5) & (xy[:, 0] <= width - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= height - 0.5)


def _grid(width: int, height: int, step: int = 1) -> np.ndarray:
    ys, xs = np.mgrid[0:height:step, 0:width:step]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)


def conversion(photo: Intrinsics, model: ModelCamera, input_hw: tuple[int, int], user: UserCamera) -> Conversion:
    """The homography from the photo (tilted by ``user``) to the model's level camera at its input
    size ``input_hw``; an :class:`InputError` when the tilt leaves nothing to rectify to."""
    h, w = input_hw
    k_in = model.intrinsics.resized(w, h)
    km = np.array([[k_in.fx, 0, k_in.cx], [0, k_in.fy, k_in.cy], [0, 0, 1.0]])
    kp = np.array([[photo.fx, 0, photo.cx], [0, photo.fy, photo.cy], [0, 0, 1.0]])
    rot = gravity_rotation(math.radians(user.roll_deg), math.radians(user.pitch_deg))
    hom = km @ rot @ np.linalg.inv(kp)
    back = np.linalg.inv(hom)
    centre, front = _project(back, np.array([[k_in.cx, k_in.cy]]))
    if not _inside(centre, front, photo.width_px, photo.height_px)[0]:
        told = user.told
        raise InputError(f"{told.pitch} {user.pitch_deg:g} {told.roll} {user.roll_deg:g}: the level view ahead (the "
                         f"model's image centre) is not in the {photo.hfov_deg:.0f} x {photo.vfov_deg:.0f} deg photo, "
                         "so it cannot be rectified", told.path)
    src, front = _project(back, _grid(w, h))
    covered = _inside(src, front, photo.width_px, photo.height_px).reshape(h, w)
    step = max(1, round(max(photo.width_px, photo.height_px) / max(w, h)))  # about one sample per input pixel
    dst, front = _project(hom, _grid(photo.width_px, photo.height_px, step))
    cropped = 1.0 - float(_inside(dst, front, w, h).mean())
    scale = (photo.fx / k_in.fx, photo.fy / k_in.fy)  # photo px per input px at the centre (no tilt)
    sx, sy = w / photo.width_px, h / photo.height_px  # the resize's pixel-centre map, as PIL's and the pipeline's
    resize = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return Conversion(hom, covered, 1.0 - float(covered.mean()), cropped, scale,
                      bool(np.allclose(hom, resize, rtol=1e-9, atol=1e-9)))


def resample(rgb: np.ndarray, conv: Conversion, fill: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """The photo warped onto the model's input (uint8 ``[h, w, 3]``), uncovered pixels ``fill``; a photo
    much larger than the input is low-passed first so that the one bilinear warp does not alias."""
    h, w = conv.covered.shape
    sx, sy = conv.scale
    if max(sx, sy) > 1.0:
        sig = lambda s: ANTIALIAS_SIGMA * math.sqrt(max(s * s - 1.0, 0.0))
        rgb = cv2.GaussianBlur(rgb, (0, 0), sigmaX=max(sig(sx), 1e-3), sigmaY=max(sig(sy), 1e-3))
    out = cv2.warpPerspective(rgb, conv.homography, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    out[~conv.covered] = fill
    return out
