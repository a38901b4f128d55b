"""Write synthetic datasets in the Structured3D F3Loc layout (REFERENCE.md §2).

::

    OUT/split.yaml                  train / val / test lists of scene_XXXXX (contiguous, like S3D;
                                    with user floorplans scene i is plan i, split by plan)
    OUT/generator.json              the command's settings (seed, sizes, configs)
    OUT/scene_XXXXX/imgs/NNN.png    RGB photos
    OUT/scene_XXXXX/map.png         walls 0 on 255, 1-px lines, 0.02 m/px
    OUT/scene_XXXXX/floorplan_semantic.png   SemRayLoc colours, same raster as map.png
    OUT/scene_XXXXX/poses_map.txt   x_px y_px theta roll pitch   (one line per image)
    OUT/scene_XXXXX/depth40.txt     40 floorplan z-depths (m) per image: F3Loc's rays on map.png
    OUT/scene_XXXXX/semantic40.txt  40 ray labels per image (1 wall, 2 door, 3 window)
    OUT/scene_XXXXX/scene.json      vector floorplan (schema of cf2loc_jax.floorplan) + furniture,
                                    materials, symmetry and per-view camera conditions
    OUT/sequences/                  with --trajectories: camera walks, a dataset root of its own
                                    (docs/sequences.md): split.yaml, one S3D scene folder per walk
                                    (scene_XXXXX_tNN) plus odometry.txt and sequence.json

Scene ``i`` is a pure function of (seed, i, settings): its random stream is
``SeedSequence(seed, spawn_key=(i,))``, so the files are byte-identical for any ``--workers``; walk
``t`` of scene ``i`` draws from ``spawn_key=(i, WALK_STREAM, t)`` and its odometry noise from
``(i, NOISE_STREAM, t)``, so walks leave the single views unchanged and a different noise leaves
the walks unchanged.
Everything is written into a temporary sibling folder that is renamed to ``OUT`` at the end.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import multiprocessing as mp
import os
import shutil
import tempfile
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from cf2loc_jax.core import validate
from cf2loc_jax.data.sequences import ODOMETRY_FILE, ODOMETRY_HEADER, SEQUENCE_FILE, SEQUENCE_FORMAT
from cf2loc_jax.floorplan import rays
from cf2loc_jax.core.errors import InputError, InputErrors, ignore_interrupt
from cf2loc_jax.floorplan.plan import Floorplan, render_semantic
from cf2loc_jax.floorplan.geometry import render_gray
from cf2loc_jax.synthetic.houses import House, HouseConfig, generate_house, house_from_floorplan
from cf2loc_jax.synthetic.poses import PoseConfig, sample_poses
from cf2loc_jax.synthetic.render import Camera, SceneGeometry, ViewConfig, render_view
from cf2loc_jax.synthetic.trajectories import (
    TrajectoryConfig, WalkSpace, render_walk, sample_walk, true_steps_m, walk_conditions,
)

SCENE_FORMAT = "cf2loc-synthetic-scene"
SEQUENCES_DIR = "sequences"
WALK_STREAM, NOISE_STREAM = 1, 2  # spawn-key tags of a walk's random streams
# Structured3D's split: scenes 0-2999 train, 3000-3249 val, 3250-3499 test.
S3D_VAL_FRACTION = 250 / 3500
S3D_TEST_FRACTION = 250 / 3500
PLAN_CACHE_SIZE = 4096  # validated user plans kept per process (each plan's warnings are logged once)
SHARE_EPS = 1e-9  # split shares below this count as zero (float sums of fractions)
# Fastest lossless setting measured on noisy renders (about 10 ms for 640x360, ~300 KB).
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
              cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """Everything that determines a dataset's bytes."""

    scenes: int
    views_per_scene: int
    seed: int = 0
    camera: Camera = Camera()
    house: HouseConfig = HouseConfig()
    view: ViewConfig = ViewConfig()
    poses: PoseConfig = PoseConfig()
    val_fraction: float = S3D_VAL_FRACTION
    test_fraction: float = S3D_TEST_FRACTION
    floorplans: tuple[str, ...] = ()  # user floorplan JSONs: scene i is floorplans[i]
    trajectories: TrajectoryConfig = TrajectoryConfig()  # camera walks (walks=0: none)
    # A mixture of house configs ``((weight, config), ...)``: each scene draws one by weight from
    # a stream of its own (:func:`house_config`); empty: ``house`` for every scene.
    house_mix: tuple[tuple[float, HouseConfig], ...] = ()

    def check(self) -> "DatasetSpec":
        if self.scenes < 1:
            raise InputError(f"--scenes must be >= 1, got {self.scenes}")
        if self.floorplans and self.scenes != len(self.floorplans):
            raise InputError(f"--scenes {self.scenes} does not match the {len(self.floorplans)} floorplans "
                             "(one scene per plan: leave --scenes out)")
        if self.views_per_scene < 1:
            raise InputError(f"--views-per-scene must be >= 1, got {self.views_per_scene}")
        if self.camera.height_px < 8 or self.camera.width_px < 8:
            raise InputError(f"--image-size must be at least 8 x 8, got {self.camera.height_px} {self.camera.width_px}")
        if not 1.0 <= self.camera.fov_deg <= 170.0:
            raise InputError(f"--fov must lie in [1, 170] degrees, got {self.camera.fov_deg}")
        if self.seed < 0:
            raise InputError(f"--seed must be >= 0, got {self.seed}")
        for name, v in (("val", self.val_fraction), ("test", self.test_fraction)):
            if not 0.0 <= v <= 1.0:
                raise InputError(f"--{name}-fraction must lie in [0, 1], got {v}")
        if self.val_fraction + self.test_fraction > 1.0 + SHARE_EPS:
            raise InputError(f"--val-fraction + --test-fraction must be at most 1, got "
                             f"{self.val_fraction} + {self.test_fraction}")
        splits = split_scenes(self.scenes, self.val_fraction, self.test_fraction)
        shares = {"train": 1.0 - self.val_fraction - self.test_fraction, "val": self.val_fraction,
                  "test": self.test_fraction}
        empty = [k for k in ("train", "val", "test") if shares[k] > SHARE_EPS and not splits[k]]
        if empty:
            what = " and ".join(f"{k} ({shares[k]:.3g})" for k in empty)
            raise InputError(f"{self.scenes} scene{'s' * (self.scenes != 1)} leave{'s' * (self.scenes == 1)} "
                             f"the {what} split{'s' * (len(empty) > 1)} without a scene: give more scenes "
                             "(plans) or set those fractions to 0 (e.g. --val-fraction 0 --test-fraction 1 "
                             "for a test set)")
        self.house.check()
        for w, cfg in self.house_mix:
            if not (math.isfinite(w) and w > 0):
                raise InputError(f"--preset weights must be > 0, got {w:g}")
            cfg.check()
        self.trajectories.check()
        if self.trajectories.walks and not any(splits[k] for k in self.trajectories.splits):
            raise InputError(f"--trajectory-splits {','.join(self.trajectories.splits)} hold no scene")
        load_floorplans(self.floorplans)
        return self

    def to_dict(self) -> dict:
        """The settings as generator.json records them (without walks: as before walks existed)."""
        d = dataclasses.asdict(self)
        if not self.trajectories.walks:
            del d["trajectories"]
        if not self.house_mix:
            del d["house_mix"]
        return d


def split_scenes(n: int, val_fraction: float, test_fraction: float) -> dict[str, list[str]]:
    """Contiguous train / val / test ranges (Structured3D style, test last): a split with a
    positive fraction gets at least one scene while there are scenes left (test first, then
    val); :meth:`DatasetSpec.check` refuses fractions that leave a split empty."""
    n_test = min(n, max(1 if test_fraction > 0 else 0, int(round(n * test_fraction))))
    n_val = min(n - n_test, max(1 if val_fraction > 0 else 0, int(round(n * val_fraction))))
    n_train = n - n_val - n_test
    names = [scene_name(i) for i in range(n)]
    return {"train": names[:n_train], "val": names[n_train:n_train + n_val], "test": names[n_train + n_val:]}


def scene_name(i: int) -> str:
    return f"scene_{i:05d}"


def scene_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))


MIX_STREAM = 29  # the spawn key of the mixture's draw: the scene's own stream is left as it was


def house_config(spec: DatasetSpec, index: int) -> HouseConfig:
    """The house config of scene ``index``: ``spec.house``, or one of ``spec.house_mix`` drawn by
    weight from a stream of its own (the houses of a one-config dataset do not change)."""
    if not spec.house_mix:
        return spec.house
    weights = np.array([w for w, _ in spec.house_mix], np.float64)
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(index, MIX_STREAM)))
    return spec.house_mix[int(rng.choice(len(weights), p=weights / weights.sum()))][1]


@functools.lru_cache(maxsize=PLAN_CACHE_SIZE)
def user_floorplan(path: str, warn: bool = False) -> Floorplan:
    """A validated user floorplan (``InputError`` naming the file otherwise); cached per process.
    Its warnings are logged by :func:`load_floorplans`, once per dataset."""
    fp = Floorplan.from_json(path, validate=False)
    return fp.validate(path, warn=warn)


def load_floorplans(paths: tuple[str, ...]) -> None:
    """Validate every plan, logging their warnings; :class:`InputErrors` lists every problem of
    every plan (one line each)."""
    bad: list[InputError] = []
    for path in paths:
        try:
            user_floorplan(path, warn=True)
        except InputError as e:
            bad += [InputError(line) for line in e.lines()]
    if len(bad) == 1:
        raise bad[0]
    if bad:
        raise InputErrors(bad)


def plan_paths(args: list[str]) -> tuple[str, ...]:
    """Floorplan JSON files from ``args``: files as given, folders as their ``*.json`` (sorted)."""
    out: list[str] = []
    for a in args:
        if os.path.isdir(a):
            found = sorted(os.path.join(a, f) for f in os.listdir(a)
                           if f.lower().endswith(".json") and os.path.isfile(os.path.join(a, f)))
            if not found:
                raise InputError("folder holds no floorplan *.json", a)
            out += found
        elif os.path.isfile(a):
            out.append(a)
        else:
            raise InputError("no such floorplan file or folder", a)
    return tuple(out)


def make_scene(spec: DatasetSpec, index: int):
    """(house, poses [V, 5] (x_px, y_px, theta, roll, pitch), views, conditions) of scene ``index``.

    With ``spec.floorplans`` scene ``index`` is the plan ``spec.floorplans[index]`` with random
    materials, furniture and views."""
    house, _, poses, views, conds = _build_scene(spec, index)
    return house, poses, views, conds


def _build_scene(spec: DatasetSpec, index: int):
    """:func:`make_scene` plus the compiled geometry (which the walks reuse)."""
    rng = scene_rng(spec.seed, index)
    if not spec.floorplans:
        house = generate_house(rng, house_config(spec, index))
    else:
        fp = user_floorplan(spec.floorplans[index]).with_resolution(spec.house.resolution)  # map.png's m/px
        house = house_from_floorplan(fp, int(rng.integers(2**31)), spec.house)
    geo = SceneGeometry(house)
    poses = sample_poses(geo, spec.views_per_scene, rng, spec.poses, spec.camera.fov_deg)
    conds = [spec.view.sample(rng) for _ in range(spec.views_per_scene)]
    views = [render_view(geo, p, spec.camera, c) for p, c in zip(poses, conds)]
    return house, geo, _with_tilt(poses, conds), views, conds


def _with_tilt(poses: np.ndarray, conds) -> np.ndarray:
    """Poses ``[N, 3]`` -> ``[N, 5]`` with each view's roll and pitch (poses_map.txt's columns)."""
    return np.concatenate([poses, [[c.roll, c.pitch] for c in conds]], axis=1)


def _lines(rows: np.ndarray, fmt: str) -> str:
    return "".join(" ".join(format(v, fmt) for v in row) + "\n" for row in rows)


def write_scene(folder: str, house: House, poses: np.ndarray, views, conds, spec: DatasetSpec, index: int,
                walk: int | None = None) -> np.ndarray:
    """Write one scene folder (the folder must not exist yet); returns the poses ``[N, 3]`` as
    written (rounded). ``walk``: the folder holds walk ``walk`` of scene ``index``."""
    os.makedirs(os.path.join(folder, "imgs"))
    for i, v in enumerate(views):
        if not cv2.imwrite(os.path.join(folder, "imgs", f"{i:03d}.png"), v.rgb[..., ::-1], PNG_PARAMS):
            raise OSError(f"cannot write images into {folder}")
    gray = render_gray(house.floorplan)
    cv2.imwrite(os.path.join(folder, "map.png"), gray)
    cv2.imwrite(os.path.join(folder, "floorplan_semantic.png"), render_semantic(house.floorplan)[..., ::-1])
    pose_text = _lines(poses, ".6f")
    with open(os.path.join(folder, "poses_map.txt"), "w") as f:
        f.write(pose_text)
    # depth40 exactly as F3Loc's s3d/process/get_ray_s3d.py makes it: rays cast on map.png from
    # the poses as written.
    written = np.array([[float(v) for v in line.split()[:3]] for line in pose_text.splitlines()])
    depth = rays.depth_columns(gray, written, house.floorplan.resolution, fov_deg=spec.camera.fov_deg)
    with open(os.path.join(folder, "depth40.txt"), "w") as f:
        f.write(_lines(depth, ".6f"))
    with open(os.path.join(folder, "semantic40.txt"), "w") as f:
        f.write(_lines(np.stack([v.labels40 for v in views]), "d"))
    scene: dict[str, Any] = {"format": SCENE_FORMAT, "version": 1}
    scene.update(house.to_dict())
    scene["camera"] = dataclasses.asdict(spec.camera)
    scene["views"] = [dataclasses.asdict(c) for c in conds]
    scene["generator"] = {"seed": spec.seed, "scene_index": index}
    if spec.floorplans:
        scene["generator"]["floorplan"] = spec.floorplans[index]
    if walk is not None:
        scene["generator"]["walk"] = walk
    with open(os.path.join(folder, "scene.json"), "w") as f:
        json.dump(scene, f, indent=1)
        f.write("\n")
    return written


def walk_rng(seed: int, index: int, walk: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, stream, walk)))


def sequence_name(index: int, walk: int) -> str:
    return f"{scene_name(index)}_t{walk:02d}"


def write_walks(root: str, house: House, geo: SceneGeometry, spec: DatasetSpec, index: int, split: str,
                first_ordinal: int) -> int:
    """Render and write the walks of scene ``index`` into ``root/sequences``; returns the frames.
    ``first_ordinal``: the dataset-wide number of its first walk (which walks jump)."""
    cfg = spec.trajectories
    space = WalkSpace(house, cfg)
    res = house.floorplan.resolution
    for t in range(cfg.walks):
        rng = walk_rng(spec.seed, index, t, WALK_STREAM)
        walk = sample_walk(space, cfg, cfg.kidnapped(first_ordinal + t), rng)
        conds = walk_conditions(cfg, spec.view, rng)
        views = render_walk(geo, walk, spec.camera, conds)
        folder = os.path.join(root, SEQUENCES_DIR, sequence_name(index, t))
        written = write_scene(folder, house, _with_tilt(walk.poses, conds), views, conds, spec, index, walk=t)
        steps = true_steps_m(written, res, walk)
        odometry = cfg.odometry.apply(steps, walk_rng(spec.seed, index, t, NOISE_STREAM))
        with open(os.path.join(folder, ODOMETRY_FILE), "w") as f:
            f.write(ODOMETRY_HEADER + _lines(odometry, ".9f"))
        meta = {"format": SEQUENCE_FORMAT, "version": 1, "scene": scene_name(index), "split": split, "walk": t,
                "frames": cfg.frames, "kidnap_frame": walk.kidnap_frame,
                "odometry_noise": dataclasses.asdict(cfg.odometry), "step_m": list(cfg.step_m), "resolution": res,
                "path_length_m": round(float(np.hypot(steps[:, 0], steps[:, 1]).sum()), 6), "seed": spec.seed,
                "camera": {"hfov_deg": spec.camera.fov_deg}}  # the renderer's (docs/sequences.md): track reads it
        with open(os.path.join(folder, SEQUENCE_FILE), "w") as f:
            json.dump(meta, f, indent=1)
            f.write("\n")
    return cfg.walks * cfg.frames


def _scene_job(args) -> int:
    spec, index, root, walks = args
    cv2.setNumThreads(1)
    house, geo, poses, views, conds = _build_scene(spec, index)
    write_scene(os.path.join(root, scene_name(index)), house, poses, views, conds, spec, index)
    frames = write_walks(root, house, geo, spec, index, *walks) if walks else 0
    return len(views) + frames


def _write_split(path: str, splits: dict[str, list[str]]) -> None:
    with open(path, "w") as f:
        for name in ("train", "val", "test"):
            f.write(f"{name}:\n" if splits[name] else f"{name}: []\n")
            f.writelines(f"- {s}\n" for s in splits[name])


def walk_plan(spec: DatasetSpec, splits: dict[str, list[str]]) -> dict[int, tuple[str, int]]:
    """Scene index -> (its split, the dataset-wide number of its first walk), for the scenes that get walks."""
    cfg = spec.trajectories
    index = {scene_name(i): i for i in range(spec.scenes)}
    plan: dict[int, tuple[str, int]] = {}
    for split in ("train", "val", "test"):
        if cfg.walks and split in cfg.splits:
            for name in splits[split]:
                plan[index[name]] = (split, len(plan) * cfg.walks)
    return plan


GENERATOR_FILE = "generator.json"
GENERATOR_FORMAT = "cf2loc-synthetic-dataset"


def is_generated_dataset(path: str) -> bool:
    """Whether ``path`` is a dataset this writer made (its generator.json says so)."""
    try:
        with open(os.path.join(path, GENERATOR_FILE), encoding="utf-8") as f:
            return json.load(f).get("format") == GENERATOR_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def check_out(out: str, overwrite: bool) -> None:
    """``--out`` names a folder this writer may create or replace: not empty, not ``.``, ``..``
    or a root (the final rename needs a name), and --overwrite replaces a synthetic dataset,
    never a folder this writer did not make."""
    if os.path.basename(os.path.normpath(out)) in ("", os.curdir, os.pardir):
        raise InputError(f"--out {out!r} names no folder to create (give one, e.g. --out data/synthetic)")
    validate.output_dir(out, "--out", must_be_empty=True, overwrite=overwrite, replaceable=is_generated_dataset)


def _tmp_prefix(out: str) -> str:
    return f".{os.path.basename(os.path.abspath(out))}.tmp-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, another user's
        return True
    return True


def _remove_stale_tmp(out: str) -> None:
    """The temporary folders of earlier builds of ``out`` that were killed (``.OUT.tmp-PID-*`` of a
    process that is gone); a build still running keeps its own."""
    parent = os.path.dirname(os.path.abspath(out))
    prefix = _tmp_prefix(out)
    for name in os.listdir(parent):
        rest = name[len(prefix):] if name.startswith(prefix) else ""
        pid = rest.split("-", 1)[0]
        if pid.isdigit() and "-" in rest and not _pid_alive(int(pid)) and os.path.isdir(os.path.join(parent, name)):
            shutil.rmtree(os.path.join(parent, name), ignore_errors=True)


def write_dataset(out: str | os.PathLike, spec: DatasetSpec, workers: int = 1, overwrite: bool = False,
                  progress: bool = True) -> dict:
    """Generate and write a whole dataset; returns a summary dict.

    ``workers > 1`` uses a ``forkserver`` process pool: a script calling this must guard its
    entry point with ``if __name__ == "__main__":`` (as for any multiprocessing code).
    """
    out = os.fspath(out)
    spec.check()
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    check_out(out, overwrite)
    parent = os.path.dirname(os.path.abspath(out))
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the parent folder ({e.strerror})", parent) from None
    _remove_stale_tmp(out)
    tmp = tempfile.mkdtemp(prefix=f"{_tmp_prefix(out)}{os.getpid()}-", dir=parent)
    try:
        splits = split_scenes(spec.scenes, spec.val_fraction, spec.test_fraction)
        walks = walk_plan(spec, splits)
        jobs = [(spec, i, tmp, walks.get(i)) for i in range(spec.scenes)]
        n_frames = len(walks) * spec.trajectories.walks * spec.trajectories.frames
        bar = tqdm(total=spec.scenes * spec.views_per_scene + n_frames, unit="img", desc="synthetic",
                   disable=not progress)
        if workers == 1:
            for job in jobs:
                bar.update(_scene_job(job))
        else:
            # forkserver: workers fork from a clean server that has imported the renderer once
            # (fast start, and safe when the caller runs threads, e.g. JAX's).
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["cf2loc_jax.synthetic.writer"])
            with ctx.Pool(min(workers, spec.scenes), initializer=ignore_interrupt) as pool:
                for n in pool.imap_unordered(_scene_job, jobs):
                    bar.update(n)
        bar.close()
        _write_split(os.path.join(tmp, "split.yaml"), splits)
        if walks:
            _write_split(os.path.join(tmp, SEQUENCES_DIR, "split.yaml"),
                         {k: [sequence_name(i, t) for i, (split, _) in walks.items() if split == k
                              for t in range(spec.trajectories.walks)] for k in splits})
        with open(os.path.join(tmp, GENERATOR_FILE), "w") as f:
            json.dump({"format": GENERATOR_FORMAT, "version": 1, "spec": spec.to_dict()}, f, indent=1)
            f.write("\n")
        if os.path.isdir(out):
            check_out(out, overwrite)  # still ours (or empty) after the minutes of generating
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"out": out, "scenes": spec.scenes, "images": spec.scenes * spec.views_per_scene,
            "splits": {k: len(v) for k, v in splits.items()}, "sequences": len(walks) * spec.trajectories.walks,
            "frames": n_frames}

