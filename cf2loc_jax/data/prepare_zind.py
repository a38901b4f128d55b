"""Raw ZInD tours -> the ``zind`` dataset layout that the official CF2Loc loader reads.

``python -m cf2loc_jax.data.prepare_zind --raw RAW --out OUT [--partition zind_partition.json]
[--workers K]``

``RAW`` holds one folder per tour (``<tour>/zind_data.json``, ``<tour>/panos/*.jpg``). For every
floor with a metric scale, ``OUT`` gets the official scene (``scripts/prepare_zind.py``)::

    OUT/scene_<tour:04d>_<floor>/map.png               walls 0 on 255, 0.01 m/px
    OUT/scene_<tour:04d>_<floor>/floorplan_semantic.png walls black, doors red, windows blue
    OUT/scene_<tour:04d>_<floor>/rgb/<pano:05d>-<view>.jpg   4 views per panorama, 360x640
    OUT/scene_<tour:04d>_<floor>/poses_map.txt          x_px y_px theta, one line per view
    OUT/scene_<tour:04d>_<floor>/depth40.txt            40 z-depths (m) per view
    OUT/scene_<tour:04d>_<floor>/metadata.json          per-view provenance, frame, layout check
    OUT/split.yaml                                      train / val / test scene lists

Panoramas are numbered in the official order (sorted complete room, partial room, pano name);
views are yaw 0/90/180/270 with ``theta = heading - yaw``. The map frame is
:mod:`cf2loc_jax.data.zind`'s ``consistent`` frame by default (depth40 agrees with the images;
``--frame official`` writes the official script's mirrored frame). ``metadata.json`` records the
median gap between depth40 and the panoramas' own annotated layouts, a check of that convention.

Differences from the official script, on purpose: the semantic map is written next to
``map.png`` (the official raw path writes none; its semantic config reads SemRayLoc's);
walls are drawn through :mod:`cf2loc_jax.floorplan` and door gaps have the annotated width
(the official 12-px carve widens each by ~12 cm); depth40 comes from
:func:`cf2loc_jax.floorplan.rays.depth_columns` (exact grid traversal; rays leaving the map read
``max_depth``); a missing or unreadable panorama is an error (the official skips it).
SemRayLoc's ZInD maps (the source of the paper's data) differ again: no padding, truncated
instead of rounded vertices, 10-px door/window strokes, unpadded ``scene_<tour>_<floor>`` names.

Runs are resumable: each scene is written under ``OUT/.partial/`` and renamed into place with a
``.complete`` marker only when whole, so an interrupted run leaves nothing that looks complete
and the next run skips the scenes already done. ``OUT`` must be new, empty, or this tool's own
(partial) output: only ``split.yaml``, ``.partial/`` and scene folders with the marker; any other
folder (a dataset of another kind, a user's folder) is refused before anything is written. Into
its own output a run adds its scenes: ``split.yaml`` is merged with them (never replaced), and
only this tool's own ``.partial`` leftovers are removed. Bad input (malformed JSON, a tour
without scale, a panorama that is not 2:1 or cannot be read) is one ``error: FILE: problem``
line and exit 2.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import math
import multiprocessing
import os
import shutil
import sys
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from cf2loc_jax.core import errors, validate
from cf2loc_jax.floorplan import rays
from cf2loc_jax.floorplan import plan as fplan
from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.data import zind

SPLITS = ("train", "val", "test")
COMPLETE_MARKER = ".complete"
PARTIAL_DIR = ".partial"
SPLIT_FILE = "split.yaml"
FOREIGN_SHOWN = 3  # entries of a refused --out its error line names


@dataclasses.dataclass(frozen=True)
class PrepareConfig:
    """Every parameter of the conversion; defaults are the official script's."""

    fov_deg: float = zind.DEFAULT_FOV_DEG
    yaws_deg: tuple[float, ...] = zind.DEFAULT_YAWS_DEG
    view_hw: tuple[int, int] = zind.DEFAULT_VIEW_HW
    jpeg_quality: int = 90
    resolution: float = zind.DEFAULT_RESOLUTION
    padding_m: float = zind.DEFAULT_PADDING_M
    wall_thickness_m: float = zind.DEFAULT_WALL_THICKNESS_M
    num_rays: int = rays.DEFAULT_NUM_COLUMNS
    max_depth_m: float = 15.0  # the official ZInD cast (F3Loc's S3D uses 20 m)
    frame: str = "consistent"
    geometry: str = "merger"
    interpolation: str = "cubic"


@dataclasses.dataclass(frozen=True)
class SceneResult:
    scene: str
    views: int
    skipped: bool  # already complete in OUT
    layout_median_err_m: float  # nan when skipped or no layout


def tour_id(folder_name: str) -> str:
    """The official normalisation: numeric tour folders become 4 digits (``000`` -> ``0000``)."""
    try:
        return f"{int(folder_name):04d}"
    except ValueError:
        return folder_name


def scene_name(tour: str, floor: str) -> str:
    """Official scene folder name: ``scene_<tour:04d>_<floor>``."""
    return f"scene_{tour_id(tour)}_{floor}"


def is_complete(scene_dir: Path) -> bool:
    return (scene_dir / COMPLETE_MARKER).is_file()


def _imwrite(path: Path, img: np.ndarray, params: Sequence[int] = ()) -> None:
    if not cv2.imwrite(str(path), img, list(params)):
        raise OSError(f"cannot write {path}")


def _write_scene_files(dst: Path, tour: zind.Tour, floor: zind.Floor, cfg: PrepareConfig) -> SceneResult:
    """Write one scene's files into the (temporary) folder ``dst``."""
    geom = zind.floor_geometry(floor, cfg.geometry, tour.path)
    fp, cam_px = zind.to_floorplan(geom, cfg.frame, cfg.resolution, cfg.padding_m, cfg.wall_thickness_m)
    gray = zind.render_gray(fp)
    _imwrite(dst / "map.png", gray)
    _imwrite(dst / "floorplan_semantic.png", cv2.cvtColor(fplan.render_semantic(fp), cv2.COLOR_RGB2BGR))
    (dst / "rgb").mkdir()
    col_angles = rays.column_angles(cfg.num_rays, cfg.fov_deg)
    poses, layout_depths, samples = [], [], []
    for i, (cam, xy) in enumerate(zip(geom.cameras, cam_px)):
        pano = zind.read_panorama(os.path.join(tour.directory, cam.pano.image_path))
        for j, yaw in enumerate(cfg.yaws_deg):
            view = zind.cut_perspective(pano, yaw, cfg.view_hw, cfg.fov_deg, cfg.interpolation)
            name = f"{i:05d}-{j}.jpg"
            _imwrite(dst / "rgb" / name, view, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
            poses.append((xy[0], xy[1], zind.view_heading(cam.heading, yaw)))
            layout_depths.append(zind.layout_depth_columns(cam, yaw, col_angles))
            samples.append({
                "sample_index": len(samples),
                "image": f"rgb/{name}",
                "source_panorama": cam.pano.image_path,
                "pano_name": cam.pano.name,
                "yaw_degrees": yaw,
                "is_inside": cam.pano.is_inside,
                "is_primary": cam.pano.is_primary,
                "camera_height_m": cam.height_m,
            })
    poses_arr = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    depth = rays.depth_columns(gray, poses_arr, cfg.resolution, cfg.num_rays, cfg.fov_deg, cfg.max_depth_m)
    depth = np.minimum(depth, cfg.max_depth_m)
    with open(dst / "poses_map.txt", "w", encoding="utf-8") as f:
        f.writelines(f"{x:.6f} {y:.6f} {t:.9f}\n" for x, y, t in poses_arr)
    with open(dst / "depth40.txt", "w", encoding="utf-8") as f:
        f.writelines(" ".join(f"{v:.6f}" for v in row) + "\n" for row in depth)
    err = np.abs(depth - np.asarray(layout_depths).reshape(depth.shape))
    err = err[np.isfinite(err)]
    median_err = float(np.median(err)) if err.size else math.nan
    meta = {
        "tour_id": tour_id(os.path.basename(tour.directory)),
        "floor_name": floor.name,
        "map_res": cfg.resolution,
        "fov_degrees": cfg.fov_deg,
        "frame": cfg.frame,
        "geometry": cfg.geometry,
        "max_depth_m": cfg.max_depth_m,
        "map_size_px": [fp.width_px, fp.height_px],
        "layout_check": {
            "depth40_vs_layout_median_abs_m": median_err,
            "depth40_vs_layout_within_0.1m": float(np.mean(err < 0.1)) if err.size else math.nan,
        },
        "samples": samples,
    }
    with open(dst / "metadata.json", "w", encoding="utf-8") as f:
        json.dump(meta, f, indent=2)
    return SceneResult(dst.name, len(samples), False, median_err)


def write_scene(tour: zind.Tour, floor: zind.Floor, out_root: Path, cfg: PrepareConfig) -> SceneResult:
    """Write one floor's scene atomically: build it under ``OUT/.partial``, mark it complete and
    rename it into place. An exception leaves no scene folder behind."""
    name = scene_name(os.path.basename(tour.directory), floor.name)
    final = out_root / name
    tmp = out_root / PARTIAL_DIR / f"{name}.{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        result = _write_scene_files(tmp, tour, floor, cfg)
        (tmp / COMPLETE_MARKER).touch()
        os.replace(tmp, final)  # (prepare_tour refused an existing folder without the marker)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dataclasses.replace(result, scene=name)


def prepare_tour(tour_dir: str | os.PathLike, out_root: str | os.PathLike, cfg: PrepareConfig) -> list[SceneResult]:
    """Write every scaled floor of one tour, skipping scenes that are already complete."""
    out_root = Path(out_root)
    tour = zind.read_tour(Path(tour_dir) / "zind_data.json")
    results = []
    floors = zind.scaled_floors(tour)
    kept = {f.name for f in floors}
    for floor in tour.floors:
        if floor.name not in kept:
            tqdm.write(f"warning: {tour.path}: {floor.name} has no scale or no panorama; skipped", file=sys.stderr)
    for floor in floors:
        name = scene_name(Path(tour_dir).name, floor.name)
        if (out_root / name).exists() and not is_complete(out_root / name):
            raise errors.InputError(f"exists but was not written by prepare_zind (no {COMPLETE_MARKER} marker); "
                                    "move it away, it is not replaced", out_root / name)
        if is_complete(out_root / name):
            with open(out_root / name / "poses_map.txt", encoding="utf-8") as f:
                n = sum(1 for line in f if line.strip())
            results.append(SceneResult(name, n, True, math.nan))
        else:
            results.append(write_scene(tour, floor, out_root, cfg))
    return results


def _init_worker() -> None:
    cv2.setNumThreads(1)  # parallelism comes from the processes


def _worker(tour_dir: str, out_root: str, cfg: PrepareConfig) -> tuple[str, list[SceneResult] | str]:
    """One tour: bad input comes back as its one-line message, bugs still raise."""
    try:
        return tour_dir, prepare_tour(tour_dir, out_root, cfg)
    except errors.InputError as e:
        return tour_dir, str(e)


# --------------------------------------------------------------------------- partition, tours


def load_partition(path: str | os.PathLike) -> dict[str, str]:
    """``zind_partition.json`` (``{"train": [ids], "val": [...], "test": [...]}``) -> tour id -> split."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except OSError as e:
        raise errors.InputError(f"cannot read partition: {e.strerror}", path) from None
    except json.JSONDecodeError as e:
        raise errors.InputError(f"malformed JSON at line {e.lineno} column {e.colno}: {e.msg}", path) from None
    if not isinstance(data, dict) or not any(k in data for k in SPLITS):
        raise errors.InputError(f"expected an object with lists {', '.join(SPLITS)}", path)
    split_of: dict[str, str] = {}
    for split in SPLITS:
        ids = data.get(split, [])
        if not isinstance(ids, list):
            raise errors.InputError(f"{split!r} must be a list of tour ids", path)
        for raw_id in ids:
            tid = tour_id(str(raw_id))
            if tid in split_of:
                raise errors.InputError(f"tour {tid} is in both {split_of[tid]!r} and {split!r}", path)
            split_of[tid] = split
    return split_of


def find_tours(raw: str | os.PathLike) -> list[Path]:
    """Tour folders under ``raw`` (those holding ``zind_data.json``), sorted."""
    raw = Path(raw)
    if not raw.is_dir():
        raise errors.InputError("raw ZInD folder not found", raw)
    tours = sorted(p for p in raw.iterdir() if p.is_dir() and (p / "zind_data.json").is_file())
    if not tours:
        raise errors.InputError("no <tour>/zind_data.json here", raw)
    return tours


@dataclasses.dataclass(frozen=True)
class Summary:
    scenes: dict[str, list[str]]  # split -> scene names written or already complete
    written: int
    skipped: int
    views: int
    failed: dict[str, str]  # tour folder -> one-line error
    layout_median_err_m: float  # median over the scenes written in this run


def prepare(
    raw: str | os.PathLike,
    out: str | os.PathLike,
    partition: str | os.PathLike | None = None,
    workers: int = 1,
    cfg: PrepareConfig = PrepareConfig(),
    skip_invalid: bool = False,
    progress: bool = True,
) -> Summary:
    """Convert every tour of ``raw`` into ``out`` and write ``split.yaml``.

    Tours absent from the partition are left out with a warning (official); without a partition
    every scene is ``train`` (official). Tours with bad input are collected in ``failed``; unless
    ``skip_invalid``, ``split.yaml`` is then not written (it would look complete) and the first
    failure is raised after every other tour is done.
    """
    check_out(Path(out))
    tours = find_tours(raw)
    split_of = load_partition(partition) if partition is not None else None
    warn = lambda msg: tqdm.write(f"warning: {msg}", file=sys.stderr)  # noqa: E731
    if split_of is None:
        warn("no --partition given: every scene goes to 'train'")
    todo = []
    for t in tours:
        if split_of is not None and tour_id(t.name) not in split_of:
            warn(f"tour {t.name} is absent from the partition; skipped")
            continue
        todo.append(t)
    out = Path(out)
    existing = read_existing_splits(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_partial_leftovers(out)
    scenes: dict[str, list[str]] = {s: [] for s in SPLITS}
    failed: dict[str, str] = {}
    results: list[SceneResult] = []
    bar = tqdm(total=len(todo), unit="tour", desc="ZInD", disable=not progress, file=sys.stderr)

    def collect(tour_dir: str, res: list[SceneResult] | str) -> None:
        bar.update(1)
        if isinstance(res, str):
            failed[tour_dir] = res
            if skip_invalid:
                warn(res)
            return
        split = "train" if split_of is None else split_of[tour_id(Path(tour_dir).name)]
        scenes[split] += [r.scene for r in res]
        results.extend(res)

    try:
        if workers <= 1:
            for t in todo:
                collect(*_worker(str(t), str(out), cfg))
        else:
            ctx = multiprocessing.get_context("spawn")
            with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker) as pool:
                futures = [pool.submit(_worker, str(t), str(out), cfg) for t in todo]
                try:
                    for fut in cf.as_completed(futures):
                        collect(*fut.result())
                except BaseException:  # interrupted, or a bug: do not start the queued tours
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    finally:
        bar.close()
        try:
            (out / PARTIAL_DIR).rmdir()
        except OSError:
            pass  # absent, or still holds an interrupted scene (cleared by the next run)
    for s in SPLITS:
        scenes[s].sort()
    errs = [r.layout_median_err_m for r in results if not r.skipped and math.isfinite(r.layout_median_err_m)]
    summary = Summary(
        scenes=scenes,
        written=sum(not r.skipped for r in results),
        skipped=sum(r.skipped for r in results),
        views=sum(r.views for r in results),
        failed=failed,
        layout_median_err_m=float(np.median(errs)) if errs else math.nan,
    )
    if failed and not skip_invalid:
        if len(failed) == 1:
            raise errors.InputError(next(iter(failed.values())))
        for msg in failed.values():
            print(f"error: {msg}", file=sys.stderr)
        raise errors.InputError(f"{len(failed)} tours failed (listed above); split.yaml not written")
    plan_geometry.write_text_atomic(out / "split.yaml", yaml.safe_dump(merge_splits(existing, scenes, out), sort_keys=False))
    return summary


def check_out(out: Path) -> None:
    """``--out`` is creatable, or an empty folder, or this tool's own (partial) output: nothing
    in it but ``split.yaml``, ``.partial/`` and scene folders with the ``.complete`` marker (and
    one of the last two). Anything else is another dataset or a user's folder: refused, so that
    no split.yaml of theirs is rewritten and no scene is added to it."""
    validate.output_dir(str(out), "--out")
    if not out.is_dir():
        return
    entries = sorted(os.listdir(out))
    own = [e for e in entries if e == PARTIAL_DIR or is_complete(out / e)]
    foreign = [e for e in entries if e not in own and e != SPLIT_FILE]
    if foreign:
        shown = ", ".join(foreign[:FOREIGN_SHOWN]) + (", ..." if len(foreign) > FOREIGN_SHOWN else "")
        why = f"it holds {shown}, which prepare_zind did not write (no {COMPLETE_MARKER} marker)"
    elif entries and not own:
        why = f"it holds a {SPLIT_FILE} but no scene prepare_zind wrote"
    else:
        return
    raise errors.InputError(f"--out is another dataset or folder: {why}; give a new or empty folder, or one "
                            "this tool wrote", out)


def read_existing_splits(out: Path) -> dict[str, list[str]]:
    """The ``split.yaml`` already in ``out`` (validated), or ``{}``."""
    from cf2loc_jax.data.layouts import read_splits

    return read_splits(out / SPLIT_FILE) if (out / SPLIT_FILE).exists() else {}


def merge_splits(existing: dict[str, list[str]], new: dict[str, list[str]], out: Path) -> dict[str, list[str]]:
    """``existing`` with ``new``'s scenes added to their splits (other splits and scenes kept);
    a scene the two put in different splits is an error, so nothing leaks between them."""
    split_of = {s: name for name, scenes in existing.items() for s in scenes}
    merged = {name: list(scenes) for name, scenes in existing.items()}
    for name, scenes in new.items():
        for s in scenes:
            if split_of.get(s, name) != name:
                raise errors.InputError(f"scene {s} is in split {split_of[s]!r} of the existing split.yaml, "
                                        f"this run puts it in {name!r}; split.yaml not changed", out / "split.yaml")
        kept = merged.setdefault(name, [])
        kept += sorted(s for s in set(scenes) if s not in kept)
    return merged


def remove_partial_leftovers(out: Path) -> None:
    """Delete what an interrupted run of this tool left in ``OUT/.partial`` (``<scene>.<pid>``
    folders), nothing else."""
    partial = out / PARTIAL_DIR
    if not partial.is_dir():
        return
    for entry in partial.iterdir():
        stem, _, pid = entry.name.rpartition(".")
        if entry.is_dir() and stem.startswith("scene_") and pid.isdigit():
            shutil.rmtree(entry, ignore_errors=True)


# --------------------------------------------------------------------------- CLI


def build_parser() -> errors.ArgumentParser:
    d = PrepareConfig()
    p = errors.ArgumentParser(
        prog="python -m cf2loc_jax.data.prepare_zind",
        description="Convert raw ZInD tours into the CF2Loc 'zind' dataset layout.",
    )
    p.add_argument("--raw", required=True, type=Path, help="folder of raw tours (<tour>/zind_data.json)")
    p.add_argument("--out", required=True, type=Path, help="output dataset root")
    p.add_argument("--partition", type=Path, help="zind_partition.json (official 1260/157/158 homes)")
    p.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1), help="processes (default: all cores)")
    p.add_argument("--frame", choices=zind.FRAMES, default=d.frame,
                   help="map frame: 'consistent' (depth agrees with the images) or the official mirrored one")
    p.add_argument("--geometry", choices=zind.GEOMETRY_SOURCES, default=d.geometry,
                   help="room layouts: merger layout_complete (official) or the final redraw")
    p.add_argument("--interpolation", choices=sorted(zind.INTERPOLATIONS), default=d.interpolation)
    p.add_argument("--fov", type=float, default=d.fov_deg, help="horizontal field of view, degrees")
    p.add_argument("--yaws", type=float, nargs="+", default=list(d.yaws_deg), help="view yaws, degrees")
    p.add_argument("--image-size", type=int, nargs=2, default=list(d.view_hw), metavar=("H", "W"))
    p.add_argument("--jpeg-quality", type=int, default=d.jpeg_quality)
    p.add_argument("--resolution", type=float, default=d.resolution, help="map metres per pixel")
    p.add_argument("--padding-m", type=float, default=d.padding_m)
    p.add_argument("--wall-thickness-m", type=float, default=d.wall_thickness_m)
    p.add_argument("--max-depth-m", type=float, default=d.max_depth_m)
    p.add_argument("--skip-invalid", action="store_true",
                   help="leave tours with bad input out of split.yaml instead of failing (exit 0)")
    p.add_argument("--no-progress", action="store_true")
    return p


@errors.cli
def main(argv: Sequence[str] | None = None) -> None:
    parser = build_parser()
    a = parser.parse_args(argv)
    if a.workers < 1:
        parser.error("--workers must be >= 1")
    for name, v in (("--fov", a.fov), ("--resolution", a.resolution), ("--max-depth-m", a.max_depth_m)):
        if not (math.isfinite(v) and v > 0):
            parser.error(f"{name} must be positive")
    if not 0 < a.fov < 180:
        parser.error("--fov must lie in (0, 180)")
    if min(a.image_size) < 2:
        parser.error("--image-size must be at least 2 x 2")
    if not 0 <= a.jpeg_quality <= 100:
        parser.error("--jpeg-quality must lie in 0..100")
    if not (a.padding_m >= 0 and a.wall_thickness_m >= 0 and math.isfinite(a.padding_m + a.wall_thickness_m)):
        parser.error("--padding-m and --wall-thickness-m must be finite and >= 0")
    validate.finite_all(a.yaws, "--yaws")
    cfg = PrepareConfig(
        fov_deg=a.fov, yaws_deg=tuple(a.yaws), view_hw=tuple(a.image_size), jpeg_quality=a.jpeg_quality,
        resolution=a.resolution, padding_m=a.padding_m, wall_thickness_m=a.wall_thickness_m,
        max_depth_m=a.max_depth_m, frame=a.frame, geometry=a.geometry, interpolation=a.interpolation,
    )
    s = prepare(a.raw, a.out, a.partition, a.workers, cfg, a.skip_invalid, progress=not a.no_progress)
    counts = ", ".join(f"{k} {len(v)}" for k, v in s.scenes.items())
    print(f"{a.out}: {s.written} scenes written, {s.skipped} already complete, {s.views} views ({counts}); "
          f"depth40 vs annotated layout: median |err| {s.layout_median_err_m:.3f} m"
          + (f"; {len(s.failed)} tour(s) skipped as invalid" if s.failed else ""))


if __name__ == "__main__":
    main()
