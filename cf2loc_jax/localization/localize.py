"""Localize photos on a floorplan (the work of ``python -m cf2loc_jax.localize IMG FLOORPLAN --checkpoint DIR``).

FLOORPLAN is a PNG/JPEG raster (S3D-style gray map or a SemRayLoc-colour semantic map, with
``--resolution`` in m/px) or a floorplan JSON (docs/floorplan_schema.md; its resolution is in
the file). With a refiner run (or a converted two-stage checkpoint) both stages run in one
``jit``: stage 1's hypotheses, a crop around each candidate, the refined candidates with their
scores, and the final pose (the best-scored refined one); ``--coarse`` stops after stage 1.
Prints it all as JSON and writes a PNG of the floorplan with the particles, the candidates, the
crop boxes, the refined arrows and the final pose.

``--map-frame``: ``dataset`` (default) for maps stored like the benchmarks' (S3D/F3Loc, ZInD, our
synthetic world: shown as a picture they are mirror images of the floor seen from above);
``top-down`` for a plan drawn as seen from above (an architect's drawing, a screenshot): it is
flipped upside down for the model and every pose is reported back in the plan's own pixels.

The photo is first resampled to the model's camera (:mod:`cf2loc_jax.localization.camera`: ``--hfov``,
``--intrinsics``, the EXIF focal length, ``--pitch`` / ``--roll``; the EXIF orientation always), said
in one line on stderr. IMG may be a folder or a glob: then every photo is localized on the plan with
the model compiled once, one JSON line each on stdout and a picture each in ``--out DIR``; a photo
that fails is reported in one line and the others go on (exit 2 at the end, with the count).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import glob
import json
import math
import os
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np
from tqdm import tqdm

from cf2loc_jax.core import configlib, geometry, runtime, validate
from cf2loc_jax.core.errors import ArgumentParser, InputError
from cf2loc_jax.data.camera import Intrinsics, ModelCamera, read_camera
from cf2loc_jax.data.config import DataConfig
from cf2loc_jax.data.layouts import (
    IMAGE_SUFFIXES,
    Photo,
    gray_of,
    image_size,
    read_map_file,
    read_photo,
)
from cf2loc_jax.data.transforms import floorplan_input, prepare_image
from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.localization import camera
from cf2loc_jax.localization.inference import (
    SamplerConfig,
    load_run,
    localize_two_stage,
    query_keys,
    stage1_dir_of,
    stage1_localize,
)
from cf2loc_jax.models import experiment
from cf2loc_jax.models.refiner import check_crop_fits
from cf2loc_jax.weights import checkpoints

WALL_BELOW = 128  # gray levels below this count as wall when checking a user's raster


def load_floorplan(path: str, resolution: float | None, representation: str) -> tuple[np.ndarray, np.ndarray, float]:
    """``(model input source, picture background, resolution)`` for a raster or JSON floorplan.

    The source is the gray map (``gray``) or the 5-class labels (``onehot``).
    """
    if path.lower().endswith(".json"):
        fp = floorplan.Floorplan.from_json(path)
        if resolution:
            fp = fp.with_resolution(resolution)
        gray, semantic = plan_geometry.render_gray(fp), floorplan.render_semantic(fp)
        res = fp.resolution
    else:
        if not resolution:
            raise InputError("a raster floorplan needs --resolution (metres per pixel)", path)
        raw = read_map_file(path)
        gray = gray_of(raw)
        semantic = raw if raw.ndim == 3 else np.repeat(raw[..., None], 3, axis=-1)
        res = float(resolution)
    if representation == "onehot":
        labels = floorplan.semantic_labels(semantic)
        if not (labels == floorplan.LABEL_WALL).any():
            raise InputError("no walls found in the semantic floorplan (walls must be black)", path)
        if not (labels == floorplan.LABEL_FREE).any():
            raise InputError("no free space in the semantic floorplan (free space must be white)", path)
        return labels, semantic, res
    if not (gray < WALL_BELOW).any():
        raise InputError("no walls found in the floorplan (walls must be dark on a light background)", path)
    if not (gray >= WALL_BELOW).any():
        raise InputError("no free space in the floorplan (every pixel is dark; free space must be light)", path)
    return gray, gray, res


def check_true_pose(pose: list[float], floorplan_path: str, resolution: float | None) -> None:
    """``--true-pose`` (pixels of the plan's raster at ``resolution``) must lie on the map; read
    from the plan's JSON or the raster's header, before any model is loaded."""
    if floorplan_path.lower().endswith(".json"):
        fp = floorplan.Floorplan.from_json(floorplan_path)
        fp = fp.with_resolution(resolution) if resolution else fp
        w, h = fp.width_px, fp.height_px
    else:
        w, h = image_size(floorplan_path)
    x, y = pose[0], pose[1]
    if not (0 <= x < w and 0 <= y < h):
        raise InputError(f"--true-pose ({x:g}, {y:g}) px lies outside the {w} x {h} px map", floorplan_path)


MAP_FRAMES = ("dataset", "top-down")
DESCRIPTION = "Localize a photo, or a folder (or glob) of photos, on a floorplan."
CONFIDENCE_RADIUS_M, CONFIDENCE_RADIUS_DEG = 1.0, 30.0  # confidence: the particles' share this near the pose
PICTURE_SUFFIX = "_localized.png"


class ModelInput(NamedTuple):
    """A photo made ready for the model: the normalised input ``[H, W, 3]``, the photo as the model
    sees it (uint8, for the picture), the lines to say on stderr and the camera facts for the JSON."""

    image: np.ndarray
    shown: np.ndarray
    notes: tuple[str, ...]
    camera: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class PhotoConverter:
    """Photo file -> :class:`ModelInput` for one model camera and one user camera (no weights needed)."""

    model_camera: ModelCamera
    data: DataConfig
    user: camera.UserCamera = camera.NO_CAMERA

    @classmethod
    def for_run(cls, run_dir: str, overrides: tuple[str, ...] = (),
                user: camera.UserCamera = camera.NO_CAMERA) -> PhotoConverter:
        """The converter of a run (the stage-1 config with ``overrides``; the run's ``camera.json``)."""
        config = checkpoints.read_config(run_dir)
        if config.get("stage") == 2:
            config = checkpoints.read_config(stage1_dir_of(run_dir, config))
        config = configlib.apply_overrides(config, overrides)
        return cls(read_camera(run_dir, config), experiment.data_config(config), user)

    def __call__(self, path: str) -> ModelInput:
        return self.convert(read_photo(path))

    def convert(self, photo: Photo) -> ModelInput:
        """The model's input of a decoded photo (:func:`cf2loc_jax.data.layouts.read_photo`)."""
        notes = [f"warning: {w}" for w in photo.warnings]
        h, w = photo.rgb.shape[:2]
        k_photo, source = camera.photo_intrinsics(w, h, self.user, photo.focal_35mm)
        model_k = self.model_camera.intrinsics
        if k_photo is None and self.user.tilted:  # a tilt needs rays: assume the model's field of view
            k_photo = Intrinsics.from_hfov(w, h, model_k.hfov_deg)
            source = f"assumed the model's {model_k.hfov_deg:.0f} deg"
            notes.append(f"warning: no camera information (no --hfov or --intrinsics, no EXIF focal length): "
                         f"assumed the model's {model_k.hfov_deg:.1f} deg across the photo's width")
        facts: dict[str, Any] = {"orientation": photo.orientation, "photo_wh": [w, h],
                                 "model_hfov_deg": round(model_k.hfov_deg, 3)}
        in_h, in_w = self.data.image_size
        if k_photo is None:
            notes.append(f"warning: no camera information (no --hfov or --intrinsics, no EXIF focal length): assumed "
                         f"the model's camera ({model_k.hfov_deg:.1f} deg, {model_k.width_px}x{model_k.height_px}) "
                         f"and resized the {w}x{h} photo to {in_w}x{in_h}")
            shown = photo.rgb
            facts["converted"] = False
        else:
            conv = camera.conversion(k_photo, self.model_camera, (in_h, in_w), self.user)
            notes.append(conv.describe(k_photo, source, self.model_camera, self.user))
            # the model's own camera: the pipeline's resize, exactly as its training photos (and evaluate's)
            shown = photo.rgb if conv.resize_only else camera.resample(photo.rgb, conv, mean_colour(self.data))
            facts.update(converted=True, source=source, hfov_deg=round(k_photo.hfov_deg, 3),
                         padded=round(conv.padded, 4), cropped=round(conv.cropped, 4))
        return ModelInput(prepare_image(shown, self.data), shown, tuple(notes), facts)


def mean_colour(cfg: DataConfig) -> tuple[int, int, int]:
    """The uint8 colour that normalises to (about) zero: what padding shows to the model."""
    return tuple(round(255.0 * m) for m in cfg.image_mean)


def _confidence(particles: np.ndarray, pose: np.ndarray, res: float) -> float:
    """The share of stage-1 particles within ``CONFIDENCE_RADIUS_M`` and ``_DEG`` of ``pose``."""
    near_xy = np.hypot(*(particles[:, :2] - pose[:2]).T) * res <= CONFIDENCE_RADIUS_M
    near_th = np.abs(np.asarray(geometry.angle_diff(particles[:, 2], pose[2]))) <= math.radians(CONFIDENCE_RADIUS_DEG)
    return float(np.mean(near_xy & near_th))


class Localizer:
    """One run on one floorplan, compiled once: :class:`ModelInput` in, the JSON-able result out.

    Poses are in the floorplan's own pixel frame (see ``--map-frame``), heading
    ``(cos theta, sin theta)`` in (column, row). Every photo draws query key 0 of ``seed``, so
    a photo's result does not depend on the others."""

    def __init__(self, floorplan_path: str, run_dir: str, resolution: float | None = None, seed: int = 0,
                 overrides: tuple[str, ...] = (), map_frame: str = "dataset", coarse: bool = False):
        if map_frame not in MAP_FRAMES:
            raise InputError(f"--map-frame must be one of {', '.join(MAP_FRAMES)}, got {map_frame!r}")
        self.run = run = load_run(run_dir, overrides, coarse_only=coarse)
        self.floorplan_path = floorplan_path
        data_cfg = experiment.data_config(run.config)
        src, self.background, res = load_floorplan(floorplan_path, resolution, data_cfg.floorplan_representation)
        self.resolution = res
        self.flip = map_frame == "top-down"
        if self.flip:
            src = np.ascontiguousarray(src[::-1])
        self.height = src.shape[0]
        h, w = src.shape[:2]
        self.floorplan = floorplan_input(src, data_cfg.floorplan_size, data_cfg.floorplan_representation)[None]
        self.wh = np.array([[w, h]], np.float32)
        sampler = SamplerConfig.from_config(run.config)
        self.keys = query_keys(seed, np.zeros(1, np.int64))
        if run.two_stage:
            rc = run.refiner.config
            crop_src = src if rc.representation == data_cfg.floorplan_representation else None
            if crop_src is None:
                crop_src = load_floorplan(floorplan_path, resolution, rc.representation)[0]
                crop_src = np.ascontiguousarray(crop_src[::-1]) if self.flip else crop_src
            check_crop_fits(rc.crop_size_m, w * res, h * res, floorplan_path)
            self.full = np.asarray(crop_src, np.float32)[None, ..., None]
            self.fn = jax.jit(functools.partial(localize_two_stage, run.stage1, run.refiner, resolution=float(res),
                                                sampler=sampler))
        else:
            self.fn = jax.jit(functools.partial(stage1_localize, run.stage1, sampler=sampler))

    def __call__(self, image_path: str, photo: ModelInput) -> dict[str, Any]:
        run, res, image = self.run, self.resolution, photo.image[None]
        fine = None
        if run.two_stage:
            both = jax.device_get(self.fn(run.variables, image, self.floorplan, self.full, self.wh, keys=self.keys))
            out, fine = both.coarse, both.fine
        else:
            out = jax.device_get(self.fn(run.stage1_vars, image, self.floorplan, self.wh,
                                         np.array([res], np.float32), self.keys))
        if self.flip:  # back to the plan's own frame
            back = lambda q: geometry.flip_rows_pose(q, np.float32(self.height))
            out = out._replace(**{k: back(getattr(out, k)) for k in ("particles", "modes", "pose")})
            if fine is not None:
                fine = fine._replace(refined=back(fine.refined), pose=back(fine.pose))
        final = fine.pose[0] if fine is not None else out.pose[0]

        def pose_json(q) -> dict:
            return {"x_px": float(q[0]), "y_px": float(q[1]), "x_m": float(q[0]) * res, "y_m": float(q[1]) * res,
                    "theta_rad": float(q[2]), "theta_deg": math.degrees(float(q[2]))}

        modes = [
            {"pose_px": [float(v) for v in m], "pose_m": [float(m[0]) * res, float(m[1]) * res],
             "theta_deg": math.degrees(float(m[2])), "density": float(d), "valid": bool(ok)}
            for m, d, ok in zip(out.modes[0], out.mode_density[0], out.mode_valid[0])
        ]
        result = {
            "image": image_path, "floorplan": self.floorplan_path, "resolution": res,
            "checkpoint_step": run.stage1_meta["step"], "stages": 2 if fine is not None else 1,
            "pose": pose_json(final),
            "coarse_pose": pose_json(out.pose[0]),
            "confidence": _confidence(np.asarray(out.particles[0]), np.asarray(final), res),
            "hypotheses": modes,
            "camera": photo.camera,
            "particles_px": [[float(v) for v in p] for p in out.particles[0]],
        }
        valid = out.mode_valid[0]
        refined = None
        if fine is not None:
            result["refiner_step"] = run.refiner_meta["step"]
            result["refined"] = [dict(pose_json(q), score=float(sc), candidate=i)
                                 for i, (q, sc, ok) in enumerate(zip(fine.refined[0], fine.score[0], valid)) if ok]
            refined = fine.refined[0][valid]
        rc = run.refiner.config if run.two_stage else None
        result["_picture"] = dict(map_img=self.background, resolution=res, particles=out.particles[0],
                                  modes=out.modes[0][valid], pose=final, photo=photo.shown, refined=refined,
                                  crops=out.modes[0][valid] if rc else None, crop_size_m=rc.crop_size_m if rc else 5.0,
                                  crop_oriented=rc.oriented_crop if rc else True)
        return result


def localize(image_path: str, floorplan_path: str, run_dir: str, resolution: float | None = None,
             seed: int = 0, overrides: tuple[str, ...] = (), map_frame: str = "dataset",
             coarse: bool = False, user: camera.UserCamera = camera.NO_CAMERA) -> dict[str, Any]:
    """Localization of one photo (both stages when the run has a refiner and not ``coarse``);
    returns the JSON-able result with ``notes`` (the lines ``main`` says on stderr); draws nothing."""
    photo = PhotoConverter.for_run(run_dir, overrides, user)(image_path)
    result = Localizer(floorplan_path, run_dir, resolution, seed, overrides, map_frame, coarse)(image_path, photo)
    return dict(result, notes=list(photo.notes))


# ``(path, picture fields)`` -> writes the picture: the entry module passes one made of
# ``cf2loc_jax.evaluation.viz`` (a higher layer than this one).
PictureWriter = Callable[[str, dict], None]


def photo_paths(pattern: str) -> list[str] | None:
    """The photos of a folder (its PNG/JPEG files, sorted) or a glob; ``None`` for one photo's path."""
    if os.path.isdir(pattern):
        names = sorted(n for n in os.listdir(pattern) if n.lower().endswith(IMAGE_SUFFIXES))
        paths = [os.path.join(pattern, n) for n in names if os.path.isfile(os.path.join(pattern, n))]
    elif glob.has_magic(pattern):
        paths = sorted(p for p in glob.glob(pattern) if os.path.isfile(p))
    else:
        return None
    if not paths:
        raise InputError("no photos (.png/.jpg/.jpeg) here", pattern)
    return paths


def picture_names(paths: list[str]) -> list[str]:
    """One picture name per photo: ``STEM_localized.png``, the extension kept where stems repeat."""
    stems = [os.path.splitext(os.path.basename(p))[0] for p in paths]
    repeated = {s for s in stems if stems.count(s) > 1}
    return [(os.path.basename(p) if s in repeated else s) + PICTURE_SUFFIX for p, s in zip(paths, stems)]


def _say(lines: tuple[str, ...] | list[str], image: str, write: Callable[[str], None]) -> None:
    for line in lines:
        write(f"{image}: {line}")


def localize_folder(paths: list[str], args: argparse.Namespace, rest: tuple[str, ...], user: camera.UserCamera,
                    write_picture: PictureWriter) -> None:
    """Every photo on the plan: a JSON line each on stdout, a picture each in ``args.out``; failures
    are said and counted, then one :class:`InputError` at the end."""
    out_dir = args.out or os.path.basename(os.path.normpath(args.image.split("*")[0] or "photos")) + "_localized"
    validate.output_dir(out_dir, "--out")
    convert = PhotoConverter.for_run(args.checkpoint, rest, user)
    localizer = Localizer(args.floorplan, args.checkpoint, args.resolution, args.seed, rest, args.map_frame, args.coarse)
    failed = 0
    say = lambda line: tqdm.write(line, file=sys.stderr)
    for path, name in zip(tqdm(paths, desc="photos", unit="photo", file=sys.stderr), picture_names(paths)):
        try:
            photo = convert(path)
            _say(photo.notes, path, say)
            result = localizer(path, photo)
        except InputError as e:
            failed += 1
            _say(list(e.lines()), "error", say)
            continue
        picture = os.path.join(out_dir, name)
        write_picture(picture, result.pop("_picture"))
        line = {k: result[k] for k in ("image", "pose", "coarse_pose", "confidence", "hypotheses", "camera")}
        print(json.dumps(dict(line, picture=picture)), flush=True)
    if failed:
        raise InputError(f"{failed} of {len(paths)} photos could not be localized (said above)", args.image)


def main(argv: list[str] | None, write_picture: PictureWriter) -> None:
    """The command line (bad input raises :class:`InputError`; the entry module's ``@cli`` turns it
    into one line, exit 2); ``write_picture`` draws the result's ``_picture`` fields into a file."""
    argv = sys.argv[1:] if argv is None else argv
    p = ArgumentParser(prog="cf2loc_jax.localize", description=DESCRIPTION)
    p.add_argument("image", help="the query photo (PNG/JPEG), or a folder or glob of photos")
    p.add_argument("floorplan", help="floorplan PNG/JPEG (with --resolution) or JSON")
    p.add_argument("--checkpoint", required=True, help="run directory (from train or convert)")
    p.add_argument("--resolution", type=float, help="metres per floorplan pixel (rasters)")
    p.add_argument("--out", help="picture to write (default: IMAGE stem + _localized.png in the current folder); "
                                 "for a folder of photos the folder for the pictures (default: NAME_localized)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--map-frame", choices=MAP_FRAMES, default="dataset",
                   help="dataset: stored like the benchmarks' maps; top-down: a plan drawn as seen from above")
    p.add_argument("--true-pose", type=float, nargs=3, metavar=("X_PX", "Y_PX", "THETA"),
                   help="draw a known pose too (green; one photo only)")
    p.add_argument("--coarse", action="store_true", help="stage 1 only, even for a refiner run")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--hfov", type=float, metavar="DEG", help="the photo's horizontal field of view (degrees)")
    g.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                   help="the photo's pinhole intrinsics in its pixels (as shown, after its EXIF orientation)")
    p.add_argument("--pitch", type=float, default=0.0, metavar="DEG", help="camera tilt, positive looking down")
    p.add_argument("--roll", type=float, default=0.0, metavar="DEG", help="camera roll about its viewing axis")
    args, rest = p.parse_with_overrides(argv)
    runtime.configure_cli()
    if args.resolution is not None:
        validate.positive(args.resolution, "--resolution")
    user = camera.check_user_camera(args.hfov, args.intrinsics, args.pitch, args.roll)
    paths = photo_paths(args.image)
    if paths is not None:
        if args.true_pose:
            raise InputError("--true-pose is for one photo, not a folder of them")
        localize_folder(paths, args, tuple(rest), user, write_picture)
        return
    if args.true_pose:
        validate.finite_all(args.true_pose, "--true-pose")
        check_true_pose(args.true_pose, args.floorplan, args.resolution)
    out = args.out or os.path.splitext(os.path.basename(args.image))[0] + PICTURE_SUFFIX  # never into a dataset
    validate.output_file(out, "--out", inputs=(args.image, args.floorplan))
    photo = PhotoConverter.for_run(args.checkpoint, tuple(rest), user)(args.image)  # bad camera input before the model
    result = Localizer(args.floorplan, args.checkpoint, args.resolution, args.seed, tuple(rest), args.map_frame,
                       args.coarse)(args.image, photo)
    _say(photo.notes, args.image, lambda line: print(line, file=sys.stderr))  # after any error: that stays one line
    picture = result.pop("_picture")
    write_picture(out, dict(picture, true_pose=np.asarray(args.true_pose) if args.true_pose else None))
    result["picture"] = out
    print(json.dumps(result, indent=2))
