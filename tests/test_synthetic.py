"""The synthetic world: houses, renderer, S3D-layout writer and its CLI."""

import dataclasses
import json
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml

from cf2loc_jax.floorplan import plan as F

from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.floorplan import rays
from cf2loc_jax.synthetic import houses as H
from cf2loc_jax.synthetic import render as R
from cf2loc_jax.synthetic import writer as W
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.synthetic.poses import PoseConfig, sample_poses, valid_positions

TINY = R.Camera(height_px=48, width_px=80)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _spec(**kw):
    base = dict(scenes=3, views_per_scene=4, seed=3, camera=TINY, house=H.PRESETS["small"])
    base.update(kw)
    return W.DatasetSpec(**base)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "ds"
    W.write_dataset(out, _spec(), workers=1, progress=False)
    return out


def _scenes(root):
    return sorted(p for p in os.listdir(root) if p.startswith("scene_"))


# --------------------------------------------------------------------------- houses


@pytest.fixture(scope="module")
def houses():
    rng = np.random.default_rng(11)
    return [H.generate_house(rng) for _ in range(14)]


def test_houses_are_valid_and_plausible(houses):
    cfg = H.HouseConfig()
    for h in houses:
        fp = h.floorplan.validate()
        assert 2 <= len(fp.rooms) <= cfg.max_rooms
        assert fp.resolution == 0.02 and 0.09 <= fp.wall_thickness <= 0.21
        widths = np.hypot(*(fp.doors[:, 1] - fp.doors[:, 0]).T)
        assert np.all((widths >= 0.69) & (widths <= 1.01))
        assert len(fp.doors) >= len(fp.rooms) - 1  # connected
        for poly, label in zip(fp.rooms, fp.room_labels):
            ext = poly.max(0) - poly.min(0)
            if label != "corridor":
                assert ext.min() >= cfg.room_side_m[0] - fp.wall_thickness - 1e-6
                assert ext.max() <= cfg.room_side_m[1] * 1.2 + 1e-6
        assert len(h.furniture) == len(h.furniture_height) == len(h.appearance.furniture)
    kinds = {h.symmetry["kind"] for h in houses}
    assert "none" in kinds and len(kinds) >= 2
    assert any(len(p) > 4 for h in houses for p in h.floorplan.rooms)  # L-shaped rooms
    assert any(lab == "corridor" for h in houses for lab in h.floorplan.room_labels)


def test_rooms_are_connected_through_doors(houses):
    """Every room reaches every other through door gaps in the rasterised map."""
    for h in houses[:5]:
        fp = h.floorplan
        free = (plan_geometry.render_gray(fp) == 255).astype(np.uint8)
        n, lab = cv2.connectedComponents(free, connectivity=4)
        inside = set()
        for p in fp.rooms:
            rr, cc = np.nonzero(plan_geometry.polygon_mask([p], fp.resolution, fp.height_px, fp.width_px) & (free > 0))
            inside.add(int(lab[rr[len(rr) // 2], cc[len(cc) // 2]]))
        assert len(inside) == 1 and 0 not in inside


def test_furniture_inside_rooms_and_off_the_map(houses):
    for h in houses[:5]:
        fp = h.floorplan
        gray = plan_geometry.render_gray(fp)
        for box in h.furniture:
            assert any(np.all(H.point_in_polygon(box, p)) for p in fp.rooms)
            # Not on the floorplan: the map is white under the box (away from the walls).
            inner = plan_geometry.polygon_mask([box], fp.resolution, fp.height_px, fp.width_px)
            inner = cv2.erode(inner.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            assert inner.any() and np.all(gray[inner] == 255)


def test_generation_is_deterministic():
    a = H.generate_house(np.random.default_rng(5)).to_dict()
    b = H.generate_house(np.random.default_rng(5)).to_dict()
    assert json.dumps(a) == json.dumps(b)


def test_house_dict_round_trip(houses):
    h = houses[0]
    back = H.House.from_dict(json.loads(json.dumps(h.to_dict())))
    np.testing.assert_allclose(back.furniture, h.furniture, atol=1e-5)
    np.testing.assert_array_equal(plan_geometry.render_gray(back.floorplan), plan_geometry.render_gray(h.floorplan))


def test_rect_union_outline():
    el = H.rect_union_outline(np.array([[0, 0, 4, 2], [0, 2, 2, 5]], float))
    assert len(el) == 6 and abs(plan_geometry.polygon_area(el)) == pytest.approx(14.0)
    assert H.rect_union_outline(np.array([[0, 0, 1, 1], [2, 0, 3, 1]], float)) is None  # two pieces
    inset = H.inset_rectilinear(el, 0.1)  # [0.1, 3.9] x [0.1, 1.9] + [0.1, 1.9] x [1.9, 4.9]
    assert abs(plan_geometry.polygon_area(inset)) == pytest.approx(3.8 * 1.8 + 1.8 * 3.0)
    assert np.all(H.point_in_polygon(np.array([[1.0, 1.0], [1.0, 4.0], [3.5, 1.0]]), inset))
    assert not np.any(H.point_in_polygon(np.array([[3.0, 3.0], [0.05, 1.0]]), inset))


# --------------------------------------------------------------------------- symmetric houses


@pytest.mark.parametrize("kind, share", [("rot180", 0.9), ("mirror", 0.9), ("repeat", 0.25)])
def test_symmetric_houses_give_distant_pose_pairs_with_matching_views(kind, share):
    """Twin poses metres apart see near-identical depth40 (>= 80% of the columns within 5 cm)
    and near-identical photos. Repeated blocks differ at the seam door and the end walls, so
    only views facing neither match there."""
    cfg = dataclasses.replace(H.PRESETS["small"], symmetric_share=1.0, symmetry_kinds=(kind,))
    house = H.generate_house(np.random.default_rng(21), cfg)
    assert house.symmetry["kind"] == kind
    geo = R.SceneGeometry(house)
    poses = sample_poses(geo, 24, np.random.default_rng(0))
    twins = house.symmetric_pose(poses)
    far = np.hypot(*(twins[:, :2] - poses[:, :2]).T) * house.floorplan.resolution > 2.0  # metres apart
    assert far.sum() >= 12
    poses, twins = poses[far], twins[far]
    match = []
    for p, q in zip(poses, twins):
        d_p, d_q = geo.columns(p)[0], geo.columns(q)[0]
        if kind == "mirror":
            d_q = d_q[::-1]  # the mirror image sees the columns in reverse order
        match.append(np.mean(np.abs(d_p - d_q) < 0.05) >= 0.8)
    assert np.mean(match) >= share
    # The photos match too, far better than a random other view does.
    i = int(np.argmax(match))
    j = (i + 1) % len(poses)
    cam, cond = R.Camera(48, 80), R.ViewConditions()
    a = R.render_view(geo, poses[i], cam, cond).rgb.astype(float)
    b = R.render_view(geo, twins[i], cam, cond).rgb.astype(float)
    if kind == "mirror":
        b = b[:, ::-1]
    other = R.render_view(geo, poses[j], cam, cond).rgb.astype(float)
    assert np.abs(a - b).mean() < 0.35 * np.abs(a - other).mean()


def test_symmetric_pose_is_an_involution(houses):
    for kind in ("rot180", "mirror", "repeat"):
        cfg = dataclasses.replace(H.PRESETS["small"], symmetric_share=1.0, symmetry_kinds=(kind,))
        house = H.generate_house(np.random.default_rng(3), cfg)
        p = sample_poses(house, 5, np.random.default_rng(1))
        back = house.symmetric_pose(house.symmetric_pose(p))
        np.testing.assert_allclose(back[:, :2], p[:, :2], atol=1e-9)
        np.testing.assert_allclose(np.cos(back[:, 2] - p[:, 2]), 1.0, atol=1e-9)
        assert np.all(plan_geometry.free_mask(house.floorplan)[house.symmetric_pose(p)[:, 1].astype(int),
                                                   house.symmetric_pose(p)[:, 0].astype(int)])
    with pytest.raises(ValueError):
        next(h for h in houses if h.symmetry["kind"] == "none").symmetric_pose(p)


# --------------------------------------------------------------------------- renderer


def two_room_plan():
    t = 0.1
    r1 = np.array([[0.51, 0.51], [4.51, 0.51], [4.51, 3.51], [0.51, 3.51]])
    r2 = np.array([[4.61, 0.51], [7.51, 0.51], [7.51, 3.51], [4.61, 3.51]])
    walls = [[r[i], r[(i + 1) % 4]] for r in (r1, r2) for i in range(4)]
    return F.Floorplan.fit(walls, [r1, r2], wall_thickness=t, doors=[[[4.56, 1.51], [4.56, 2.41]]],
                           windows=[[[1.01, 0.46], [2.01, 0.46]]]).with_door_gaps()


def test_render_user_floorplan_and_column_handedness():
    """Column 0 looks along theta + fov/2: a door to the camera's right shows in the right half
    of the photo and of depth40/labels40."""
    fp = two_room_plan()
    pose = np.array([2.0, 2.6, 0.0]) / np.array([0.02, 0.02, 1.0])  # facing +x; door at smaller y
    house = H.house_from_floorplan(fp, seed=1)
    view = R.render_view(house, pose, R.Camera(120, 200), R.ViewConditions())
    assert view.rgb.shape == (120, 200, 3) and view.rgb.dtype == np.uint8
    door_cols = np.nonzero(view.labels40 == F.LABEL_DOOR)[0]
    assert door_cols.size >= 3 and door_cols.min() >= 20  # right half
    angles = rays.column_angles()
    assert np.all(angles[door_cols] < 0)
    # The doorway (frame colour, or the far room's deeper wall) sits in the right half: the
    # image column of largest depth matches the deepest depth40 column.
    deep = np.argmax(view.depth40)
    assert deep >= 20 and view.depth40[deep] > 4.0
    frame = np.all(np.abs(view.rgb.astype(int) - house.appearance.frame * 255 * 0.95) < 12, axis=-1)
    frame_cols = np.nonzero(frame.any(0))[0]
    assert frame_cols.size and frame_cols.mean() > 100
    # Geometry agrees with F3Loc's rays on the rasterised map.
    d_map = rays.depth_columns(plan_geometry.render_gray(fp), pose[None], fp.resolution)[0]
    assert np.median(np.abs(d_map - view.depth40)) < 0.015


def test_window_columns_show_the_outside():
    fp = two_room_plan()
    pose = np.array([1.51 / 0.02, 2.5 / 0.02, 1.5 * math.pi])  # facing -y, the window wall
    view = R.render_view(fp, pose, R.Camera(120, 200), R.ViewConditions(camera_height=1.5))
    cols = np.nonzero(view.labels40 == F.LABEL_WINDOW)[0]
    assert 8 <= cols.size < 40
    # At eye level those image columns show the bright sky/ground pane, the others the wall.
    px = (cols * 5 + 2).clip(0, 199)
    others = np.setdiff1d(np.arange(2, 200, 5), px)
    sky = np.abs(view.rgb[55, px].astype(float) - R._GROUND * 255).sum(-1) < 60
    sky |= np.abs(view.rgb[55, px].astype(float) - R._SKY * 255).sum(-1) < 60
    assert sky.mean() > 0.7
    assert np.mean(np.abs(view.rgb[55, others].astype(float) - R._GROUND * 255).sum(-1) < 60) < 0.2


def test_render_is_not_blank_and_deterministic(dataset):
    a = R.render_view(two_room_plan(), np.array([100.0, 100.0, 0.3]), TINY, R.ViewConditions(noise_sigma=3, noise_seed=7))
    b = R.render_view(two_room_plan(), np.array([100.0, 100.0, 0.3]), TINY, R.ViewConditions(noise_sigma=3, noise_seed=7))
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert a.rgb.std() > 8 and len(np.unique(a.rgb.reshape(-1, 3) // 32, axis=0)) >= 4


def test_gravity_alignment_levels_a_tilted_photo():
    """F3Loc's gravity_align (K R_gc K^-1 warp) of a rolled/pitched render gives the level render."""
    fp = two_room_plan()
    cam = R.Camera(180, 320)
    pose = np.array([1.5 / 0.02, 2.0 / 0.02, 0.4])
    roll, pitch = math.radians(2.5), math.radians(-4.0)
    level = R.render_view(fp, pose, cam, R.ViewConditions()).rgb
    tilted = R.render_view(fp, pose, cam, R.ViewConditions(roll=roll, pitch=pitch)).rgb
    f = cam.focal_px
    k = np.array([[f, 0, cam.width_px / 2], [0, f, cam.height_px / 2], [0, 0, 1]])
    aligned = cv2.warpPerspective(tilted, k @ R.gravity_rotation(roll, pitch) @ np.linalg.inv(k),
                                  (cam.width_px, cam.height_px), flags=cv2.INTER_LINEAR)
    c = (slice(30, 150), slice(40, 280))
    err = np.abs(aligned[c].astype(int) - level[c].astype(int)).mean()
    assert err < 4.0
    assert np.abs(tilted[c].astype(int) - level[c].astype(int)).mean() > 2 * err


def test_renderer_depth_matches_the_map(houses):
    """The geometry the photos are rendered from agrees with F3Loc rays on map.png."""
    errs = []
    for h in houses[:4]:
        geo = R.SceneGeometry(h)
        poses = sample_poses(geo, 6, np.random.default_rng(1))
        d_map = rays.depth_columns(plan_geometry.render_gray(h.floorplan), poses, h.floorplan.resolution)
        errs.append(np.abs(np.stack([geo.columns(p)[0] for p in poses]) - d_map).ravel())
    e = np.concatenate(errs)
    assert np.mean(e <= 0.02) >= 0.88 and np.median(e) <= 0.015 and np.mean(e <= 0.1) >= 0.97


# --------------------------------------------------------------------------- dataset layout


def test_layout_and_counts(dataset):
    scenes = _scenes(dataset)
    assert scenes == [f"scene_{i:05d}" for i in range(3)]
    split = yaml.safe_load((dataset / "split.yaml").read_text())
    assert set(split) == {"train", "val", "test"}
    assert sorted(sum(split.values(), [])) == scenes and all(split[k] for k in split)
    for s in scenes:
        d = dataset / s
        imgs = sorted(os.listdir(d / "imgs"))
        assert imgs == [f"{i:03d}.png" for i in range(4)]
        poses = np.loadtxt(d / "poses_map.txt")
        depth = np.loadtxt(d / "depth40.txt")
        sem = np.loadtxt(d / "semantic40.txt")
        assert poses.shape == (4, 5) and depth.shape == (4, 40) and sem.shape == (4, 40)
        assert np.all((poses[:, 2] >= 0) & (poses[:, 2] < 2 * np.pi)) and np.all(np.abs(poses[:, 3:]) < 0.2)
        img = cv2.imread(str(d / "imgs" / "000.png"))
        assert img.shape == (48, 80, 3)
        # F3Loc reads whitespace-split floats with single spaces.
        assert all(len(line.split(" ")) == 40 for line in (d / "depth40.txt").read_text().splitlines())


def test_depth40_is_f3loc_rays_on_the_written_map(dataset):
    for s in _scenes(dataset):
        d = dataset / s
        m = cv2.imread(str(d / "map.png"), cv2.IMREAD_UNCHANGED)
        assert m.ndim == 2 and set(np.unique(m)) == {0, 255}
        poses = np.loadtxt(d / "poses_map.txt")
        np.testing.assert_allclose(np.loadtxt(d / "depth40.txt"), rays.depth_columns(m, poses[:, :3], 0.02), atol=2e-6)


def test_scene_json_reproduces_the_rasters(dataset):
    for s in _scenes(dataset):
        d = dataset / s
        fp = F.Floorplan.from_json(d / "scene.json")
        np.testing.assert_array_equal(plan_geometry.render_gray(fp), cv2.imread(str(d / "map.png"), 0))
        sem = F.read_floorplan_png(d / "floorplan_semantic.png", "rgb")
        np.testing.assert_array_equal(sem, F.render_semantic(fp))
        labels = F.semantic_labels(sem)
        assert {F.LABEL_FREE, F.LABEL_WALL, F.LABEL_DOOR} <= set(np.unique(labels))
        scene = json.loads((d / "scene.json").read_text())
        assert scene["format"] == W.SCENE_FORMAT and len(scene["views"]) == 4


def test_poses_lie_in_free_space_clear_of_walls_and_furniture(dataset):
    for s in _scenes(dataset):
        d = dataset / s
        house = H.House.from_dict(json.loads((d / "scene.json").read_text()))
        ok = valid_positions(house, PoseConfig())
        free = plan_geometry.free_mask(house.floorplan)
        for x, y, *_ in np.loadtxt(d / "poses_map.txt"):
            assert free[int(y), int(x)] and ok[int(y), int(x)]
            p = np.array([[x, y]]) * 0.02
            for box in house.furniture:
                assert not H.point_in_polygon(p, box)[0]


def test_images_are_not_blank(dataset):
    for s in _scenes(dataset):
        for name in sorted(os.listdir(dataset / s / "imgs")):
            img = cv2.imread(str(dataset / s / "imgs" / name))
            assert img.std() > 8
            assert img[:, :40].mean() != img[:, 40:].mean()


def test_same_seed_same_bytes_for_any_worker_count(tmp_path):
    spec = _spec(scenes=2, views_per_scene=2, seed=9, val_fraction=0.0)
    a, b = tmp_path / "a", tmp_path / "b"
    W.write_dataset(a, spec, workers=1, progress=False)
    W.write_dataset(b, spec, workers=2, progress=False)
    files = sorted(os.path.relpath(os.path.join(r, f), a) for r, _, fs in os.walk(a) for f in fs)
    assert files == sorted(os.path.relpath(os.path.join(r, f), b) for r, _, fs in os.walk(b) for f in fs)
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    c = tmp_path / "c"
    W.write_dataset(c, dataclasses.replace(spec, seed=10), workers=1, progress=False)
    assert (c / "scene_00000" / "poses_map.txt").read_bytes() != (a / "scene_00000" / "poses_map.txt").read_bytes()


def test_split_fractions():
    s = W.split_scenes(3500, W.S3D_VAL_FRACTION, W.S3D_TEST_FRACTION)
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (3000, 250, 250)
    assert s["val"][0] == "scene_03000" and s["test"][0] == "scene_03250"
    # Small counts: test first, then val; a split left empty although its share is positive is
    # refused by the spec (not silently dropped), and test 1.0 takes every scene.
    assert [len(W.split_scenes(n, 0.07, 0.07)[k]) for n in (1, 2, 3) for k in ("train", "val", "test")] == \
        [0, 0, 1, 0, 1, 1, 1, 1, 1]
    assert W.split_scenes(3, 0.0, 1.0) == {"train": [], "val": [], "test": [W.scene_name(i) for i in range(3)]}
    s = W.split_scenes(3, 0.5, 0.5)  # rounding never hands out more scenes than there are
    assert sum(len(v) for v in s.values()) == 3 and len(set(sum(s.values(), []))) == 3
    for n, vf, tf, empty in ((1, 0.07, 0.07, "train"), (2, 0.07, 0.07, "train"), (1, 0.0, 0.3, "train"),
                             (2, 0.0, 0.3, None), (1, 0.0, 1.0, None), (4, 0.5, 0.5, None)):
        spec = _spec(scenes=n, val_fraction=vf, test_fraction=tf)
        if empty is None:
            spec.check()
        else:
            with pytest.raises(InputError, match=f"the {empty}"):
                spec.check()
    with pytest.raises(InputError, match="at most 1"):
        _spec(val_fraction=0.5, test_fraction=0.6).check()


# --------------------------------------------------------------------------- CLI and bad input


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "cf2loc_jax.synthetic", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def test_cli_writes_a_dataset_and_refuses_to_clobber(tmp_path):
    out = tmp_path / "runs" / "cli"  # parents are created, as for a fresh clone's runs/
    args = ["--out", str(out), "--scenes", "1", "--views-per-scene", "2", "--image-size", "32", "48",
            "--preset", "small", "--no-progress", "--val-fraction", "0", "--test-fraction", "0"]
    r = _cli(*args)
    assert r.returncode == 0, r.stderr
    assert "wrote 2 images" in r.stdout
    before = (out / "scene_00000" / "poses_map.txt").read_bytes()
    r = _cli(*args)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--overwrite" in r.stderr and str(out) in r.stderr
    r = _cli(*args, "--overwrite", "--seed", "4")
    assert r.returncode == 0, r.stderr
    assert (out / "scene_00000" / "poses_map.txt").read_bytes() != before
    assert [p for p in os.listdir(out.parent) if ".tmp-" in p] == []


@pytest.mark.parametrize("args, message", [
    (["--scenes", "0"], "--scenes"),
    (["--scenes", "1", "--test-fraction", "0.3"], "without a scene"),
    (["--scenes", "3", "--test-fraction", "1.5"], "[0, 1]"),
    ([], "--scenes is required"),
    (["--scenes", "3", "--image-size", "360"], "image-size"),
    (["--scenes", "3", "--preset", "huge"], "unknown preset 'huge'"),
    (["--scenes", "3", "--preset", "small:3,apartment:0"], "must be > 0"),
    (["--scenes", "3", "--preset", "small:x"], "must be a number"),
    (["--scenes", "3", "--preset", "small:1,small:2"], "twice"),
    (["--scenes", "3", "--preset", "apartment", "--min-rooms", "2"], "min_rooms >= 4"),
    (["--scenes", "3", "--min-rooms", "5", "--max-rooms", "3"], "min_rooms"),
    (["--scenes", "3", "--workers", "0"], "--workers"),
    (["--scenes", "3", "--symmetric-share", "1.5"], "symmetric_share"),
])
def test_cli_bad_values_exit_2_with_one_line(tmp_path, args, message):
    out = tmp_path / "bad"
    r = _cli("--out", str(out), "--views-per-scene", "1", *args)
    assert r.returncode == 2
    assert message in r.stderr and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert not out.exists() and os.listdir(tmp_path) == []


def test_cli_user_floorplans_one_scene_per_plan(tmp_path):
    """Plans from files and a folder, one scene each in order, split by plan; a test set of all."""
    folder = tmp_path / "plans"
    folder.mkdir()
    two_room_plan().with_resolution(0.01).to_json(folder / "a.json")
    d = two_room_plan().to_dict()
    d["windows"] = []
    (folder / "b.json").write_text(json.dumps(d))
    single = tmp_path / "c.json"
    two_room_plan().to_json(single)
    out = tmp_path / "mine"
    r = _cli("--out", str(out), "--views-per-scene", "2", "--image-size", "32", "48", "--floorplan", str(folder),
             str(single), "--val-fraction", "0", "--test-fraction", "1", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "wrote 6 images in 3 scenes" in r.stdout and "test 3" in r.stdout
    split = yaml.safe_load((out / "split.yaml").read_text())
    assert split == {"train": [], "val": [], "test": _scenes(out)}
    plans = [json.loads((out / s / "scene.json").read_text())["generator"]["floorplan"] for s in _scenes(out)]
    assert plans == [str(folder / "a.json"), str(folder / "b.json"), str(single)]
    fp = F.Floorplan.from_json(out / "scene_00000" / "scene.json")
    assert fp.resolution == 0.02 and len(fp.rooms) == 2  # the 0.01 m/px plan on map.png's raster
    assert len(F.Floorplan.from_json(out / "scene_00001" / "scene.json").windows) == 0
    a, b = (json.loads((out / s / "scene.json").read_text())["appearance"]["wall"] for s in _scenes(out)[:2])
    assert a != b  # each scene its own materials
    # --scenes must match the plans; a train/val/test split over 3 plans gives each one.
    r = _cli("--out", str(tmp_path / "x"), "--scenes", "2", "--views-per-scene", "1", "--floorplan", str(folder),
             str(single))
    assert r.returncode == 2 and "does not match the 3 floorplans" in r.stderr and not (tmp_path / "x").exists()
    r = _cli("--out", str(tmp_path / "y"), "--views-per-scene", "1", "--image-size", "32", "48", "--floorplan",
             str(folder), str(single), "--val-fraction", "0.3", "--test-fraction", "0.3", "--no-progress")
    assert r.returncode == 0 and "(train 1, val 1, test 1)" in r.stdout, r.stderr


def test_cli_bad_floorplans_list_every_problem(tmp_path):
    good = tmp_path / "good.json"
    two_room_plan().to_json(good)
    d = json.loads(good.read_text())
    d["rooms"][0]["polygon"] = [[1, 1], [3, 3], [3, 1], [1, 3]]
    d["doors"].append([[2.0, 2.0], [2.0, 2.8]])  # in the middle of a room
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    d = json.loads(good.read_text())
    d["rooms"].append({"polygon": [[1, 1], [1.5, 1], [1.5, 1.5]]})
    small = tmp_path / "small.json"
    small.write_text(json.dumps(d))
    r = _cli("--out", str(tmp_path / "out"), "--views-per-scene", "1", "--floorplan", str(good), str(bad), str(small),
             "--test-fraction", "1", "--val-fraction", "0")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 3 and all(line.startswith("error: ") for line in lines)
    assert str(bad) in lines[0] and "not on a wall" in lines[0] and "[no-wall; --fix drops the door]" in lines[0]
    assert str(bad) in lines[1] and "self-intersecting" in lines[1]
    assert str(small) in lines[2] and "room-too-small" in lines[2]
    assert not (tmp_path / "out").exists()
    r = _cli("--out", str(tmp_path / "out"), "--views-per-scene", "1", "--floorplan", str(tmp_path / "missing"))
    assert r.returncode == 2 and "no such floorplan" in r.stderr and r.stderr.count("\n") == 1
    (tmp_path / "empty").mkdir()
    r = _cli("--out", str(tmp_path / "out"), "--views-per-scene", "1", "--floorplan", str(tmp_path / "empty"))
    assert r.returncode == 2 and "no floorplan *.json" in r.stderr


def test_out_path_that_is_a_file(tmp_path):
    (tmp_path / "f").write_text("x")
    r = _cli("--out", str(tmp_path / "f"), "--scenes", "3", "--views-per-scene", "1")
    assert r.returncode == 2 and "not a folder" in r.stderr


def test_failed_run_leaves_nothing_behind(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(W, "write_scene", boom)
    with pytest.raises(RuntimeError):
        W.write_dataset(tmp_path / "x", _spec(scenes=1, views_per_scene=1, val_fraction=0.0, test_fraction=0.0),
                        progress=False)
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------- apartments (issue 29)


@pytest.fixture(scope="module")
def apartments():
    rng = np.random.default_rng(5)
    return [H.generate_house(rng, H.PRESETS["apartment"]) for _ in range(12)]


def _area(poly) -> float:
    return abs(0.5 * float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])))


def test_apartments_follow_the_programme(apartments):
    """A hall, a living room, a kitchen, a bathroom and bedrooms of realistic sizes (interior
    faces: the programme's centre-line areas less half a wall all round), 40-120 m2."""
    cfg = H.PRESETS["apartment"]
    for h in apartments:
        fp = h.floorplan.validate()
        labels = list(fp.room_labels)
        assert cfg.min_rooms <= len(labels) <= cfg.max_rooms
        assert labels.count("corridor") == 1 and labels.count("living") == 1 and labels.count("kitchen") == 1
        assert 1 <= labels.count("bathroom") <= 2
        area = {lab: [] for lab in labels}
        for poly, lab in zip(fp.rooms, labels):
            area[lab].append(_area(poly))
        total = sum(sum(v) for v in area.values())
        assert 0.8 * cfg.apartment_m2[0] <= total <= cfg.apartment_m2[1], total
        lo, hi = cfg.living_m2
        assert 0.7 * lo <= area["living"][0] <= 1.1 * hi
        for a in area.get("bedroom", []):
            assert 0.7 * cfg.bedroom_m2[0] <= a <= 1.25 * cfg.bedroom_m2[1], a
        for a in area["bathroom"]:
            assert a <= 1.6 * cfg.bath_m2[1], a
        assert len(fp.doors) >= len(fp.rooms)  # connected, plus the entrance
    assert any(len(p) > 4 for h in apartments for p in h.floorplan.rooms)  # a room around a closet


def test_apartment_entrance_opens_the_hall_to_the_outside(apartments):
    """The hall's entrance is a door in the outer wall: the white map joins the hall to the
    border, while the camera's free space (rooms and door passages) stays inside."""
    for h in apartments:
        fp = h.floorplan
        gray = plan_geometry.render_gray(fp)
        _, comp = cv2.connectedComponents((gray == 255).astype(np.uint8), connectivity=4)
        hall = fp.rooms[list(fp.room_labels).index("corridor")]
        hall_px = plan_geometry.polygon_mask([hall], fp.resolution, *gray.shape) & (gray == 255)
        assert comp[0, 0] in set(comp[hall_px].tolist())  # the outside, reached through the entrance
        free = F.room_free_space(fp, gray)
        rooms = plan_geometry.polygon_mask(fp.rooms, fp.resolution, *gray.shape)
        assert not free[0].any() and not free[:, 0].any() and free[hall_px].all()
        depth = fp.wall_thickness + 2 * F.DOOR_PASSAGE_MARGIN_M
        passages = plan_geometry.polygon_mask(plan_geometry.opening_boxes(fp.doors, depth), fp.resolution, *gray.shape)
        assert not (free & ~rooms & ~passages).any()  # beyond the rooms: door passages only
        widths = np.hypot(*(fp.doors[:, 1] - fp.doors[:, 0]).T)
        assert (free & ~rooms).sum() <= np.sum(widths * depth) / fp.resolution**2 * 1.1


def test_block_layouts_carve_no_closets():
    """Closets belong to the apartment layout: a block house is the same with or without them
    (the quickstart's houses do not change)."""
    for name in ("small", "default"):
        cfg = H.PRESETS[name]
        a = H.generate_house(np.random.default_rng(3), cfg)
        b = H.generate_house(np.random.default_rng(3), dataclasses.replace(cfg, closets=(0, 0)))
        assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())


def test_a_mixture_draws_each_scene_s_preset_from_its_own_stream():
    """``house_mix``: scenes of both presets in proportion, the same scene the same house
    whatever the other scenes are, and a scene drawn from ``small`` the very house a
    ``small``-only dataset has there (the mixture's draw leaves the scene's stream alone)."""
    small, apt = H.PRESETS["small"], H.PRESETS["apartment"]
    mix = _spec(scenes=40, house_mix=((3.0, small), (1.0, apt)))
    picks = [W.house_config(mix, i) for i in range(40)]
    assert 4 <= sum(p is apt for p in picks) <= 18
    assert W.house_config(_spec(scenes=40), 7) is small  # no mixture: the spec's house
    i = next(k for k, p in enumerate(picks) if p is small)
    a = H.generate_house(W.scene_rng(mix.seed, i), W.house_config(mix, i))
    b = H.generate_house(W.scene_rng(mix.seed, i), small)
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())
    j = next(k for k, p in enumerate(picks) if p is apt)
    assert W.house_config(_spec(scenes=j + 1, house_mix=mix.house_mix), j) is apt


def test_walks_in_an_apartment_stay_inside_the_home(apartments):
    """The entrance joins the white map to the outside; a walk still keeps to the rooms and door
    passages (before, literal plans' walks strolled around the outside of the home)."""
    from cf2loc_jax.synthetic import trajectories as T

    cfg = T.TrajectoryConfig(frames=24)
    for i, h in enumerate(apartments[:4]):
        fp = h.floorplan
        free = F.room_free_space(fp, plan_geometry.render_gray(fp))
        walk = T.sample_walk(T.WalkSpace(h, cfg), cfg, False, np.random.default_rng(i))
        px = np.floor(walk.poses[:, :2]).astype(int)  # map pixels
        assert free[px[:, 1], px[:, 0]].all()
