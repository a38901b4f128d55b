"""CLI: ``python -m cf2loc_jax.synthetic --out DIR --scenes N --views-per-scene M ...``.

``--floorplan PLAN.json [PLAN2.json ... | DIR]`` renders your own plans instead of random houses:
one scene per plan (``--scenes`` may be left out), split by plan (``--val-fraction 0
--test-fraction 1`` makes a test set of them all).
"""

from __future__ import annotations

import dataclasses
import sys

from cf2loc_jax.core import errors
from cf2loc_jax.synthetic.houses import PRESETS
from cf2loc_jax.synthetic.render import Camera
from cf2loc_jax.synthetic.writer import S3D_TEST_FRACTION, S3D_VAL_FRACTION, DatasetSpec, plan_paths, write_dataset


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
    p.add_argument("--preset", choices=sorted(PRESETS), default="default",
                   help="house complexity: default (2-12 rooms, issue 2) or small (2-4 rooms, quick datasets)")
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
    p.add_argument("--no-progress", action="store_true")
    return p


def spec_from_args(a) -> DatasetSpec:
    house = PRESETS[a.preset]
    over = {}
    if a.min_rooms is not None:
        over["min_rooms"] = a.min_rooms
    if a.max_rooms is not None:
        over["max_rooms"] = a.max_rooms
    if a.symmetric_share is not None:
        over["symmetric_share"] = a.symmetric_share
    if a.max_furniture is not None:
        if a.max_furniture < 0:
            raise errors.InputError(f"--max-furniture must be >= 0, got {a.max_furniture}")
        lo = min(house.furniture_per_room[0], a.max_furniture)
        over["furniture_per_room"] = (lo, a.max_furniture)
    house = dataclasses.replace(house, **over)
    camera = Camera(height_px=a.image_size[0], width_px=a.image_size[1], fov_deg=a.fov)
    plans = plan_paths(a.floorplan) if a.floorplan else ()
    if a.scenes is None and not plans:
        raise errors.InputError("--scenes is required (unless --floorplan gives the plans)")
    return DatasetSpec(scenes=len(plans) if a.scenes is None else a.scenes, views_per_scene=a.views_per_scene,
                       seed=a.seed, camera=camera, house=house, val_fraction=a.val_fraction,
                       test_fraction=a.test_fraction, floorplans=plans).check()


@errors.cli
def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    spec = spec_from_args(a)
    summary = write_dataset(a.out, spec, workers=a.workers, overwrite=a.overwrite, progress=not a.no_progress)
    s = summary["splits"]
    print(f"wrote {summary['images']} images in {summary['scenes']} scenes to {summary['out']} "
          f"(train {s['train']}, val {s['val']}, test {s['test']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
