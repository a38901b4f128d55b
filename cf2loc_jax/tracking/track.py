"""``python -m cf2loc_jax.track --checkpoint RUN SEQUENCE_DIR [--out DIR]``: track one camera walk.

``SEQUENCE_DIR`` is one sequence folder (docs/sequences.md: photos in frame order, odometry.txt, the
floorplan; poses_map.txt when the truth is known). Writes ``DIR/poses.jsonl`` (per frame: the pose
in metres and pixels, the estimate before the refiner, the confidence, whether it passes a
calibrated threshold, the number of modes, the latency), ``DIR/trajectory.png`` (truth and
estimate over the floorplan) and ``DIR/particles.gif`` (the particles frame by frame). The photos are
converted to the model's camera as ``localize`` does (``--hfov``, ``--intrinsics``, the EXIF focal
length, ``--pitch`` / ``--roll``; docs/cameras.md), what it did said once on stderr. Without a
camera flag the walk's ``sequence.json`` ``camera`` is used when it has one; any flag replaces it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from typing import Any

import cv2
import numpy as np
from PIL import Image

from cf2loc_jax.core import files, validate
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli
from cf2loc_jax.data.sequences import SequenceDataset, is_sequence_folder, open_sequences
from cf2loc_jax.evaluation import metrics, viz
from cf2loc_jax.localization import camera
from cf2loc_jax.localization.inference import load_run
from cf2loc_jax.localization.localize import PhotoConverter
from cf2loc_jax.tracking.evaluate import tracker_configs
from cf2loc_jax.tracking.run import CF2LOC, Tracks, run_sequences

GIF_FRAME_MS = 500
PICTURE_SIDE_PX = 700  # default longest side of the pictures (the floorplan part)
MIN_PICTURE_PX, MAX_PICTURE_PX = 64, 2048  # a 16-frame GIF of 2048 px is ~0.3 GB of pictures in memory
TRUE_COLOR, EST_COLOR = viz.TRUE, viz.PRED
OUTPUTS = ("poses.jsonl", "trajectory.png", "particles.gif")  # renamed into place in this order


def _polyline(img: np.ndarray, poses: np.ndarray, scale: float, color, thickness: int) -> None:
    pts = np.round(np.asarray(poses)[:, :2] * scale).astype(np.int32)
    cv2.polylines(img, [pts], False, color, thickness, cv2.LINE_AA)
    for p in pts:
        cv2.circle(img, (int(p[0]), int(p[1])), thickness + 1, color, -1, cv2.LINE_AA)


def trajectory_picture(map_img: np.ndarray, resolution: float, est: np.ndarray, true: np.ndarray | None,
                       side_px: int = PICTURE_SIDE_PX) -> np.ndarray:
    """The floorplan with the estimated path (red, last pose as an arrow) and the true one (green)."""
    img = viz.draw_localization(map_img, resolution, pose=est[-1], true_pose=None if true is None else true[-1],
                                max_side=side_px)
    h, w = np.asarray(map_img).shape[:2]
    scale = side_px / max(h, w)
    if true is not None:
        _polyline(img, true, scale, TRUE_COLOR, 2)
    _polyline(img, est, scale, EST_COLOR, 2)
    viz.caption(img, "estimate (red), truth (green)", 8, 18)
    return img


def animation_frames(map_img: np.ndarray, photos: list[np.ndarray], t: Tracks,
                     side_px: int = PICTURE_SIDE_PX) -> list[np.ndarray]:
    """One picture per frame: the photo above the floorplan with the particles, estimate and truth."""
    out = []
    for k, photo in enumerate(photos):
        img = viz.draw_localization(map_img, float(t.resolution[0]), particles=t.particles[0, k], pose=t.pose[0, k],
                                    true_pose=t.true[0, k] if np.isfinite(t.true[0, k]).all() else None,
                                    photo=photo, max_side=side_px)
        viz.caption(img, f"frame {k + 1}/{len(photos)}  confidence {t.confidence[0, k]:.2f}", 8, img.shape[0] - 8)
        out.append(img)
    return out


def write_gif(path: str, frames: list[np.ndarray]) -> None:
    """An animated GIF (written straight to ``path``: :func:`track_folder` writes in a staging folder)."""
    images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=GIF_FRAME_MS, loop=0)


def records(t: Tracks, threshold: float | None, has_truth: bool) -> list[dict[str, Any]]:
    res = float(t.resolution[0])
    out = []
    xy, th = metrics.pose_errors(t.pose[0], t.true[0], res) if has_truth else (None, None)
    for k in range(t.pose.shape[1]):
        p = t.pose[0, k]
        rec = {"frame": k, "pose": {"x_m": float(p[0]) * res, "y_m": float(p[1]) * res,
                                    "theta_deg": math.degrees(float(p[2]))},
               "pose_px": [float(v) for v in p], "coarse_px": [float(v) for v in t.coarse[0, k]],
               "confidence": float(t.confidence[0, k]), "num_modes": int(t.num_modes[0, k]),
               "latency_ms": float(t.frame_ms[0, k])}
        if threshold is not None:
            rec["confident"] = bool(t.confidence[0, k] >= threshold)
        if has_truth:
            rec.update(true_px=[float(v) for v in t.true[0, k]], xy_error_m=float(xy[k]), theta_error_deg=float(th[k]))
        out.append(rec)
    return out


def read_threshold(path: str | None) -> float | None:
    """The CF2Loc confidence threshold from an ``evaluate --sequences`` summary.json."""
    if not path:
        return None
    try:
        with open(path) as f:
            value = json.load(f)["settings"]["thresholds"][CF2LOC]  # evaluate --sequences writes it
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError("not an evaluate --sequences summary.json with a CF2Loc threshold", path) from None
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        # (NaN fails the range too) a confidence is a share of the particles' weight
        raise InputError(f"the CF2Loc threshold must be null or a confidence in [0, 1], got {value!r:.40}", path)
    return float(value)


def walk_converter(checkpoint: str, ds: SequenceDataset, user: camera.UserCamera | None) -> PhotoConverter:
    """The photo converter of the run ``checkpoint`` for the walk ``ds`` (one sequence) and its camera:
    ``user`` (the flags, which replace the walk's own and say so), else its ``sequence.json``'s, else
    none told. A camera that does not fit the photos is refused here, on the first one, before any
    model loads."""
    walk = ds.sequences[0].camera
    if user is None:
        user = walk or camera.NO_CAMERA
    elif walk is not None:
        user = dataclasses.replace(user, told=dataclasses.replace(user.told, over=walk.told.path))
    convert = PhotoConverter.for_run(checkpoint, user=user)
    convert(ds.frames.scenes[ds.sequences[0].scene_index].image_paths[0])
    return convert


def track_folder(checkpoint: str, seq_dir: str, out_dir: str, overrides: tuple[str, ...] = (), seed: int = 0,
                 calibration: str | None = None, progress: bool = True,
                 side_px: int = PICTURE_SIDE_PX, user: camera.UserCamera | None = None) -> list[dict[str, Any]]:
    """Track the walk in ``seq_dir`` and write the pose records and pictures to ``out_dir``; every photo
    is converted to the model's camera (:mod:`cf2loc_jax.localization.camera`) from the walk's camera:
    ``user`` (the flags), else its ``sequence.json``'s, else none told."""
    validate.at_least(side_px, MIN_PICTURE_PX, "--picture-px")
    if side_px > MAX_PICTURE_PX:
        raise InputError(f"--picture-px must be at most {MAX_PICTURE_PX}, got {side_px}")
    threshold = read_threshold(calibration)
    cfg, hcfg = tracker_configs(overrides)
    if not is_sequence_folder(seq_dir):
        raise InputError("not a walk folder (no odometry.txt); give one walk, e.g. ROOT/<walk> of a sequence root "
                         "(evaluate --sequences ROOT scores a whole split)", seq_dir)
    ds = open_sequences(seq_dir)
    convert = walk_converter(checkpoint, ds, user)
    run = load_run(checkpoint)
    notes: dict[str, None] = {}  # what the conversion said, once per distinct line

    def photo(path: str) -> np.ndarray:
        made = convert(path)
        notes.update(dict.fromkeys(made.notes))
        return made.image

    t = run_sequences(ds, run, (CF2LOC,), cfg, hcfg, batch_size=1, seed=seed, progress=progress,
                      keep_particles=True, photo=photo)[CF2LOC]
    for line in notes:
        print(f"{seq_dir}: {line}", file=sys.stderr)
    has_truth = bool(t.has_truth[0])
    recs = records(t, threshold, has_truth)
    scene = ds.sequences[0].scene_index
    map_img = ds.frames.maps(scene, "file")
    photos = [ds.frames.read_image(int(i)) for i in ds.sequences[0].frame_ids]
    try:  # every output is made before any is written: a failure leaves the folder as it was
        trajectory = trajectory_picture(map_img, float(t.resolution[0]), t.pose[0], t.true[0] if has_truth else None,
                                        side_px)
        frames = animation_frames(map_img, photos, t, side_px)
    except (cv2.error, MemoryError) as e:
        raise InputError(f"--picture-px {side_px}: could not draw the pictures ({str(e).strip().splitlines()[-1][:100]})"
                         "; give a smaller --picture-px", out_dir) from None
    with files.one_generation(out_dir, OUTPUTS) as stage:  # a stopped run leaves the previous outputs whole
        with open(os.path.join(stage, "poses.jsonl"), "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in recs)
        viz.write_png(os.path.join(stage, "trajectory.png"), trajectory)
        write_gif(os.path.join(stage, "particles.gif"), frames)
    return recs


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="python -m cf2loc_jax.track", description="Track a camera walk through a floorplan.")
    p.add_argument("sequence", help="one sequence folder (docs/sequences.md)")
    p.add_argument("--checkpoint", required=True, help="a refiner run (or a stage-1 run: no refinement)")
    p.add_argument("--out", default=None, help="output folder (default: SEQUENCE/track)")
    p.add_argument("--calibration", default=None,
                   help="summary.json of an evaluate --sequences run: marks frames above its confidence threshold")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--picture-px", type=int, default=PICTURE_SIDE_PX, help="longest side of the floorplan in the pictures")
    p.add_argument("--no-progress", action="store_true")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--hfov", type=float, metavar="DEG", help="the photos' horizontal field of view (docs/cameras.md)")
    g.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                   help="the photos' pinhole intrinsics in their pixels (as shown)")
    p.add_argument("--pitch", type=float, metavar="DEG", help="camera tilt, positive looking down (default 0)")
    p.add_argument("--roll", type=float, metavar="DEG", help="camera roll about its viewing axis (default 0)")
    return p


@cli
def main(argv: list[str] | None = None) -> None:
    args, overrides = build_parser().parse_with_overrides(argv)
    out = args.out or os.path.join(args.sequence, "track")
    validate.output_dir(out, "--out")
    validate.at_least(args.picture_px, MIN_PICTURE_PX, "--picture-px")
    if args.picture_px > MAX_PICTURE_PX:
        raise InputError(f"--picture-px must be at most {MAX_PICTURE_PX}, got {args.picture_px}")
    user = None  # no camera flag: the walk's sequence.json camera, if any
    if any(v is not None for v in (args.hfov, args.intrinsics, args.pitch, args.roll)):
        user = camera.check_user_camera(args.hfov, args.intrinsics, args.pitch or 0.0, args.roll or 0.0)
    recs = track_folder(args.checkpoint, args.sequence, out, tuple(overrides), args.seed, args.calibration,
                        not args.no_progress, args.picture_px, user)
    last = recs[-1]
    print(json.dumps({"frames": len(recs), "last": last, "out": out}, indent=1))
