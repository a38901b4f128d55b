"""Integrity report of a dataset on disk: ``python -m cf2loc_jax.data.check ROOT --layout L``.

Checks every scene of every split in ``split.yaml`` (or one ``--split``): missing or unreadable
files (every image is decoded; ``--quick`` reads headers only), truncated or non-numeric lines, NaN poses,
count mismatches between images, poses, depth rows (and semantic rays), depth rows whose width
is not ``--num-rays``, poses outside the map or on a wall pixel (gray value < 128, the official
ZInD ray-cast threshold; the ``wall`` class for colour maps), and split entries without a folder
(``--skip-missing-scenes`` counts them as skipped instead, as training and evaluation with
``config.dataset.skip_missing_scenes`` do).
A split whose folders hold ``odometry.txt`` is a sequence split (docs/sequences.md): every folder
needs odometry with frames - 1 lines of finite numbers, a floorplan, and (with ground truth)
frames in the free space and steps that do not cross a wall (:mod:`cf2loc_jax.data.sequences`).
Prints one table row per finding; exit 0 when clean, 2 otherwise.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
import sys
from pathlib import Path
from typing import Sequence

from tqdm import tqdm

from cf2loc_jax.core import errors, validate
from cf2loc_jax.data.layouts import (
    FrameDataset,
    Problem,
    get_layout,
    image_size,
    pose_problems,
    read_rgb,
    read_splits,
    scan_split,
)
from cf2loc_jax.data.sequences import ScannedSequence, is_sequence_folder, scan_sequences, sequence_problems

DEFAULT_NUM_RAYS = 40


@dataclasses.dataclass
class Report:
    """What :func:`check_dataset` found."""

    root: str
    layout: str
    splits: list[str]
    scenes: int = 0
    frames: int = 0
    rows: list[tuple[str, Problem]] = dataclasses.field(default_factory=list)
    skipped: list[str] = dataclasses.field(default_factory=list)  # listed folders that do not exist, skipped

    @property
    def clean(self) -> bool:
        return not self.rows

    def table(self) -> str:
        """The findings as an aligned text table (split, scene, where, problem)."""
        head = ("split", "scene", "where", "problem")
        body = []
        for split, p in self.rows:
            where = _relative(p.path, self.root) + (f":{p.line}" if p.line is not None else "")
            body.append((split, p.scene, where, p.message))
        widths = [max(len(r[i]) for r in [head, *body]) for i in range(3)]
        fmt = lambda r: "  ".join(c.ljust(w) for c, w in zip(r[:3], widths)) + "  " + r[3]  # noqa: E731
        return "\n".join([fmt(head), fmt(tuple("-" * w for w in widths) + ("-" * 7,))] + [fmt(r) for r in body])

    def summary(self) -> str:
        verdict = "clean" if self.clean else f"{len(self.rows)} problem{'s' * (len(self.rows) != 1)}"
        skipped = f" ({len(self.skipped)} listed folders that do not exist skipped)" if self.skipped else ""
        return (f"{self.root} ({self.layout}; splits {', '.join(self.splits)}): "
                f"{self.scenes} scenes, {self.frames} frames indexed{skipped}: {verdict}")


def _relative(path: str, root: str) -> str:
    try:
        return os.path.relpath(path, root)
    except ValueError:
        return path


def _verify_image(path: str, scene: str, decode: bool) -> Problem | None:
    try:
        read_rgb(path) if decode else image_size(Path(path))
    except errors.InputError as e:
        return Problem(scene, path, e.message)
    return None


def check_dataset(
    root: str | os.PathLike,
    layout: str,
    splits: Sequence[str] | None = None,
    split_file: str | os.PathLike | None = None,
    resolution: float | None = None,
    decode_images: bool = True,
    num_rays: int = DEFAULT_NUM_RAYS,
    workers: int = 4,
    progress: bool = True,
    skip_missing: bool = False,
) -> Report:
    """Scan a dataset and collect every problem (see the module docstring); ``skip_missing``
    lists split entries without a folder in ``Report.skipped`` instead of as problems.

    Bad input that prevents any check (unknown layout, no root, no or invalid split file, an
    unknown split) raises :class:`~cf2loc_jax.core.errors.InputError`.
    """
    spec = get_layout(layout)
    root = Path(root)
    split_path = Path(split_file) if split_file is not None else root / "split.yaml"
    if not root.is_dir():
        raise errors.InputError("dataset root is not a folder", root)
    defined = read_splits(split_path)
    names = list(splits) if splits else list(defined)
    report = Report(str(root), spec.name, names)
    bar = (lambda s: tqdm(s, desc="index", unit="scene", leave=False)) if progress else None
    pool = concurrent.futures.ThreadPoolExecutor(max(1, workers))
    try:
        for split in names:
            sequences: dict[str, ScannedSequence] = {}
            if any(is_sequence_folder(root / name) for name in defined.get(split, [])):
                found_seqs, missing, problems = scan_sequences(root, spec, split, split_path, resolution, bar)
                sequences = {s.scene.name: s for s in found_seqs}
                scenes = [s.scene for s in found_seqs]
            else:
                scenes, missing, problems = scan_split(root, spec, split, split_path, resolution, bar)
            for name in missing:
                if skip_missing:
                    report.skipped.append(name)
                else:
                    report.rows.append((split, Problem(name, str(root / name),
                                                       f"listed in {split_path.name} but the folder is missing")))
            report.rows += [(split, p) for p in problems]
            if not scenes:
                continue
            ds = FrameDataset(root, spec, split, scenes, map_cache_size=1, check_poses=False)  # reported below
            report.scenes += len(scenes)
            report.frames += len(ds)
            for i, scene in enumerate(tqdm(scenes, desc=f"check {split}", unit="scene", disable=not progress)):
                found: list[Problem] = []
                if scene.depth.shape[1] != num_rays:
                    found.append(Problem(scene.name, str(Path(scene.dir) / spec.depth_file),
                                         f"depth rows have {scene.depth.shape[1]} values, expected {num_rays}"))
                try:
                    gray = ds.maps(i, "gray")
                    labels = ds.maps(i, "labels")
                except errors.InputError as e:
                    found.append(Problem(scene.name, e.path or scene.map_path, e.message))
                else:
                    found += pose_problems(scene, gray, labels, ds.maps(i, "file").ndim == 3)
                    if scene.name in sequences:
                        found += sequence_problems(sequences[scene.name], gray)
                n = len(scene)
                found += [p for p in pool.map(_verify_image, scene.image_paths, [scene.name] * n, [decode_images] * n) if p]
                report.rows += [(split, p) for p in found]
    finally:
        pool.shutdown()
    return report


def build_parser() -> errors.ArgumentParser:
    p = errors.ArgumentParser(prog="python -m cf2loc_jax.data.check", description=__doc__.splitlines()[0])
    p.add_argument("root", help="dataset root (the folder that holds split.yaml and the scene folders)")
    p.add_argument("--layout", required=True, help="s3d, gibson, zind or semrayloc")
    p.add_argument("--split", action="append", help="check only this split (repeatable; default: all)")
    p.add_argument("--split-file", help="split.yaml outside the root (SemRayLoc keeps its own)")
    p.add_argument("--resolution", type=float, help="map m/px, overriding the layout's")
    p.add_argument("--num-rays", type=int, default=DEFAULT_NUM_RAYS, help="expected depth values per row")
    p.add_argument("--quick", action="store_true", help="read image headers only, do not decode every image")
    p.add_argument("--workers", type=int, default=4, help="threads decoding images")
    p.add_argument("--skip-missing-scenes", action="store_true",
                   help="split entries without a folder are skipped, not problems "
                        "(config.dataset.skip_missing_scenes of train and evaluate)")
    return p


def check_args(args) -> None:
    """Numbers the checks depend on (a NaN resolution would make every pose 'clean')."""
    if args.resolution is not None:
        validate.positive(args.resolution, "--resolution")
    validate.at_least(args.num_rays, 1, "--num-rays")
    validate.at_least(args.workers, 1, "--workers")


@errors.cli
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    check_args(args)
    report = check_dataset(args.root, args.layout, args.split, args.split_file, args.resolution,
                           decode_images=not args.quick, num_rays=args.num_rays, workers=args.workers,
                           progress=sys.stderr.isatty(), skip_missing=args.skip_missing_scenes)
    if report.rows:
        print(report.table())
    print(report.summary())
    return 0 if report.clean else errors.EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
