"""A corpus of bad inputs for every CLI, written fresh by the tests (so it stays honest).

``make_corpus(dir, dataset, run)`` writes broken images, floorplans, datasets, checkpoints and
output paths under ``dir`` (from a good ``dataset`` root and a trained ``run`` directory) and
returns one :class:`Case` per bad invocation: which CLI, its argv, and what its one error line
must name. ``tests/test_bad_inputs.py`` runs them all in-process.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from tests import torchsave

MISSING_SCENE = "scene_gone"  # listed in a split.yaml, no folder
# Folders nobody can create files in, root included (permission bits do not stop root; these do).
UNWRITABLE = tuple(p for p in ("/proc", "/sys") if os.path.isdir(p))


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    cli: str  # localize, evaluate, train, check, synthetic, prepare_zind, convert
    argv: list[str]
    needle: str  # the error line must contain it (the file or the flag it names)


# --------------------------------------------------------------------------- images


def huge_png(path: Path, width: int = 40000, height: int = 40000) -> Path:
    """A tiny PNG whose header declares ``width x height`` pixels (a decompression bomb)."""
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(path)
    raw = bytearray(path.read_bytes())
    at = raw.index(b"IHDR")
    struct.pack_into(">II", raw, at + 4, width, height)
    struct.pack_into(">I", raw, at + 17, zlib.crc32(bytes(raw[at:at + 17])))
    path.write_bytes(bytes(raw))
    return path


def write_images(d: Path, good_photo: Path) -> dict[str, Path]:
    d.mkdir(parents=True, exist_ok=True)
    out = {"not_an_image": d / "not_an_image.png", "truncated": d / "truncated.png", "one_pixel": d / "one_pixel.png",
           "empty": d / "empty.jpg", "huge": huge_png(d / "huge.png")}
    out["not_an_image"].write_text("this is text, not a PNG\n")
    good = good_photo.read_bytes()
    out["truncated"].write_bytes(good[: len(good) // 3])
    Image.fromarray(np.full((1, 1, 3), 128, np.uint8)).save(out["one_pixel"])
    out["empty"].write_bytes(b"")
    return out


def write_floorplans(d: Path) -> dict[str, Path]:
    d.mkdir(parents=True, exist_ok=True)
    out = {"no_free": d / "no_free.png", "no_walls": d / "no_walls.png", "nan_json": d / "nan.json",
           "garbage_json": d / "garbage.json", "not_json": d / "not.json"}
    Image.fromarray(np.zeros((40, 40), np.uint8)).save(out["no_free"])
    Image.fromarray(np.full((40, 40), 255, np.uint8)).save(out["no_walls"])
    plan = {"resolution": 0.05, "walls": [[[0.1, 0.1], [float("nan"), 0.1]]],
            "rooms": [{"polygon": [[0.1, 0.1], [1, 0.1], [1, 1]]}]}
    out["nan_json"].write_text(json.dumps(plan))
    out["garbage_json"].write_text(json.dumps({"walls": {"a": [1, {"b": None}]}, "resolution": "x", "rooms": 7}))
    out["not_json"].write_text("{walls: [")
    return out


# --------------------------------------------------------------------------- datasets


def _one_scene_dataset(good: Path, dst: Path, splits: tuple[str, ...] = ("test",)) -> Path:
    """A copy of the good dataset's first test scene, listed in ``splits``."""
    scene = yaml.safe_load((good / "split.yaml").read_text())["test"][0]
    shutil.copytree(good / scene, dst / scene)
    (dst / "split.yaml").write_text(yaml.safe_dump({s: [scene] for s in splits}))
    return dst / scene


def _edit_pose(scene: Path, row: int, x: float, y: float) -> None:
    lines = (scene / "poses_map.txt").read_text().splitlines()
    parts = lines[row].split()
    parts[0], parts[1] = repr(float(x)), repr(float(y))
    lines[row] = " ".join(parts)
    (scene / "poses_map.txt").write_text("\n".join(lines) + "\n")


def write_datasets(d: Path, good: Path) -> dict[str, Path]:
    """Broken copies of one scene of ``good`` (S3D layout): each has one problem."""
    out = {}
    for name in ("nan_pose", "short_depth", "extra_image", "pose_on_wall", "pose_outside", "broken_image",
                 "outside_all_splits", "missing_in_test", "missing_in_train"):
        splits = ("train",) if name in ("outside_all_splits", "missing_in_train") else ("test",)
        scene = _one_scene_dataset(good, d / name, splits)
        out[name] = d / name
        if name == "nan_pose":
            _edit_pose(scene, 1, float("nan"), 3.0)
        elif name == "short_depth":
            lines = (scene / "depth40.txt").read_text().splitlines()
            (scene / "depth40.txt").write_text("\n".join(lines[:-2]) + "\n")
        elif name == "extra_image":
            shutil.copy(scene / "imgs" / "000.png", scene / "imgs" / "099.png")
        elif name == "pose_on_wall":
            gray = np.asarray(Image.open(scene / "map.png").convert("L"))
            r, c = np.argwhere(gray < 128)[len(np.argwhere(gray < 128)) // 2]
            _edit_pose(scene, 0, c + 0.5, r + 0.5)
        elif name in ("pose_outside", "outside_all_splits"):
            _edit_pose(scene, 0, -50.0, 10.0)
        elif name == "broken_image":
            (scene / "imgs" / "001.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
        elif name.startswith("missing_in_"):  # the split names a scene folder that does not exist
            (d / name / "split.yaml").write_text(yaml.safe_dump({splits[0]: [scene.name, MISSING_SCENE]}))
    return out


def damaged_run(run: Path, dst: Path) -> Path:
    """A copy of ``run`` whose every checkpoint step has a corrupted model file."""
    shutil.copytree(run, dst)
    for meta in dst.glob("checkpoints/*/*/model/_METADATA"):
        raw = bytearray(meta.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        meta.write_bytes(bytes(raw))
    return dst


# --------------------------------------------------------------------------- the corpus


def make_corpus(d: Path, dataset: Path, run: Path) -> list[Case]:
    """Write the corpus under ``d`` and return its cases (see the module docstring)."""
    scene = yaml.safe_load((dataset / "split.yaml").read_text())["test"][0]
    photo, fmap = dataset / scene / "imgs" / "000.png", dataset / scene / "map.png"
    img = write_images(d / "images", photo)
    plans = write_floorplans(d / "plans")
    data = write_datasets(d / "datasets", dataset)
    a_file = d / "a_file.txt"
    a_file.write_text("not a folder\n")
    user_dir = d / "user_folder"
    user_dir.mkdir()
    (user_dir / "thesis.tex").write_text("precious\n")
    empty_run = d / "empty_run"
    (empty_run / "checkpoints").mkdir(parents=True)
    shutil.copy(run / "config.json", empty_run / "config.json")
    bad_run = damaged_run(run, d / "damaged_run")
    evil = d / "evil.ckpt"
    torchsave.save({"state_dict": {"w": torchsave.Call("os", "system", f"touch {d / 'pwned'}")}}, evil)
    segfault = d / "past_storage.ckpt"
    torchsave.save({"state_dict": {"w": torchsave.RawTensor(np.zeros(4, np.float32), 0, (64, 64), (64, 1))}}, segfault)
    r, c = str(run), ["--checkpoint", str(run)]

    def loc(image, plan, *extra, res=("--resolution", "0.02")):
        return ["localize", [str(image), str(plan), *c, *res, *extra]]

    cases = [
        # localize: images, floorplans, flags, outputs, checkpoints
        *[Case(f"localize photo {k}", *loc(p, fmap), p.name) for k, p in img.items()],
        *[Case(f"localize plan {k}", *loc(photo, p, res=() if p.suffix == ".json" else ("--resolution", "0.02")),
               p.name) for k, p in plans.items()],
        Case("localize plan image not an image", *loc(photo, img["not_an_image"]), "not_an_image.png"),
        *[Case(f"localize --resolution {v}", *loc(photo, fmap, res=("--resolution", v)), "--resolution")
          for v in ("nan", "inf", "-0.02", "0")],
        *[Case(f"localize --true-pose {v}", *loc(photo, fmap, "--true-pose", "10", v, "0"), "--true-pose")
          for v in ("nan", "inf")],
        *[Case(f"localize --true-pose {x} {y} outside the map", *loc(photo, fmap, "--true-pose", x, y, "0"),
               "--true-pose") for x, y in (("1e9", "1e9"), ("-3", "10"))],
        Case("localize --out is the photo", *loc(photo, fmap, "--out", str(photo)), "--out"),
        Case("localize --out is the floorplan", *loc(photo, fmap, "--out", str(fmap)), "--out"),
        Case("localize --out is a folder", *loc(photo, fmap, "--out", str(user_dir)), "user_folder"),
        Case("localize --out under a file", *loc(photo, fmap, "--out", str(a_file / "x.png")), "a_file.txt"),
        *[Case(f"localize --out unwritable {u}", *loc(photo, fmap, "--out", f"{u}/x.png"), u) for u in UNWRITABLE],
        Case("localize sample_particles=0", *loc(photo, fmap, "--config.diffusion.sample_particles=0"),
             "sample_particles"),
        Case("localize empty run", "localize", [str(photo), str(fmap), "--checkpoint", str(empty_run),
                                                "--resolution", "0.02"], "no checkpoint"),
        Case("localize damaged run", "localize", [str(photo), str(fmap), "--checkpoint", str(bad_run),
                                                  "--resolution", "0.02"], "no intact checkpoint"),
        # evaluate: flags, outputs, datasets
        *[Case(f"evaluate {f} {v}", "evaluate", [*c, f, v], f) for f, v in
          (("--steps", "-1"), ("--particles", "-3"), ("--max-queries", "-1"), ("--batch-size", "-2"))],
        Case("evaluate lr=nan", "evaluate", [*c, "--config.optim.lr=nan"], "optim.lr"),
        Case("evaluate --out a file", "evaluate", [*c, "--out", str(a_file)], "a_file.txt"),
        Case("evaluate --out under a file", "evaluate", [*c, "--out", str(a_file / "ev")], "a_file.txt"),
        *[Case(f"evaluate --out unwritable {u}", "evaluate", [*c, "--out", f"{u}/ev"], u) for u in UNWRITABLE],
        Case("evaluate damaged run", "evaluate", ["--checkpoint", str(bad_run)], "no intact checkpoint"),
        *[Case(f"evaluate dataset {k}", "evaluate", [*c, "--root", str(p), "--split", "test", "--no-progress"],
               {"nan_pose": "poses_map.txt", "short_depth": "mismatched", "extra_image": "mismatched",
                "pose_on_wall": "lies on a wall", "pose_outside": "outside the", "broken_image": "001.png",
                "missing_in_test": MISSING_SCENE}[k])
          for k, p in data.items() if k not in ("outside_all_splits", "missing_in_train")],
        # train
        Case("train --workdir a file", "train", ["--config", "configs/synthetic.py", "--workdir", str(a_file)],
             "a_file.txt"),
        Case("train --workdir under a file", "train",
             ["--config", "configs/synthetic.py", "--workdir", str(a_file / "run")], "a_file.txt"),
        *[Case(f"train --workdir unwritable {u}", "train",
               ["--config", "configs/synthetic.py", "--workdir", f"{u}/run"], u) for u in UNWRITABLE],
        Case("train --config FILE:arg", "train", ["--config", "configs/synthetic.py:big", "--workdir",
                                                  str(d / "new_run")], "get_config() takes no argument"),
        *[Case(f"train {o}", "train", ["--config", "configs/synthetic.py", "--workdir", str(d / "new_run"),
                                       f"--config.{o}"], o.split("=")[0])
          for o in ("optim.lr=nan", "optim.lr=-1", "diffusion.sample_particles=0", "train.epochs=-1",
                    "optim.b2=1.5", "data.batch_size=0")],
        Case("train pose outside the map", "train",
             ["--config", "configs/synthetic.py", "--workdir", str(d / "new_run2"), "--no-progress",
              f"--config.dataset.root={data['outside_all_splits']}"], "outside the"),
        Case("train split names a missing scene folder", "train",
             ["--config", "configs/synthetic.py", "--workdir", str(d / "new_run3"), "--no-progress",
              f"--config.dataset.root={data['missing_in_train']}"], MISSING_SCENE),
        # data.check
        *[Case(f"check --resolution {v}", "check", [str(dataset), "--layout", "s3d", "--resolution", v],
               "--resolution") for v in ("-1", "nan", "inf", "0")],
        Case("check root is a file", "check", [str(a_file), "--layout", "s3d"], "a_file.txt"),
        Case("check --num-rays 0", "check", [str(dataset), "--layout", "s3d", "--num-rays", "0"], "--num-rays"),
        # synthetic
        Case("synthetic --overwrite a user folder", "synthetic",
             ["--out", str(user_dir), "--scenes", "20", "--views-per-scene", "1", "--overwrite"], "user_folder"),
        *[Case(f"synthetic --out unwritable {u}", "synthetic", ["--out", f"{u}/syn", "--scenes", "20",
                                                                "--views-per-scene", "1"], u) for u in UNWRITABLE],
        *[Case(f"synthetic --out {o!r}", "synthetic", ["--out", o, "--scenes", "1", "--views-per-scene", "1"], "--out")
          for o in ("", ".", "/")],
        Case("synthetic --out a file", "synthetic", ["--out", str(a_file), "--scenes", "20", "--views-per-scene", "1"],
             "a_file.txt"),
        Case("synthetic --out under a file", "synthetic",
             ["--out", str(a_file / "x"), "--scenes", "20", "--views-per-scene", "1"], "a_file.txt"),
        *[Case(f"synthetic {f} {v}", "synthetic", ["--out", str(d / "syn"), "--scenes", "1", "--views-per-scene",
                                                    "1", f, v], f)
          for f, v in (("--fov", "nan"), ("--val-fraction", "nan"), ("--scenes", "-1"))],
        Case("evaluate --candidates 0", "evaluate", [*c, "--candidates", "0"], "--candidates"),
        # prepare_zind
        Case("prepare_zind raw missing", "prepare_zind", ["--raw", str(d / "nope"), "--out", str(d / "z")], "nope"),
        Case("prepare_zind --out under a file", "prepare_zind", ["--raw", str(d), "--out", str(a_file / "z")],
             "a_file.txt"),
        Case("prepare_zind --out another dataset", "prepare_zind", ["--raw", str(d), "--out", str(dataset)],
             "--out is another dataset"),
        Case("prepare_zind --out a user folder", "prepare_zind", ["--raw", str(d), "--out", str(user_dir)],
             "thesis.tex"),
        Case("prepare_zind --yaws nan", "prepare_zind", ["--raw", str(d), "--out", str(d / "z"), "--yaws", "nan"],
             "--yaws"),
        # convert
        Case("convert evil pickle", "convert", ["official", "--stage1", str(evil), "--official-config", "OFFICIAL",
                                                "--out", str(d / "conv")], "refusing to load os.system"),
        Case("convert tensor past its storage", "convert",
             ["official", "--stage1", str(segfault), "--official-config", "OFFICIAL", "--out", str(d / "conv")],
             "reaches element"),
        Case("convert --overwrite a user folder", "convert",
             ["official", "--stage1", str(evil), "--official-config", "OFFICIAL", "--out", str(user_dir),
              "--overwrite"], "user_folder"),
        Case("convert --out a file", "convert", ["official", "--stage1", str(evil), "--official-config", "OFFICIAL",
                                                 "--out", str(a_file)], "a_file.txt"),
    ]
    assert os.path.isdir(r)
    return cases
