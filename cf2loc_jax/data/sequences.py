"""Camera sequences on disk (docs/sequences.md): a dataset root whose scenes are walks.

A sequence root is an ordinary dataset root in the S3D layout (``split.yaml`` plus one folder per
sequence), so :func:`cf2loc_jax.data.layouts.open_dataset` reads it as a dataset whose scenes are
the walks, frames in order. A sequence folder is an S3D scene folder plus

* ``odometry.txt``: one line ``dx_m dy_m dtheta_rad`` per step (frames - 1 lines; blank lines and
  lines starting with ``#`` are skipped): the pose of frame ``k + 1`` in frame ``k``'s local
  frame (:func:`cf2loc_jax.core.geometry.relative`: x forward, y = forward turned +90 deg in the
  map's pixel frame, theta clockwise on screen), translations in metres;
* ``sequence.json`` (optional): ``{"scene": house folder, "frames": F, "kidnap_frame": k or
  null, "odometry_noise": {...}, "step_m": [min, max], "resolution": m/px, "camera": {...}, ...}``;
  ``camera`` is the photos' camera as ``track``'s flags give it (:func:`walk_camera`).

A user's sequence needs only ``imgs/`` (photos in frame order), ``odometry.txt`` and the
floorplan: ``map.png`` (``resolution`` in ``sequence.json`` when not the layout's 0.02 m/px) or,
without ground truth, a ``floorplan.json`` (docs/floorplan_schema.md) instead. Ground truth
(``poses_map.txt``, ``depth40.txt``) is optional; without it the true poses are NaN, and with it
the folder is a complete S3D scene folder.

``python -m cf2loc_jax.data.sequences ROOT [--split S]`` lists the sequences (and decodes every
photo); bad input is one line naming the file and the line or frame, exit 2.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence as Seq

import cv2
import numpy as np

from cf2loc_jax.core import errors, geometry, validate
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.floorplan import rays
from cf2loc_jax.data.camera import CameraKeys, UserCamera, check_user_camera
from cf2loc_jax.data.layouts import (
    WALL_GRAY_BELOW, FrameDataset, Layout, Problem, Scene, get_layout, image_size, list_images, pose_problems,
    scan_scene, scan_split,
)

ODOMETRY_FILE = "odometry.txt"
ODOMETRY_HEADER = ("# dx_m dy_m dtheta_rad: frame k+1 in frame k's local frame (x forward, y = forward turned "
                   "+90 deg on the map, theta clockwise on screen), one line per step k = 0 .. frames-2\n")
SEQUENCE_FILE = "sequence.json"
SEQUENCE_FORMAT = "cf2loc-sequence"  # sequence.json's "format" as the synthetic world writes it
PLAN_FILE = "floorplan.json"  # a user's vector floorplan, read when the folder has no map.png
ODOMETRY_COLUMNS = 3
CAMERA_FIELDS = ("hfov_deg", "intrinsics", "pitch_deg", "roll_deg")  # sequence.json's camera, as UserCamera's
CAMERA_KEYS = CameraKeys(*(f"camera.{k}" for k in CAMERA_FIELDS))  # what its refusals name (with the file)
STEP_SAMPLES_PER_PX = 4  # a step is checked against the wall raster at this many points per pixel


@dataclasses.dataclass(frozen=True, eq=False)
class Sequence:
    """One camera walk: its frames in :attr:`SequenceDataset.frames` and its odometry."""

    name: str  # folder name
    scene_index: int  # index into SequenceDataset.frames.scenes
    frame_ids: np.ndarray  # [F] global frame ids in SequenceDataset.frames, in frame order
    true_poses: np.ndarray  # [F, 3] internal (x_px, y_px, theta) as FrameDataset.pose; NaN when unknown
    odometry: np.ndarray  # [F-1, 3] (dx_m, dy_m, dtheta_rad) as in odometry.txt
    resolution: float  # m/px of the map
    kidnap_frame: int | None  # the frame the camera jumped to, when it did
    house: str  # the house's scene folder name (from sequence.json), "" for a user's sequence
    symmetric: bool = False  # scene.json: the house has a symmetric twin (reported apart)
    camera: UserCamera | None = None  # sequence.json's camera, when it holds one

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def has_truth(self) -> bool:
        return bool(np.isfinite(self.true_poses).all())


@dataclasses.dataclass
class SequenceDataset:
    """The sequences of one split: their frames, readable by the stage-1 loader, and the walks."""

    frames: FrameDataset
    sequences: list[Sequence]

    def __len__(self) -> int:
        return len(self.sequences)


def odometry_px(odometry_m: np.ndarray, resolution: float) -> np.ndarray:
    """Odometry ``[..., 3]`` with ``dx, dy`` from metres to map pixels (``dtheta`` unchanged), so
    that ``geometry.compose(pose_px, odometry_px(...))`` steps a pixel pose."""
    return geometry.m_to_px(np.asarray(odometry_m, dtype=np.float64), resolution)


def is_sequence_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds an ``odometry.txt`` (readable or not: the reader says)."""
    return os.path.exists(os.path.join(path, ODOMETRY_FILE))


# --------------------------------------------------------------------------- files


def read_odometry(path: Path, scene: str) -> tuple[np.ndarray, list[Problem]]:
    """``odometry.txt`` -> ``[K, 3]`` float64 and its problems (a line that does not hold three
    finite numbers is named by number and left out)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return np.zeros((0, ODOMETRY_COLUMNS)), [Problem(scene, str(path), "odometry file missing")]
    except (OSError, UnicodeDecodeError) as e:
        return np.zeros((0, ODOMETRY_COLUMNS)), [Problem(scene, str(path), f"odometry file unreadable ({e})")]
    rows, problems = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        body = line.strip()
        if not body or body.startswith("#"):
            continue
        try:
            values = [float(v) for v in body.split()]
        except ValueError:
            problems.append(Problem(scene, str(path), f"not a list of numbers: {body[:40]!r}", number))
            continue
        if len(values) != ODOMETRY_COLUMNS:
            problems.append(Problem(scene, str(path), f"odometry line has {len(values)} values, expected "
                                    f"{ODOMETRY_COLUMNS} (dx_m dy_m dtheta_rad)", number))
        elif not all(math.isfinite(v) for v in values):
            problems.append(Problem(scene, str(path), "NaN or infinite value in odometry line", number))
        else:
            rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, ODOMETRY_COLUMNS), problems


def _number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def _positive_number(v: Any) -> bool:
    return _number(v) and math.isfinite(v) and v > 0


def read_meta(path: Path, scene: str) -> tuple[dict[str, Any], list[Problem]]:
    """``sequence.json`` (``{}`` when absent or unreadable) and its problems as a file."""
    if not path.is_file():
        return {}, []
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return {}, [Problem(scene, str(path), f"not valid JSON ({type(e).__name__})")]
    if not isinstance(meta, dict):
        return {}, [Problem(scene, str(path), "must be a JSON object")]
    return meta, []


def meta_problems(meta: dict[str, Any], path: Path, scene: str, frames: int) -> list[Problem]:
    """Problems of the ``sequence.json`` keys the reader uses, for a sequence of ``frames``."""
    bad = []
    kidnap = meta.get("kidnap_frame")
    if kidnap is not None and (isinstance(kidnap, bool) or not isinstance(kidnap, int) or not 1 <= kidnap < frames):
        bad.append(f"kidnap_frame must be null or a frame 1..{frames - 1}, got {kidnap!r}")
    if "frames" in meta and meta["frames"] != frames:
        bad.append(f"frames is {meta['frames']!r} but the folder holds {frames} photos")
    if meta.get("resolution") is not None and not _positive_number(meta["resolution"]):
        bad.append(f"resolution must be a positive number (m/px), got {meta['resolution']!r}")
    if not isinstance(meta.get("scene", ""), str):
        bad.append(f"scene must be the house's folder name, got {meta['scene']!r}")
    try:
        walk_camera(meta, path)
    except InputError as e:
        bad.append(e.message)
    return [Problem(scene, str(path), m) for m in bad]


def walk_camera(meta: dict[str, Any], path: Path) -> UserCamera | None:
    """``sequence.json``'s ``camera`` (``None`` when absent): ``{"hfov_deg": D}`` or ``{"intrinsics":
    [fx, fy, cx, cy]}`` and optional ``pitch_deg``, ``roll_deg``, checked by the rules of ``track``'s
    flags (:func:`cf2loc_jax.data.camera.check_user_camera`); a bad one raises one line naming the
    file and the key."""
    cam = meta.get("camera")
    if cam is None:
        return None
    if not isinstance(cam, dict):
        raise InputError(f'camera must be an object such as {{"hfov_deg": 66}}, got {cam!r:.60}', path)
    unknown = sorted(set(cam) - set(CAMERA_FIELDS))
    if unknown:
        raise InputError(f"camera has no key {unknown[0]!r:.40} (it takes {', '.join(CAMERA_FIELDS)})", path)
    k = cam.get("intrinsics")
    if k is not None and not (isinstance(k, list) and len(k) == 4 and all(_number(v) for v in k)):
        raise InputError(f"camera.intrinsics must be a list of 4 numbers [fx, fy, cx, cy] (pixels), got {k!r:.60}",
                         path)
    for key in ("hfov_deg", "pitch_deg", "roll_deg"):
        if cam.get(key) is not None and not _number(cam[key]):
            raise InputError(f"camera.{key} must be a number (degrees), got {cam[key]!r:.60}", path)
    return check_user_camera(cam.get("hfov_deg"), k, cam.get("pitch_deg") or 0.0, cam.get("roll_deg") or 0.0,
                             dataclasses.replace(CAMERA_KEYS, path=str(path)))


def read_symmetry(path: Path, scene: str) -> tuple[bool, list[Problem]]:
    """Whether ``scene.json`` (the synthetic world's house record; optional) says the house has a
    symmetric twin: ``{"symmetry": {"kind": "none" | "rot180" | "mirror" | "repeat", ...}}``."""
    if not path.is_file():
        return False, []
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return False, [Problem(scene, str(path), f"not valid JSON ({type(e).__name__})")]
    sym = meta.get("symmetry") if isinstance(meta, dict) else None
    if sym is None:
        return False, [] if isinstance(meta, dict) else [Problem(scene, str(path), "must be a JSON object")]
    if not isinstance(sym, dict) or not isinstance(sym.get("kind", "none"), str):
        return False, [Problem(scene, str(path), 'symmetry must be an object {"kind": "none", "rot180", "mirror" or '
                               f'"repeat", ...}}, got {sym!r:.60}')]
    return sym.get("kind", "none") != "none", []


def step_problems(odometry: np.ndarray, path: Path, scene: str, extent_m: float) -> list[Problem]:
    """Odometry steps longer than the floorplan's diagonal ``extent_m`` (no walk inside the map
    takes them)."""
    length = np.hypot(odometry[:, 0], odometry[:, 1])
    return [Problem(scene, str(path), f"step {k} (frame {k} to {k + 1}) moves {length[k]:.4g} m, more than the "
                    f"floorplan's diagonal ({extent_m:.1f} m)") for k in np.flatnonzero(length > extent_m)]


def _scan_without_truth(root: Path, name: str, layout: Layout, resolution: float | None) -> tuple[Scene | None, list[Problem]]:
    """A user's sequence without ground truth: photos and a map (``map.png`` or ``floorplan.json``);
    its poses and depth are NaN."""
    d = root / name
    images, problems = list_images(d / layout.rgb_dir, name)
    map_path, wh = d / layout.map_file, None
    res = float(resolution if resolution is not None else layout.resolution)
    try:
        if map_path.is_file():
            wh = image_size(map_path)
        elif (d / PLAN_FILE).is_file():
            map_path = d / PLAN_FILE
            fp = floorplan.Floorplan.from_json(map_path)
            if resolution is not None and not math.isclose(resolution, fp.resolution):
                raise InputError(f"the plan's resolution is {fp.resolution} m/px, {resolution} m/px given", map_path)
            wh, res = (fp.width_px, fp.height_px), fp.resolution
        else:
            problems.append(Problem(name, str(d), f"no floorplan: a sequence needs {layout.map_file} or {PLAN_FILE}"))
    except InputError as e:
        problems.append(Problem(name, e.path or str(map_path), e.message))
    if problems or wh is None:
        return None, problems
    semantic = d / layout.semantic_map_file if layout.semantic_map_file else None
    n = len(images)
    return Scene(name=name, dir=str(d), layout=layout, resolution=res, map_path=str(map_path), map_wh=wh,
                 semantic_path=str(semantic) if semantic is not None and semantic.is_file() else None,
                 image_paths=tuple(str(p) for p in images), poses=np.full((n, 3), np.nan),
                 depth=np.full((n, rays.DEFAULT_NUM_COLUMNS), np.nan, np.float32), semantic_rays=None,
                 pose_lines=()), []


@dataclasses.dataclass(frozen=True)
class ScannedSequence:
    """A sequence folder's index: the scene (frames), odometry and ``sequence.json``."""

    scene: Scene
    odometry: np.ndarray
    meta: dict[str, Any]
    symmetric: bool = False

    @property
    def kidnap_frame(self) -> int | None:
        return self.meta.get("kidnap_frame")

    @property
    def camera(self) -> UserCamera | None:
        return walk_camera(self.meta, Path(self.scene.dir) / SEQUENCE_FILE)


def scan_sequence(root: str | os.PathLike, name: str, layout: Layout,
                  resolution: float | None = None) -> tuple[ScannedSequence | None, list[Problem]]:
    """Index one sequence folder; ``None`` (with the reasons) when it cannot be used."""
    d = Path(root) / name
    meta, problems = read_meta(d / SEQUENCE_FILE, name)
    res = resolution
    if res is None and _positive_number(meta.get("resolution")):
        res = float(meta["resolution"])
    if (d / layout.pose_file).is_file():
        scene, found = scan_scene(Path(root), name, layout, res)
    else:
        scene, found = _scan_without_truth(Path(root), name, layout, res)
    problems += found
    odometry, odo_problems = read_odometry(d / ODOMETRY_FILE, name)
    problems += odo_problems
    if scene is None:
        return None, problems
    n = len(scene)
    problems += meta_problems(meta, d / SEQUENCE_FILE, name, n)
    if not odo_problems and len(odometry) != n - 1:
        problems.append(Problem(name, str(d / ODOMETRY_FILE), f"{len(odometry)} odometry steps for {n} frames "
                                f"(a sequence of {n} frames needs {max(n - 1, 0)})"))
    if n < 2:
        problems.append(Problem(name, str(d / layout.rgb_dir), f"a sequence needs at least 2 frames, got {n}"))
    symmetric, sym_problems = read_symmetry(d / "scene.json", name)
    problems += sym_problems
    if problems:
        return None, problems
    return ScannedSequence(scene, odometry, meta, symmetric), []


def scan_sequences(
    root: str | os.PathLike, layout: Layout, split: str, split_file: str | os.PathLike | None = None,
    resolution: float | None = None, progress: Callable[[Iterable[str]], Iterable[str]] | None = None,
) -> tuple[list[ScannedSequence], list[str], list[Problem]]:
    """Scan every sequence of ``split``: usable ones, listed folders that are missing, problems."""
    return scan_split(root, layout, split, split_file, resolution, progress, scan=scan_sequence)


# --------------------------------------------------------------------------- checks


def free_space(scene: Scene, gray: np.ndarray) -> np.ndarray:
    """bool ``[H, W]`` where a camera of this sequence may stand: with a floorplan JSON in the
    folder (:func:`cf2loc_jax.floorplan.plan.scene_plan_path`) its rooms and the door passages
    (:func:`~cf2loc_jax.floorplan.plan.room_free_space`); else the white region that holds most
    of the frames (a frame elsewhere has crossed a wall)."""
    plan_path = floorplan.scene_plan_path(scene.dir)
    h, w = gray.shape
    if plan_path is not None:
        fp = floorplan.Floorplan.from_json(plan_path, validate=False)
        if not math.isclose(fp.resolution, scene.resolution):
            fp = fp.with_resolution(scene.resolution)
        if (fp.height_px, fp.width_px) == (h, w):
            return floorplan.room_free_space(fp, gray)
    _, comp = cv2.connectedComponents((gray == 255).astype(np.uint8), connectivity=4)
    xy = scene.poses[:, :2]
    at = comp[np.clip(xy[:, 1].astype(int), 0, h - 1), np.clip(xy[:, 0].astype(int), 0, w - 1)]
    held = at[at > 0]
    return comp == np.bincount(held).argmax() if held.size else gray == 255


def sequence_problems(seq: ScannedSequence, gray: np.ndarray) -> list[Problem]:
    """Frames outside the free space (:func:`free_space`; poses on a wall pixel are
    :func:`~cf2loc_jax.data.layouts.pose_problems`' to report) and straight steps between
    consecutive frames that cross a wall pixel (except the step into ``kidnap_frame``); with or
    without the truth, odometry steps longer than the floorplan (:func:`step_problems`)."""
    scene = seq.scene
    h, w = gray.shape
    odometry = step_problems(seq.odometry, Path(scene.dir) / ODOMETRY_FILE, scene.name,
                             float(np.hypot(h, w)) * scene.resolution)
    if not scene.pose_lines:  # no ground truth
        return odometry
    free = free_space(scene, gray)
    pose_path = str(Path(scene.dir) / scene.layout.pose_file)
    found = []
    xy = scene.poses[:, :2]
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    for k, ((x, y), line) in enumerate(zip(xy, scene.pose_lines)):
        r, c = int(y), int(x)
        if inside[k] and gray[r, c] >= WALL_GRAY_BELOW and not free[r, c]:
            found.append(Problem(scene.name, pose_path, f"frame {k} ({x:.1f}, {y:.1f}) px is outside the free space "
                                 "(inside a wall or outside the rooms)", line))
    for k in range(len(xy) - 1):
        if k + 1 == seq.kidnap_frame or not (inside[k] and inside[k + 1]):
            continue
        n = int(math.ceil(float(np.hypot(*(xy[k + 1] - xy[k]))) * STEP_SAMPLES_PER_PX)) + 1
        pts = xy[k] + np.linspace(0.0, 1.0, n)[:, None] * (xy[k + 1] - xy[k])
        rows = np.clip(pts[:, 1].astype(int), 0, h - 1)
        cols = np.clip(pts[:, 0].astype(int), 0, w - 1)
        if np.any(gray[rows, cols] < WALL_GRAY_BELOW):
            found.append(Problem(scene.name, pose_path, f"the step from frame {k} to frame {k + 1} crosses a wall",
                                 scene.pose_lines[k + 1]))
    return odometry + found


# --------------------------------------------------------------------------- the reader


def open_sequences(
    root: str | os.PathLike,
    split: str = "test",
    layout: str = "s3d",
    split_file: str | os.PathLike | None = None,
    resolution: float | None = None,
    map_cache_size: int = 8,
    progress: bool = False,
) -> SequenceDataset:
    """The sequences of ``split`` under ``root`` (a sequence root); ``root`` may also be one
    sequence folder (it holds ``odometry.txt``), then ``split`` is not used.

    Strict like :func:`cf2loc_jax.data.layouts.open_dataset`: the first problem (odometry with
    the wrong number of steps or a bad line, a folder without a floorplan, a pose off the map,
    ...) raises an :class:`InputError` naming the file and the line; photos are decoded when
    read (an undecodable one raises there, naming it).
    """
    spec = get_layout(layout)
    root = Path(root)
    if is_sequence_folder(root):
        if resolution is not None:
            validate.positive(resolution, "resolution")
        seq, problems = scan_sequence(root.parent, root.name, spec, resolution)
        found, missing, frames_root = ([seq] if seq is not None else []), [], root.parent
    else:
        if (root / spec.rgb_dir).is_dir() and split_file is None and not (root / "split.yaml").exists():
            raise InputError("a sequence folder needs odometry.txt (docs/sequences.md)", root / ODOMETRY_FILE)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = lambda names: tqdm(names, desc=f"index {split}", unit="sequence")  # noqa: E731
        found, missing, problems = scan_sequences(root, spec, split, split_file, resolution, bar)
        frames_root = root
    for s in found:  # poses off the map: the header gives its size, so this is free
        problems += pose_problems(s.scene, None, None, False)
    if problems:
        raise problems[0].to_error()
    if missing:
        raise InputError(f"split {split!r} lists sequence folders that are missing: {', '.join(missing[:5])}",
                         Path(split_file) if split_file is not None else root / "split.yaml")
    frames = FrameDataset(frames_root, spec, split, [s.scene for s in found], map_cache_size)
    sequences = []
    start = 0
    for i, s in enumerate(found):
        sequences.append(Sequence(
            name=s.scene.name, scene_index=i, frame_ids=np.arange(start, start + len(s.scene)),
            true_poses=s.scene.poses.copy(), odometry=s.odometry, resolution=s.scene.resolution,
            kidnap_frame=s.kidnap_frame, house=str(s.meta.get("scene", "")), symmetric=s.symmetric,
            camera=s.camera))
        start += len(s.scene)
    return SequenceDataset(frames=frames, sequences=sequences)


# --------------------------------------------------------------------------- CLI


def build_parser() -> errors.ArgumentParser:
    p = errors.ArgumentParser(prog="python -m cf2loc_jax.data.sequences",
                              description="List camera sequences (docs/sequences.md), decoding every photo.")
    p.add_argument("root", help="a sequence root (split.yaml and sequence folders) or one sequence folder")
    p.add_argument("--split", default="test", help="the split to list (default %(default)s)")
    p.add_argument("--layout", default="s3d")
    p.add_argument("--split-file", help="split.yaml outside the root")
    p.add_argument("--resolution", type=float, help="map m/px, overriding the layout's and sequence.json's")
    return p


def describe(seq: Sequence) -> str:
    """One line: frames, path length, where the odometry alone ends up against the truth."""
    steps = seq.odometry
    length = float(np.hypot(steps[:, 0], steps[:, 1]).sum())
    line = f"{seq.name}: {len(seq)} frames, odometry path {length:.2f} m"
    if np.all(np.isfinite(seq.true_poses)):
        end = seq.true_poses[0]
        for step in odometry_px(steps, seq.resolution):
            end = geometry.compose(end, step)
        drift = float(np.hypot(*(end[:2] - seq.true_poses[-1, :2]))) * seq.resolution
        line += f", dead reckoning ends {drift:.2f} m from the last true pose"
    else:
        line += ", no ground truth"
    if seq.kidnap_frame is not None:
        line += f", kidnapped at frame {seq.kidnap_frame}"
    return line + (f" (house {seq.house})" if seq.house else "")


@errors.cli
def main(argv: Seq[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    ds = open_sequences(a.root, a.split, a.layout, a.split_file, a.resolution)
    for seq in ds.sequences:
        for k, frame in enumerate(seq.frame_ids):
            try:
                ds.frames.read_image(int(frame))
            except InputError as e:
                raise InputError(f"frame {k} of sequence {seq.name}: {e.message}", e.path) from None
        print(describe(seq))
    print(f"{len(ds)} sequences, {len(ds.frames)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
