"""Dataset layouts: one scene written in all four layouts loads to the same internal sample;
conventions checked against the official formulas; bad input gives one-line errors."""

from __future__ import annotations

import logging
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cf2loc_jax.floorplan import plan as F

from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.floorplan import rays
from cf2loc_jax.data import layouts as L
from cf2loc_jax.data import writer as W
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.synthetic.houses import PRESETS
from cf2loc_jax.synthetic.render import Camera
from cf2loc_jax.synthetic.writer import DatasetSpec, write_dataset

LAYOUT_NAMES = ("s3d", "gibson", "zind", "semrayloc")
S3D_RES = 0.02


def demo_floorplan(resolution: float = S3D_RES) -> F.Floorplan:
    """Two rooms with a door between them and a window: the fixture scene's geometry."""
    r1 = np.array([[0.51, 0.51], [4.51, 0.51], [4.51, 3.51], [0.51, 3.51]])
    r2 = np.array([[4.63, 0.51], [7.51, 0.51], [7.51, 3.51], [4.63, 3.51]])
    edges = lambda r: [[r[i], r[(i + 1) % 4]] for i in range(4)]  # noqa: E731
    fp = F.Floorplan.fit(edges(r1) + edges(r2), [r1, r2], resolution=resolution, wall_thickness=0.12,
                         doors=[[[4.57, 1.51], [4.57, 2.41]]], windows=[[[1.01, 0.45], [2.01, 0.45]]])
    return fp.with_door_gaps()


def demo_scene(n: int = 6, image_hw: tuple[int, int] = (24, 40), seed: int = 0, resolution: float = S3D_RES) -> dict:
    """Arrays of one scene in the internal convention: map, semantic map, poses, depth, images."""
    rng = np.random.default_rng(seed)
    fp = demo_floorplan(resolution)
    gray = plan_geometry.render_gray(fp)
    semantic = F.render_semantic(fp)
    free = np.argwhere(plan_geometry.free_mask(fp) & (F.semantic_labels(semantic) == F.LABEL_FREE))
    rc = free[rng.choice(len(free), n, replace=False)]
    poses = np.stack([rc[:, 1] + rng.random(n), rc[:, 0] + rng.random(n), rng.uniform(0, 2 * math.pi, n)], 1)
    depth = rays.depth_columns(gray, poses, resolution)
    images = [rng.integers(0, 256, (*image_hw, 3), dtype=np.uint8) for _ in range(n)]
    return dict(map_gray=gray, semantic=semantic, poses=poses, depth=depth, images=images,
                semantic_rays=rng.integers(F.LABEL_WALL, F.LABEL_OTHER + 1, depth.shape))


def write_demo_dataset(root: Path, layout: str, scenes: dict[str, dict], splits: dict[str, list[str]],
                       image_names: list[str] | None = None) -> Path:
    """Write ``scenes`` (name -> :func:`demo_scene` arrays) and ``split.yaml`` in ``layout``."""
    spec = L.get_layout(layout)
    for name, s in scenes.items():
        W.write_scene(root, name, spec, s["images"], s["poses"], s["depth"], s["map_gray"],
                      semantic=s["semantic"] if spec.semantic_map_file else None,
                      semantic_rays=s["semantic_rays"] if spec.semantic_ray_file else None,
                      image_names=image_names)
    W.write_split(root, splits)
    return root


@pytest.fixture(scope="module")
def synthetic_s3d(tmp_path_factory):
    """One scene of the synthetic world, in the S3D layout its generator writes."""
    root = tmp_path_factory.mktemp("synthetic") / "s3d"
    spec = DatasetSpec(scenes=1, views_per_scene=6, seed=0, camera=Camera(24, 40), house=PRESETS["small"],
                       val_fraction=0.0, test_fraction=0.0)
    write_dataset(root, spec, progress=False)
    return root


@pytest.fixture(scope="module")
def scene(synthetic_s3d):
    """The synthetic scene's arrays as the s3d reader gives them."""
    ds = L.open_dataset(synthetic_s3d, "s3d", "train")
    samples = [ds[i] for i in range(len(ds))]
    return dict(map_gray=samples[0].map_gray, semantic=samples[0].semantic, images=[s.image for s in samples],
                poses=np.stack([s.pose for s in samples]), depth=np.stack([s.depth for s in samples]),
                semantic_rays=np.stack([s.semantic_rays for s in samples]))


@pytest.fixture(scope="module")
def four_layouts(tmp_path_factory, synthetic_s3d, scene):
    """The synthetic s3d scene, and the same scene written by us in the three other layouts
    (PNG images everywhere, so pixels compare exactly)."""
    out = {"s3d": synthetic_s3d}
    for name in LAYOUT_NAMES[1:]:
        root = tmp_path_factory.mktemp(name)
        names = [f"{i // 4:05d}-{i % 4}.png" for i in range(6)] if name == "zind" else None
        write_demo_dataset(root, name, {"scene_00000": scene}, {"train": ["scene_00000"], "val": [], "test": []}, names)
        out[name] = root
    return out


# --------------------------------------------------------------------------- same sample everywhere


def test_one_synthetic_scene_in_four_layouts_loads_to_the_same_samples(four_layouts, scene):
    loaded = {name: L.open_dataset(root, name, "train") for name, root in four_layouts.items()}
    for name, ds in loaded.items():
        assert len(ds) == 6, name
        for i in range(6):
            s = ds[i]
            np.testing.assert_allclose(s.pose[:2], scene["poses"][i, :2], atol=1e-6, err_msg=name)
            assert abs(math.remainder(s.pose[2] - scene["poses"][i, 2], 2 * math.pi)) < 1e-6, name
            assert 0.0 <= s.pose[2] < 2 * math.pi
            np.testing.assert_array_equal(s.image, scene["images"][i])
            np.testing.assert_allclose(s.depth, scene["depth"][i], atol=1e-6)
            assert (s.scene, s.frame) == ("scene_00000", i)
            assert s.resolution == L.LAYOUTS[name].resolution
            if name in ("s3d", "semrayloc"):
                np.testing.assert_array_equal(s.semantic_rays, scene["semantic_rays"][i])
            else:
                assert s.semantic_rays is None
            assert s.ray_sign == (-1 if name == "semrayloc" else 1)
        s = ds[0]
        if name != "gibson":  # F3Loc's Gibson has no semantic map
            np.testing.assert_array_equal(s.semantic, scene["semantic"])
            np.testing.assert_array_equal(s.labels, F.semantic_labels(scene["semantic"]))
        else:
            assert s.semantic is None and s.labels is None
        if name == "semrayloc":  # the map *is* the colour map: gray = channel mean (official "rgb")
            np.testing.assert_array_equal(s.map_gray, np.rint(scene["semantic"].mean(-1)).astype(np.uint8))
        else:
            np.testing.assert_array_equal(s.map_gray, scene["map_gray"])


def test_files_follow_each_layouts_convention(four_layouts, scene):
    """Raw files against the official conversion formulas (``disco_dataset._scene_format``,
    ``_convert_meter_poses_to_pixels``, ``_convert_pose_theta``), not against our reader."""
    h, w = scene["map_gray"].shape
    p = scene["poses"]

    def first_cols(path, k=3):
        return np.array([[float(v) for v in line.split()[:k]] for line in Path(path).read_text().splitlines()])

    s3d = first_cols(four_layouts["s3d"] / "scene_00000" / "poses_map.txt", 5)
    np.testing.assert_allclose(s3d[:, :2], p[:, :2], atol=1e-9)  # pixels; theta as is (wrapped); roll pitch
    np.testing.assert_allclose(np.mod(s3d[:, 2], 2 * math.pi), p[:, 2], atol=1e-9)
    assert (four_layouts["s3d"] / "scene_00000" / "imgs" / "000.png").is_file()
    gib = first_cols(four_layouts["gibson"] / "scene_00000" / "poses.txt")
    np.testing.assert_allclose(gib[:, 0] / 0.01 + w / 2, p[:, 0], atol=1e-9)  # F3Loc: x / 0.01 + w / 2
    np.testing.assert_allclose(gib[:, 1] / 0.01 + h / 2, p[:, 1], atol=1e-9)
    zind = first_cols(four_layouts["zind"] / "scene_00000" / "poses_map.txt")
    np.testing.assert_allclose(zind, p, atol=1e-9)
    sem = first_cols(four_layouts["semrayloc"] / "scene_00000" / "poses.txt")
    np.testing.assert_allclose(sem[:, :2] / 0.01, p[:, :2], atol=1e-9)  # metres, top-left origin
    np.testing.assert_allclose(np.mod(-sem[:, 2], 2 * math.pi), p[:, 2], atol=1e-9)  # theta sign -1
    assert (four_layouts["semrayloc"] / "scene_00000" / "depth.txt").is_file()
    codes = first_cols(four_layouts["semrayloc"] / "scene_00000" / "semantic.txt", 40)
    semrayloc_code = {F.LABEL_WALL: 0, F.LABEL_WINDOW: 1, F.LABEL_DOOR: 2, F.LABEL_OTHER: 3}  # ObjectType
    np.testing.assert_array_equal(codes, np.vectorize(semrayloc_code.get)(scene["semantic_rays"]))
    s3d_rays = first_cols(four_layouts["s3d"] / "scene_00000" / "semantic40.txt", 40)
    np.testing.assert_array_equal(s3d_rays, scene["semantic_rays"])  # label ids, as the synthetic world writes
    assert not (four_layouts["semrayloc"] / "scene_00000" / "map.png").exists()


def test_pose_conversion_round_trips_for_every_layout():
    rng = np.random.default_rng(3)
    poses = np.stack([rng.uniform(0, 300, 50), rng.uniform(0, 200, 50), rng.uniform(0, 2 * math.pi, 50)], 1)
    for spec in L.LAYOUTS.values():
        back = spec.poses_to_internal(spec.poses_from_internal(poses, (301, 199), 0.01), (301, 199), 0.01)
        np.testing.assert_allclose(back, poses, atol=1e-9)


def test_image_order_is_integer_and_major_minor(tmp_path):
    d = tmp_path / "rgb"
    d.mkdir()
    for n in ("10.png", "2.png", "1.jpg", "00000-10.png", "notes.txt"):
        (d / n).write_bytes(b"")
    files, problems = L.list_images(d, "s")
    assert problems == [] and [f.name for f in files] == ["00000-10.png", "1.jpg", "2.png", "10.png"]
    (d / "abc.png").write_bytes(b"")
    (d / "002.png").write_bytes(b"")
    _, problems = L.list_images(d, "s")
    assert sorted(Path(p.path).name + ": " + p.message for p in problems) == [
        "2.png: same frame number as 002.png", "abc.png: image name is not an integer (or major-minor) stem"]


def test_frames_are_lazy_and_pickle_without_cache(four_layouts, tmp_path, scene):
    root = tmp_path / "lazy"
    write_demo_dataset(root, "s3d", {"scene_00000": scene}, {"train": ["scene_00000"]})
    bad = root / "scene_00000" / "imgs" / "003.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    ds = L.open_dataset(root, "s3d", "train")  # indexing decodes no image
    assert len(ds) == 6 and ds[2].frame == 2
    with pytest.raises(InputError, match="003.png: cannot decode image"):
        ds[3]
    ds.maps(0, "gray")
    clone = pickle.loads(pickle.dumps(ds))
    assert len(clone._cache) == 0 and clone.locate(5) == (0, 5)
    np.testing.assert_array_equal(clone[1].image, ds[1].image)


def test_two_scenes_index_globally(tmp_path):
    root = write_demo_dataset(tmp_path, "zind", {"scene_0001_floor_01": demo_scene(4, seed=1),
                                                 "scene_0002_floor_01": demo_scene(5, seed=2)},
                              {"train": ["scene_0002_floor_01", "scene_0001_floor_01"]})
    ds = L.open_dataset(root, "zind", "train")
    assert len(ds) == 9 and ds.locate(0) == (0, 0) and ds.locate(5) == (1, 0) and ds.locate(8) == (1, 3)
    assert ds[5].scene == "scene_0001_floor_01"
    assert ds[0].image_path.endswith("00000-0.jpg")
    jpg = Path(ds[6].image_path)
    jpg.write_bytes(jpg.read_bytes()[:200])  # a truncated JPEG
    with pytest.raises(InputError, match=r"00000-1.jpg: cannot decode image"):
        ds[6]
    with pytest.raises(IndexError):
        ds.locate(9)


# --------------------------------------------------------------------------- bad input


@pytest.fixture()
def s3d_root(tmp_path, scene):
    return write_demo_dataset(tmp_path / "ds", "s3d", {"scene_00000": scene}, {"train": ["scene_00000"], "val": []})


def _edit_line(path: Path, number: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("edit, message", [
    (lambda d: _edit_line(d / "poses_map.txt", 3, "12.5 40.0"), r"poses_map.txt: line 3: truncated pose line"),
    (lambda d: _edit_line(d / "poses_map.txt", 2, "nan 40.0 1.0 0 0"), r"poses_map.txt: line 2: NaN"),
    (lambda d: _edit_line(d / "poses_map.txt", 4, "12.5 forty 1.0 0 0"), r"poses_map.txt: line 4: not a list of numbers"),
    (lambda d: _edit_line(d / "depth40.txt", 5, "1.0 2.0"), r"depth40.txt: line 5: truncated depth line"),
    (lambda d: (d / "imgs" / "005.png").unlink(), r"mismatched sample counts: images=5, poses=6, depth rows=6"),
    (lambda d: _edit_line(d / "semantic40.txt", 2, " ".join(["7"] * 40)), r"semantic40.txt: line 2: semantic ray classes"),
    (lambda d: (d / "map.png").unlink(), r"map.png: map file missing"),
    (lambda d: (d / "map.png").write_bytes(b"not a png"), r"map.png: not a readable image"),
    (lambda d: (d / "floorplan_semantic.png").write_bytes(
        __import__("cv2").imencode(".png", np.zeros((5, 5, 3), np.uint8))[1].tobytes()), r"semantic map is 5x5 px"),
])
def test_bad_scene_files_raise_one_line_error_naming_file_and_line(s3d_root, edit, message):
    edit(s3d_root / "scene_00000")
    with pytest.raises(InputError, match=message) as e:
        L.open_dataset(s3d_root, "s3d", "train")
    assert "\n" not in str(e.value)


def test_bad_dataset_arguments(s3d_root, tmp_path, caplog):
    with pytest.raises(InputError, match="unknown layout 'structured3d'; expected one of s3d, gibson, zind, semrayloc"):
        L.open_dataset(s3d_root, "structured3d")
    with pytest.raises(InputError, match="split.yaml: split file not found"):
        L.open_dataset(s3d_root / "scene_00000", "s3d")
    with pytest.raises(InputError, match="split 'test' not defined"):
        L.open_dataset(s3d_root, "s3d", "test")
    with pytest.raises(InputError, match="split 'val' has no usable scene"):
        L.open_dataset(s3d_root, "s3d", "val")
    (s3d_root / "split.yaml").write_text("train: [scene_00000]\nval: [scene_00000]\n")
    with pytest.raises(InputError, match="scenes in both 'train' and 'val': scene_00000"):
        L.open_dataset(s3d_root, "s3d")
    # Listed folders that do not exist: one line naming them, unless the caller skips them.
    (s3d_root / "split.yaml").write_text("train: [scene_00000, scene_00001, scene_00007]\n")
    with pytest.raises(InputError, match=r"split.yaml: split 'train' lists 2 scene folders that do not exist "
                                         r"under .*: scene_00001, scene_00007 .*skip_missing_scenes") as e:
        L.open_dataset(s3d_root, "s3d")
    assert "\n" not in str(e.value)
    with caplog.at_level(logging.WARNING, logger="cf2loc_jax.data.layouts"):
        assert len(L.open_dataset(s3d_root, "s3d", skip_missing=True)) == 6
    assert any("skipped: scene_00001, scene_00007" in r.getMessage() for r in caplog.records)
    (s3d_root / "split.yaml").write_text("train: {a: 1\n")
    with pytest.raises(InputError, match="not valid YAML"):
        L.open_dataset(s3d_root, "s3d")


def test_config_field_skips_missing_scene_folders(s3d_root):
    from cf2loc_jax.core import configlib
    from cf2loc_jax.models import experiment

    (s3d_root / "split.yaml").write_text("train: [scene_00000, scene_00005]\n")
    root = f"--config.dataset.root={s3d_root}"
    strict = configlib.apply_overrides(experiment.stage1_base(), [root])
    with pytest.raises(InputError, match="lists 1 scene folder that does not exist .*: scene_00005"):
        experiment.open_split(strict, "train", progress=False)
    skip = configlib.apply_overrides(experiment.stage1_base(), [root, "--config.dataset.skip_missing_scenes=true"])
    assert len(experiment.open_split(skip, "train", progress=False)) == 6


def test_semrayloc_split_file_outside_root(tmp_path, scene):
    root = write_demo_dataset(tmp_path / "processed", "semrayloc", {"scene_0": scene}, {"train": ["scene_0"]})
    outside = W.write_split(tmp_path, {"val": ["scene_0"]}, tmp_path / "semrayloc_split.yaml")
    (root / "split.yaml").unlink()
    assert len(L.open_dataset(root, "semrayloc", "val", split_file=outside)) == 6


def test_interrupted_writer_leaves_no_scene(tmp_path, scene):
    images = list(scene["images"])
    images[4] = np.zeros((2, 2, 7), np.uint8)  # not an image: the writer fails on frame 4
    with pytest.raises(Exception):
        W.write_scene(tmp_path, "scene_00007", "s3d", images, scene["poses"], scene["depth"], scene["map_gray"])
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- check CLI


def test_check_clean_dataset_exits_0(four_layouts, capsys):
    from cf2loc_jax.data import check

    for name, root in four_layouts.items():
        assert check.main([str(root), "--layout", name]) == 0
        out = capsys.readouterr().out
        assert "1 scenes, 6 frames indexed: clean" in out, out


def test_check_table_rows(tmp_path, capsys):
    from cf2loc_jax.data import check

    scenes = {f"scene_{i:05d}": demo_scene(6, seed=i) for i in range(4)}
    root = write_demo_dataset(tmp_path, "s3d", scenes, {"train": ["scene_00000", "scene_00001", "scene_00009"],
                                                        "val": ["scene_00002", "scene_00003"]})
    s0, s1, s2, s3 = (root / n for n in scenes)
    _edit_line(s0 / "poses_map.txt", 2, "-5.0 10.0 0.0 0 0")
    wall = np.argwhere(scenes["scene_00000"]["map_gray"] == 0)[0]
    _edit_line(s0 / "poses_map.txt", 3, f"{wall[1] + 0.5} {wall[0] + 0.5} 0.0 0 0")
    (s1 / "imgs" / "002.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)
    _edit_line(s2 / "poses_map.txt", 6, "1.0 2.0")
    (s3 / "depth40.txt").write_text((s3 / "depth40.txt").read_text() + "1.0 " * 40 + "\n")
    assert check.main([str(root), "--layout", "s3d"]) == 2
    rows = capsys.readouterr().out.splitlines()
    body = {tuple(r.split()[:3]) for r in rows[2:-1]}
    assert ("train", "scene_00000", "scene_00000/poses_map.txt:2") in body
    assert ("train", "scene_00000", "scene_00000/poses_map.txt:3") in body
    assert ("train", "scene_00001", "scene_00001/imgs/002.png") in body
    assert ("train", "scene_00009", "scene_00009") in body
    assert ("val", "scene_00002", "scene_00002/poses_map.txt:6") in body
    assert ("val", "scene_00003", "scene_00003") in body
    assert len(body) == 6, rows
    text = "\n".join(rows)
    assert "outside the" in text and "lies on a wall pixel" in text and "cannot decode image" in text
    assert "folder is missing" in text and "truncated pose line" in text and "depth rows=7" in text
    assert "2 scenes, 12 frames indexed: 6 problems" in rows[-1]  # scenes 2 and 3 are unusable
    # --skip-missing-scenes: the listed folder that does not exist is skipped, not a problem.
    assert check.main([str(root), "--layout", "s3d", "--skip-missing-scenes"]) == 2
    rows = capsys.readouterr().out.splitlines()
    assert not any("folder is missing" in r for r in rows)
    assert "(1 listed folders that do not exist skipped): 5 problems" in rows[-1]
    # --quick reads headers only: the corrupt PNG's header is still unreadable here.
    assert check.main([str(root), "--layout", "s3d", "--split", "val", "--quick"]) == 2


def test_check_cli_bad_input_is_one_line_exit_2(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                       os.environ.get("PYTHONPATH", "")]))
    for args, message in ((["--layout", "s3dd"], "unknown layout 's3dd'"),
                          (["--layout", "s3d"], "split.yaml: split file not found")):
        r = subprocess.run([sys.executable, "-m", "cf2loc_jax.data.check", str(tmp_path), *args],
                           capture_output=True, text=True, env=env, timeout=60)
        assert r.returncode == 2, r.stderr
        assert r.stderr.count("\n") == 1 and message in r.stderr and "Traceback" not in r.stderr
