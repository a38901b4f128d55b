"""CLI: ``python -m cf2loc_jax.synthetic --out DIR --scenes N --views-per-scene M ...``.

``--floorplan PLAN.json [PLAN2.json ... | DIR]`` renders your own plans instead of random houses:
one scene per plan (``--scenes`` may be left out), split by plan (``--val-fraction 0
--test-fraction 1`` makes a test set of them all).

``--trajectories N --frames F`` also writes, per scene of ``--trajectory-splits``, N camera walks
of F frames with their odometry under ``OUT/sequences/`` (docs/sequences.md).
"""

from __future__ import annotations

import dataclasses
import math
import sys

from cf2loc_jax.core import errors
from cf2loc_jax.synthetic.houses import PRESETS, HouseConfig
from cf2loc_jax.synthetic.render import Camera
from cf2loc_jax.synthetic.trajectories import OdometryNoise, TrajectoryConfig
from cf2loc_jax.synthetic.writer import (S3D_TEST_FRACTION, S3D_VAL_FRACTION, DatasetSpec, check_out, plan_paths,
                                         write_dataset)


def build_parser() -> errors.ArgumentParser:
    p = errors.ArgumentParser(prog="python -m cf2loc_jax.synthetic",
                              description="Write a synthetic dataset in the Structured3D F3Loc layout.")
    p.add_argument("--out", required=True, help="output folder (must be empty or absent unless --overwrite)")
    p.add_argument("--scenes", type=int, help="number of houses (with --floorplan: the number of plans, may be left out)")
    p.add_argument("--views-per-scene", type=int, required=True, help="photos per house")
    p.add_argument("--image-size", type=int, nargs=2, default=(360, 640), metavar=("H", "W"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="processes (the output does not depend on it)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--preset", default="default", metavar="NAME[:W],...",
                   help="house generator preset: default (2-12 rooms, issue 2), small (2-4 rooms, quick datasets) "
                        "or apartment (a hall from the entrance, 4-9 rooms, 40-120 m2); a mixture as "
                        "NAME:WEIGHT,... (e.g. small:3,apartment:1), each scene drawing one")
    p.add_argument("--min-rooms", type=int, help="override the preset's minimum number of rooms")
    p.add_argument("--max-rooms", type=int, help="override the preset's maximum number of rooms")
    p.add_argument("--symmetric-share", type=float, help="share of houses made of two symmetric copies")
    p.add_argument("--max-furniture", type=int, help="at most this many furniture boxes per room (0 = none)")
    p.add_argument("--floorplan", metavar="JSON|DIR", nargs="+",
                   help="render these floorplans (docs/floorplan_schema.md; a folder: its *.json) instead of "
                        "random houses, one scene per plan")
    p.add_argument("--fov", type=float, default=80.0, help="horizontal field of view in degrees")
    p.add_argument("--val-fraction", type=float, default=S3D_VAL_FRACTION)
    p.add_argument("--test-fraction", type=float, default=S3D_TEST_FRACTION)
    t = p.add_argument_group("camera walks (docs/sequences.md)")
    t.add_argument("--trajectories", type=int, default=0, metavar="N",
                   help="camera walks per scene of --trajectory-splits, written to OUT/sequences (default 0: none)")
    t.add_argument("--frames", type=int, default=TrajectoryConfig.frames, metavar="F", help="frames per walk")
    t.add_argument("--trajectory-splits", default=",".join(TrajectoryConfig.splits), metavar="SPLITS",
                   help="comma list of the splits whose scenes get walks (default %(default)s)")
    t.add_argument("--step-m", type=float, nargs=2, default=TrajectoryConfig.step_m, metavar=("MIN", "MAX"),
                   help="straight-line distance between consecutive frames, drawn uniformly (default 0.2 0.5)")
    t.add_argument("--kidnap-share", type=float, default=0.0, metavar="P",
                   help="share of the walks that jump to a random pose in another room mid-walk (default 0)")
    noise = OdometryNoise()
    t.add_argument("--odometry-translation-noise", type=float, nargs=2, metavar=("REL", "ABS_M"),
                   default=(noise.trans_rel, noise.trans_abs_m),
                   help="per-step sigma of dx and dy: REL * distance + ABS_M (default 0.05 0.01)")
    t.add_argument("--odometry-rotation-noise", type=float, nargs=3, metavar=("REL", "PER_M", "ABS_DEG"),
                   default=(noise.rot_rel, noise.rot_per_m, math.degrees(noise.rot_abs_rad)),
                   help="per-step sigma of dtheta: REL * |dtheta| + PER_M (rad/m) * distance + ABS_DEG "
                        "(default 0.05 0 1)")
    t.add_argument("--odometry-bias", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("DX_M", "DY_M", "DTHETA_DEG"), help="constant error added to every step (default 0)")
    p.add_argument("--no-progress", action="store_true")
    return p


def trajectories_from_args(a) -> TrajectoryConfig:
    """The walk settings of the command line (checked by :meth:`TrajectoryConfig.check`)."""
    (t_rel, t_abs), (r_rel, r_per_m, r_abs) = a.odometry_translation_noise, a.odometry_rotation_noise
    bx, by, bt = a.odometry_bias
    odometry = OdometryNoise(trans_rel=t_rel, trans_abs_m=t_abs, rot_rel=r_rel, rot_per_m=r_per_m,
                             rot_abs_rad=math.radians(r_abs), bias=(bx, by, math.radians(bt)))
    splits = tuple(s.strip() for s in a.trajectory_splits.split(","))
    return TrajectoryConfig(walks=a.trajectories, frames=a.frames, splits=splits, step_m=tuple(a.step_m),
                            kidnap_share=a.kidnap_share, odometry=odometry)


def parse_presets(text: str) -> list[tuple[float, str]]:
    """``--preset``: ``NAME`` or ``NAME:WEIGHT,...`` -> ``[(weight, name), ...]`` (weights > 0)."""
    out = []
    for item in text.split(","):
        name, _, weight = item.strip().partition(":")
        if name not in PRESETS:
            raise errors.InputError(f"--preset: unknown preset {name!r} (choose from {', '.join(sorted(PRESETS))})")
        try:
            w = float(weight) if weight else 1.0
        except ValueError:
            raise errors.InputError(f"--preset: the weight of {name} must be a number, got {weight!r}") from None
        if not (math.isfinite(w) and w > 0):
            raise errors.InputError(f"--preset: the weight of {name} must be > 0, got {weight}")
        out.append((w, name))
    if len({n for _, n in out}) != len(out):
        raise errors.InputError(f"--preset names a preset twice: {text}")
    return out


def spec_from_args(a) -> DatasetSpec:
    presets = parse_presets(a.preset)
    over = {}
    if a.min_rooms is not None:
        over["min_rooms"] = a.min_rooms
    if a.max_rooms is not None:
        over["max_rooms"] = a.max_rooms
    if a.symmetric_share is not None:
        over["symmetric_share"] = a.symmetric_share
    if a.max_furniture is not None and a.max_furniture < 0:
        raise errors.InputError(f"--max-furniture must be >= 0, got {a.max_furniture}")
    mix = tuple((w, _overridden(PRESETS[name], over, a.max_furniture)) for w, name in presets)
    house = mix[0][1]
    camera = Camera(height_px=a.image_size[0], width_px=a.image_size[1], fov_deg=a.fov)
    plans = plan_paths(a.floorplan) if a.floorplan else ()
    if a.scenes is None and not plans:
        raise errors.InputError("--scenes is required (unless --floorplan gives the plans)")
    return DatasetSpec(scenes=len(plans) if a.scenes is None else a.scenes, views_per_scene=a.views_per_scene,
                       seed=a.seed, camera=camera, house=house, val_fraction=a.val_fraction,
                       test_fraction=a.test_fraction, floorplans=plans,
                       trajectories=trajectories_from_args(a), house_mix=mix if len(mix) > 1 else ()).check()


def _overridden(house: HouseConfig, over: dict, max_furniture: int | None) -> HouseConfig:
    """A preset with the command line's overrides (--min-rooms, ..., --max-furniture)."""
    if max_furniture is not None:
        over = dict(over, furniture_per_room=(min(house.furniture_per_room[0], max_furniture), max_furniture))
    return dataclasses.replace(house, **over)


@errors.cli
def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    check_out(a.out, a.overwrite)  # before the plans are read or anything is generated
    spec = spec_from_args(a)
    summary = write_dataset(a.out, spec, workers=a.workers, overwrite=a.overwrite, progress=not a.no_progress)
    s = summary["splits"]
    print(f"wrote {summary['images']} images in {summary['scenes']} scenes to {summary['out']} "
          f"(train {s['train']}, val {s['val']}, test {s['test']})")
    if summary["sequences"]:
        print(f"wrote {summary['sequences']} camera walks ({summary['frames']} frames) to "
              f"{summary['out']}/sequences")
    return 0


if __name__ == "__main__":
    sys.exit(main())
