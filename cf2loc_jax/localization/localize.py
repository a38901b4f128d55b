"""Localize one photo on a floorplan (the work of ``python -m cf2loc_jax.localize IMG FLOORPLAN --checkpoint DIR``).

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
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from cf2loc_jax.core import geometry, runtime, validate
from cf2loc_jax.core.errors import ArgumentParser, InputError
from cf2loc_jax.data.layouts import gray_of, image_size, read_map_file, read_rgb
from cf2loc_jax.data.transforms import floorplan_input, prepare_image
from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.localization.inference import (
    SamplerConfig,
    load_run,
    localize_two_stage,
    query_keys,
    stage1_localize,
)
from cf2loc_jax.models import experiment
from cf2loc_jax.models.refiner import check_crop_fits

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
DESCRIPTION = "Localize a photo on a floorplan."


def localize(image_path: str, floorplan_path: str, run_dir: str, resolution: float | None = None,
             seed: int = 0, overrides: tuple[str, ...] = (), map_frame: str = "dataset",
             coarse: bool = False) -> dict[str, Any]:
    """Localization of one photo (both stages when the run has a refiner and not ``coarse``);
    returns the JSON-able result (and draws nothing).

    Poses are in the floorplan's own pixel frame (see ``--map-frame``), heading
    ``(cos theta, sin theta)`` in (column, row)."""
    if map_frame not in MAP_FRAMES:
        raise InputError(f"--map-frame must be one of {', '.join(MAP_FRAMES)}, got {map_frame!r}")
    run = load_run(run_dir, overrides, coarse_only=coarse)
    config = run.config
    data_cfg = experiment.data_config(config)
    src, background, res = load_floorplan(floorplan_path, resolution, data_cfg.floorplan_representation)
    flip = map_frame == "top-down"
    if flip:
        src = np.ascontiguousarray(src[::-1])
    photo = read_rgb(image_path)
    h, w = src.shape[:2]
    batch = {
        "image": prepare_image(photo, data_cfg)[None],
        "floorplan": floorplan_input(src, data_cfg.floorplan_size, data_cfg.floorplan_representation)[None],
        "wh": np.array([[w, h]], np.float32),
        "resolution": np.array([res], np.float32),
    }
    sampler = SamplerConfig.from_config(config)
    keys = query_keys(seed, np.zeros(1, np.int64))
    fine = None
    if run.two_stage:
        rc = run.refiner.config
        crop_src = src if rc.representation == data_cfg.floorplan_representation else None
        if crop_src is None:
            crop_src = load_floorplan(floorplan_path, resolution, rc.representation)[0]
            crop_src = np.ascontiguousarray(crop_src[::-1]) if flip else crop_src
        check_crop_fits(rc.crop_size_m, w * res, h * res, floorplan_path)
        fn = jax.jit(functools.partial(localize_two_stage, run.stage1, run.refiner, resolution=float(res), sampler=sampler))
        full = np.asarray(crop_src, np.float32)[None, ..., None]
        both = jax.device_get(fn(run.variables, batch["image"], batch["floorplan"], full, batch["wh"], keys=keys))
        out, fine = both.coarse, both.fine
    else:
        fn = jax.jit(functools.partial(stage1_localize, run.stage1, sampler=sampler))
        out = jax.device_get(fn(run.stage1_vars, batch["image"], batch["floorplan"], batch["wh"], batch["resolution"], keys))
    if flip:  # back to the plan's own frame
        back = lambda q: geometry.flip_rows_pose(q, np.float32(h))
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
        "image": image_path, "floorplan": floorplan_path, "resolution": res, "checkpoint_step": run.stage1_meta["step"],
        "stages": 2 if fine is not None else 1,
        "pose": pose_json(final),
        "coarse_pose": pose_json(out.pose[0]),
        "hypotheses": modes,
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
    result["_picture"] = dict(map_img=background, resolution=res, particles=out.particles[0], modes=out.modes[0][valid],
                              pose=final, photo=photo, refined=refined,
                              crops=out.modes[0][valid] if rc else None,
                              crop_size_m=rc.crop_size_m if rc else 5.0, crop_oriented=rc.oriented_crop if rc else True)
    return result


# ``(path, picture fields)`` -> writes the picture: the entry module passes one made of
# ``cf2loc_jax.evaluation.viz`` (a higher layer than this one).
PictureWriter = Callable[[str, dict], None]


def main(argv: list[str] | None, write_picture: PictureWriter) -> None:
    """The command line (bad input raises :class:`InputError`; the entry module's ``@cli`` turns it
    into one line, exit 2); ``write_picture`` draws the result's ``_picture`` fields into a file."""
    argv = sys.argv[1:] if argv is None else argv
    p = ArgumentParser(prog="cf2loc_jax.localize", description=DESCRIPTION)
    p.add_argument("image", help="the query photo (PNG/JPEG)")
    p.add_argument("floorplan", help="floorplan PNG/JPEG (with --resolution) or JSON")
    p.add_argument("--checkpoint", required=True, help="run directory (from train or convert)")
    p.add_argument("--resolution", type=float, help="metres per floorplan pixel (rasters)")
    p.add_argument("--out", help="picture to write (default: IMAGE stem + _localized.png in the current folder)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--map-frame", choices=MAP_FRAMES, default="dataset",
                   help="dataset: stored like the benchmarks' maps; top-down: a plan drawn as seen from above")
    p.add_argument("--true-pose", type=float, nargs=3, metavar=("X_PX", "Y_PX", "THETA"),
                   help="draw a known pose too (green)")
    p.add_argument("--coarse", action="store_true", help="stage 1 only, even for a refiner run")
    args, rest = p.parse_with_overrides(argv)
    runtime.configure_cli()
    if args.resolution is not None:
        validate.positive(args.resolution, "--resolution")
    if args.true_pose:
        validate.finite_all(args.true_pose, "--true-pose")
        check_true_pose(args.true_pose, args.floorplan, args.resolution)
    out = args.out or os.path.splitext(os.path.basename(args.image))[0] + "_localized.png"  # never into a dataset
    validate.output_file(out, "--out", inputs=(args.image, args.floorplan))
    result = localize(args.image, args.floorplan, args.checkpoint, args.resolution, args.seed, tuple(rest),
                      args.map_frame, args.coarse)
    picture = result.pop("_picture")
    write_picture(out, dict(picture, true_pose=np.asarray(args.true_pose) if args.true_pose else None))
    result["picture"] = out
    print(json.dumps(result, indent=2))

