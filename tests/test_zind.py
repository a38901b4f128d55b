"""ZInD preparation: schema, perspective cut, the map-frame (mirror) convention end to end, CLI.

The synthetic tour is written in the official ZInD schema from a known L-shaped room; its
panoramas are rendered analytically from zillow/zind's pano spec (column ``u`` has azimuth
``phi = 2 pi u / (W-1) - pi`` and looks along local ``(-sin phi, cos phi)``; the wall-floor
boundary of a wall at range ``r`` camera heights sits at latitude ``-atan(1/r)``). Reading the
boundary row back out of each prepared view gives a depth that must match depth40.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from cf2loc_jax.floorplan import rays
from cf2loc_jax.data import prepare_zind as P
from cf2loc_jax.data import zind as Z

ROOM_M = np.array([[0, 0], [12, 0], [12, 4], [5, 4], [5, 9], [0, 9]], float)  # L-shape, metres
FLOOR_SCALE = 2.5
REDRAW_ROT = 25.0
# (position in metres, pano rotation deg, pano scale -> camera height = scale * FLOOR_SCALE)
PANOS = [((2.5, 1.2), 62.0, 0.4), ((9.5, 2.9), 160.0, 0.36), ((1.5, 6.5), 290.0, 0.44)]
PANO_W = 1024
FAST = P.PrepareConfig(jpeg_quality=95)


def rot(p, deg):
    a = math.radians(deg)
    m = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return np.asarray(p, float) @ m.T


def to_local(points_m, pos_m, pano_rot, pano_scale):
    """Metric (redraw-aligned) -> global -> pano-local: the inverse of the ZInD chain."""
    g = rot(points_m, REDRAW_ROT) / FLOOR_SCALE
    t = rot(np.asarray(pos_m, float), REDRAW_ROT) / FLOOR_SCALE
    return rot((g - t) / pano_scale, -pano_rot), t


def ranges(poly, dirs):
    """Range from the origin along unit ``dirs`` [N, 2] to a closed polygon (2x2 solves)."""
    out = np.full(len(dirs), np.inf)
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        m = np.stack([dirs, np.broadcast_to(a - b, dirs.shape)], axis=-1)  # [N, 2, 2]
        ok = np.abs(np.linalg.det(m)) > 1e-12
        ts = np.linalg.solve(m[ok], np.broadcast_to(a, (ok.sum(), 2))[..., None])[..., 0]
        hit = (ts[:, 0] > 0) & (ts[:, 1] >= 0) & (ts[:, 1] <= 1)
        idx = np.nonzero(ok)[0][hit]
        out[idx] = np.minimum(out[idx], ts[hit, 0])
    return out


def render_pano(local_poly, width=PANO_W):
    """Floor dark below the wall-floor boundary, walls light above (anti-aliased rows)."""
    h = width // 2
    phi = 2 * np.pi * np.arange(width) / (width - 1) - np.pi
    r = ranges(local_poly, np.stack([-np.sin(phi), np.cos(phi)], axis=-1))
    v_b = (1 - 2 * (-np.arctan(1.0 / r)) / np.pi) * (h - 1) / 2
    cover = np.clip(np.arange(h)[:, None] - v_b[None] + 0.5, 0.0, 1.0)
    img = (215 - 175 * cover).round().astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=-1)


def write_tour(root: Path, name="0000", scale=FLOOR_SCALE, bad_aspect_pano=None, door=False):
    tour = root / name
    (tour / "panos").mkdir(parents=True)
    partials = {}
    for k, (pos, prot, psc) in enumerate(PANOS):
        local, t = to_local(ROOM_M, pos, prot, psc)
        layout = {"vertices": local.tolist(), "doors": [], "windows": [], "openings": []}
        if door:  # a door on the x=0 wall, y 6..7 m, as a ZInD triplet (left, right, (z0, z1))
            d, _ = to_local(np.array([[0.0, 6.0], [0.0, 7.0]]), pos, prot, psc)
            layout["doors"] = d.tolist() + [[-1.0, 1.2]]
        image = f"panos/floor_01_partial_room_0{k // 2 + 1}_pano_{k + 1}.jpg"
        img = render_pano(local) if k != bad_aspect_pano else np.zeros((300, 500, 3), np.uint8)
        cv2.imwrite(str(tour / image), img, [cv2.IMWRITE_JPEG_QUALITY, 98])
        partials.setdefault(f"partial_room_0{k // 2 + 1}", {})[f"pano_{k + 1}"] = {
            "image_path": image, "camera_height": 1.0, "ceiling_height": 2.6, "is_primary": k == 0,
            "is_inside": True, "label": "living room", "layout_complete": layout,
            "floor_plan_transformation": {"rotation": prot, "translation": t.tolist(), "scale": psc},
        }
    data = {
        "scale_meters_per_coordinate": {"floor_01": scale},
        "merger": {"floor_01": {"complete_room_01": partials}},
        "floorplan_to_redraw_transformation": {"floor_01": {"rotation": REDRAW_ROT, "translation": [0, 0], "scale": 1}},
        "redraw": {"floor_01": {"room_01": {"vertices": (rot(ROOM_M, REDRAW_ROT) / FLOOR_SCALE).tolist(),
                                            "doors": [], "windows": [], "pins": []}}},
    }
    (tour / "zind_data.json").write_text(json.dumps(data))
    return tour


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """The synthetic tour prepared in both frames."""
    root = tmp_path_factory.mktemp("zind")
    write_tour(root / "raw")
    out = {}
    for frame in Z.FRAMES:
        cfg = P.PrepareConfig(frame=frame, jpeg_quality=95)
        summary = P.prepare(root / "raw", root / frame, None, 1, cfg, progress=False)
        out[frame] = (root / frame / "scene_0000_floor_01", summary)
    return out


def boundary_depths(view_bgr, cam_h, cfg=FAST):
    """Depth per depth40 column from the wall-floor boundary row in a view (nan if not seen)."""
    g = cv2.cvtColor(view_bgr, cv2.COLOR_BGR2GRAY).astype(float)
    h, w = cfg.view_hw
    fx, fy = Z.perspective_focals(cfg.view_hw, cfg.fov_deg)
    cy = (h - 1) / 2
    n = cfg.num_rays
    us = np.rint((w - 1) / 2 + (np.arange(n) - (n - 1) / 2) * (w - 1) / n).astype(int)
    out = np.full(n, np.nan)
    for i, u in enumerate(us):
        col = g[int(cy) + 2:, u]
        below = np.nonzero(col < 127.5)[0]
        if below.size == 0 or below[0] == 0 or below[0] > len(col) - 3:
            continue
        k = below[0]
        v = int(cy) + 2 + k - 1 + (col[k - 1] - 127.5) / (col[k - 1] - col[k])
        out[i] = fy * cam_h / (v - cy)
    return out


def scene_arrays(scene):
    poses = np.loadtxt(scene / "poses_map.txt").reshape(-1, 3)
    depth = np.loadtxt(scene / "depth40.txt").reshape(-1, 40)
    meta = json.loads((scene / "metadata.json").read_text())
    return poses, depth, meta


# --------------------------------------------------------------------------- convention


def test_poses_follow_the_official_formula_in_the_mirrored_frame(prepared):
    scene, _ = prepared["consistent"]
    poses, _, meta = scene_arrays(scene)
    assert len(poses) == 4 * len(PANOS)
    lo = np.array([0.0, -9.0]) - FAST.padding_m  # min of (x, -y) over the room, minus padding
    for k, (pos, prot, psc) in enumerate(PANOS):
        for j, yaw in enumerate(FAST.yaws_deg):
            x, y, th = poses[4 * k + j]
            np.testing.assert_allclose([x, y], (np.array([pos[0], -pos[1]]) - lo) / FAST.resolution, atol=1e-5)
            expect = math.radians(90.0 - (prot - REDRAW_ROT) - yaw) % (2 * math.pi)
            assert abs(math.remainder(th - expect, 2 * math.pi)) < 1e-8
            assert meta["samples"][4 * k + j]["camera_height_m"] == pytest.approx(psc * FLOOR_SCALE)
            assert meta["samples"][4 * k + j]["image"] == f"rgb/{k:05d}-{j}.jpg"
    img = cv2.imread(str(scene / "map.png"), cv2.IMREAD_GRAYSCALE)
    w, h = (np.array([12.0, 9.0]) + 2 * FAST.padding_m) / FAST.resolution
    assert img.shape == (math.ceil(h - 1e-9) + 1, math.ceil(w - 1e-9) + 1)


def test_depth40_agrees_with_the_panoramas_only_in_the_consistent_frame(prepared):
    """End to end: boundary rows read off the written JPEGs vs the written depth40."""
    rel, close = {}, {}
    for frame, (scene, _) in prepared.items():
        _, depth, meta = scene_arrays(scene)
        errs = []
        for s, d in zip(meta["samples"], depth):
            seen = boundary_depths(cv2.imread(str(scene / s["image"])), s["camera_height_m"])
            ok = np.isfinite(seen)
            errs.append(np.abs(d[ok] - seen[ok]) / seen[ok])
        errs = np.concatenate(errs)
        assert errs.size > 150  # the boundary is visible in enough columns to decide
        rel[frame], close[frame] = float(np.median(errs)), float(np.mean(errs < 0.05))
    assert rel["consistent"] < 0.03 and close["consistent"] > 0.95, (rel, close)
    # The mirrored (official) frame is detectably wrong: this test can fail.
    assert rel["official"] > 0.3 and close["official"] < 0.5, (rel, close)


def test_layout_check_in_metadata(prepared):
    (_, s_ok), (_, s_off) = prepared["consistent"], prepared["official"]
    # depth40 stops at the inner face of walls drawn ~wall_thickness_m wide on the room outline.
    assert abs(s_ok.layout_median_err_m - FAST.wall_thickness_m / 2) < 0.015
    assert s_off.layout_median_err_m > 0.3
    _, _, meta = scene_arrays(prepared["consistent"][0])
    assert meta["frame"] == "consistent"
    assert meta["layout_check"]["depth40_vs_layout_within_0.1m"] > 0.9


def test_scene_is_the_official_layout(prepared):
    scene, summary = prepared["consistent"]
    root = scene.parent
    assert yaml.safe_load((root / "split.yaml").read_text()) == {"train": [scene.name], "val": [], "test": []}
    names = sorted(p.name for p in (scene / "rgb").iterdir())
    assert names == [f"{k:05d}-{j}.jpg" for k in range(len(PANOS)) for j in range(4)]
    assert cv2.imread(str(scene / "rgb" / names[0])).shape == (360, 640, 3)
    sem = cv2.imread(str(scene / "floorplan_semantic.png"))
    assert sem.shape[:2] == cv2.imread(str(scene / "map.png")).shape[:2]
    assert (scene / P.COMPLETE_MARKER).is_file() and not (root / P.PARTIAL_DIR).exists()
    assert summary.written == 1 and summary.views == 12


# --------------------------------------------------------------------------- pieces


@pytest.mark.parametrize("yaw, golden", [
    # cv2.remap grids of the official scripts/prepare_zind.py::pano_to_perspective, 2048x1024
    # pano, 360x640 view, 80 deg, at view pixels (0,0) (0,639) (359,0) (180,320) (100,500).
    (0.0, [(1819.5555, 411.4475), (227.4444, 411.4475), (1819.5555, 611.5525), (0.4278, 511.8757),
           (144.2173, 458.0063)]),
    (90.0, [(284.3055, 411.4475), (739.1945, 411.4475), (284.3055, 611.5525), (512.1778, 511.8757),
            (655.9672, 458.0063)]),
])
def test_perspective_grid_matches_the_official_cut(yaw, golden):
    mx, my = Z.perspective_grid((1024, 2048), yaw)
    pix = [(0, 0), (0, 639), (359, 0), (180, 320), (100, 500)]
    got = [(mx[r, c], my[r, c]) for r, c in pix]
    np.testing.assert_allclose(got, golden, atol=2e-3)


def test_perspective_focals_and_cut_shape():
    fx, fy = Z.perspective_focals()
    assert fx == pytest.approx(639 / (2 * math.tan(math.radians(40))))
    assert fy == pytest.approx(359 / (2 * math.tan(math.radians(22.5))))
    pano = np.random.default_rng(0).integers(0, 255, (64, 128, 3), dtype=np.uint8)
    for interp in ("cubic", "linear"):
        assert Z.cut_perspective(pano, 45.0, (36, 64), interpolation=interp).shape == (36, 64, 3)


def test_schema_wdo_triplets_pairs_and_errors(tmp_path):
    tour = write_tour(tmp_path, door=True)
    t = Z.read_tour(tour / "zind_data.json")
    (floor,) = Z.scaled_floors(t)
    assert [p.name for p in floor.panos] == ["pano_1", "pano_2", "pano_3"]
    g = Z.floor_geometry(floor, "merger", t.path)
    assert g.doors.shape == (1, 2, 2) and len(g.rooms) == 1  # one complete room, first pano's layout
    np.testing.assert_allclose(g.rooms[0], ROOM_M, atol=1e-9)
    np.testing.assert_allclose(g.doors[0], [[0, 6], [0, 7]], atol=1e-9)
    np.testing.assert_allclose(Z.floor_geometry(floor, "redraw", t.path).rooms[0], ROOM_M, atol=1e-9)
    d = json.loads((tour / "zind_data.json").read_text())
    d["merger"]["floor_02"] = d["merger"]["floor_01"]
    d["scale_meters_per_coordinate"]["floor_02"] = None
    assert [f.name for f in Z.scaled_floors(Z.parse_tour(d, "t.json"))] == ["floor_01"]  # unscaled floor left out
    with pytest.raises(Z.InputError, match="neither triplets nor pairs"):
        Z._wdo_segments([[0, 0]] * 5, "doors", "x.json")
    d = json.loads((tour / "zind_data.json").read_text())
    del d["merger"]["floor_01"]["complete_room_01"]["partial_room_01"]["pano_1"]["floor_plan_transformation"]
    with pytest.raises(Z.InputError, match=r"pano_1: missing key 'floor_plan_transformation'") as e:
        Z.parse_tour(d, "t/zind_data.json")
    assert str(e.value).startswith("t/zind_data.json: ")


def test_map_has_a_gap_at_the_door_and_windows_in_the_semantic_map(tmp_path):
    from cf2loc_jax.floorplan import plan as fplan
    rooms = (np.array([[0, 0], [4, 0], [4, 3], [0, 3]], float),)
    geom = Z.FloorGeometry(rooms, ("",), doors=np.array([[[0.0, 1.0], [0.0, 2.0]]]),
                           openings=np.zeros((0, 2, 2)), windows=np.array([[[1.0, 0.0], [3.0, 0.0]]]),
                           cameras=(Z.Camera(None, np.array([2.0, 1.5]), 0.0, 1.0),))
    fp, cam = Z.to_floorplan(geom, "official")
    gray = Z.render_gray(fp)
    col = int(0.5 / 0.01)  # the x = 0 wall, 0.5 m padding
    wall_rows = gray[:, col - 3:col + 4].min(axis=1) == 0
    rows = lambda y0, y1: slice(int((y0 + 0.5) / 0.01), int((y1 + 0.5) / 0.01))  # noqa: E731
    assert not wall_rows[rows(1.02, 1.98)].any()  # free across the door's annotated width
    assert wall_rows[rows(0.05, 0.95)].all() and wall_rows[rows(2.05, 2.95)].all()
    assert (gray[rows(1.4, 1.6), col - 3:col + 4] == 255).all()
    band = gray[int(0.5 / 0.01) - 6:int(0.5 / 0.01) + 7, col:]
    assert 7 <= (band[:, 200] == 0).sum() <= 10  # walls ~wall_thickness_m wide, also at windows
    labels = fplan.semantic_labels(fplan.render_semantic(fp))
    assert (labels[45:56, 150:350] == fplan.LABEL_WINDOW).any()
    assert (labels[rows(1.2, 1.8), col - 2:col + 3] == fplan.LABEL_DOOR).any()
    np.testing.assert_allclose(cam, [[250.0, 200.0]])


# --------------------------------------------------------------------------- runs and bad input


def run_main(capsys, *args):
    with pytest.raises(SystemExit) as e:
        P.main([*map(str, args), "--no-progress", "--workers", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    return e.value.code, [line for line in err if not line.startswith("warning:")]


def test_malformed_json_is_one_line_exit_2(tmp_path):
    tour = write_tour(tmp_path / "raw")
    (tour / "zind_data.json").write_text('{"merger": {"floor_01": ')
    r = subprocess.run([sys.executable, "-m", "cf2loc_jax.data.prepare_zind", "--raw", str(tmp_path / "raw"),
                        "--out", str(tmp_path / "out"), "--no-progress", "--workers", "1"],
                       capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 2
    lines = [x for x in r.stderr.strip().splitlines() if not x.startswith("warning:")]
    assert len(lines) == 1 and str(tour / "zind_data.json") in lines[0] and "malformed JSON at line 1" in lines[0]
    assert "Traceback" not in r.stderr


def test_tour_without_scale_is_exit_2(tmp_path, capsys):
    tour = write_tour(tmp_path / "raw", scale=None)
    code, lines = run_main(capsys, "--raw", tmp_path / "raw", "--out", tmp_path / "out")
    assert code == 2 and len(lines) == 1
    assert str(tour / "zind_data.json") in lines[0] and "without scale" in lines[0]
    assert not (tmp_path / "out" / "split.yaml").exists()


def test_wrong_aspect_panorama_leaves_no_scene(tmp_path, capsys):
    tour = write_tour(tmp_path / "raw", bad_aspect_pano=1)
    code, lines = run_main(capsys, "--raw", tmp_path / "raw", "--out", tmp_path / "out")
    assert code == 2 and len(lines) == 1
    assert "floor_01_partial_room_01_pano_2.jpg" in lines[0] and "2:1, got 500x300" in lines[0]
    assert sorted(os.listdir(tmp_path / "out")) == []  # no scene, no split.yaml, no .partial
    assert tour.exists()


def test_interrupted_run_resumes_and_skips_complete_scenes(tmp_path, monkeypatch):
    write_tour(tmp_path / "raw", name="0000")
    write_tour(tmp_path / "raw", name="0001")
    out = tmp_path / "out"
    calls = {"n": 0}
    real = Z.cut_perspective

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 4 + 12:  # in the second tour's first panorama
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(Z, "cut_perspective", flaky)
    with pytest.raises(KeyboardInterrupt):
        P.prepare(tmp_path / "raw", out, None, 1, FAST, progress=False)
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["scene_0000_floor_01"]
    assert not (out / P.PARTIAL_DIR).exists()
    monkeypatch.setattr(Z, "cut_perspective", real)
    s = P.prepare(tmp_path / "raw", out, None, 1, FAST, progress=False)
    assert (s.written, s.skipped, s.views) == (1, 1, 24)
    s = P.prepare(tmp_path / "raw", out, None, 1, FAST, progress=False)
    assert (s.written, s.skipped) == (0, 2)


def test_partition_and_parallel_workers(tmp_path):
    for name in ("0000", "0001", "0002"):
        write_tour(tmp_path / "raw", name=name)
    part = tmp_path / "zind_partition.json"
    part.write_text(json.dumps({"train": ["0001"], "val": [], "test": ["0"]}))
    s = P.prepare(tmp_path / "raw", tmp_path / "out", part, 2, FAST, progress=False)
    split = yaml.safe_load((tmp_path / "out" / "split.yaml").read_text())
    assert split == {"train": ["scene_0001_floor_01"], "val": [], "test": ["scene_0000_floor_01"]}
    assert s.written == 2 and not (tmp_path / "out" / "scene_0002_floor_01").exists()
    a = np.loadtxt(tmp_path / "out" / "scene_0000_floor_01" / "depth40.txt")
    b = np.loadtxt(tmp_path / "out" / "scene_0001_floor_01" / "depth40.txt")
    np.testing.assert_array_equal(a, b)  # same tour content -> same output, whichever process
    part.write_text(json.dumps({"train": ["0001"], "test": ["1"]}))
    with pytest.raises(Z.InputError, match="in both 'train' and 'test'"):
        P.load_partition(part)


def test_layout_depth_columns_reads_the_annotation():
    """The pano-spec depth from the layout equals the known metric distance to the walls."""
    pos, prot, psc = PANOS[0]
    local, t = to_local(ROOM_M, pos, prot, psc)
    pano = Z.Pano("pano_1", "c", "p", "x.jpg", Z.Transform2D(prot, tuple(t), psc), 1.0, True, True, "",
                  Z.Layout(local, np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2))))
    cam = Z.Camera(pano, np.asarray(pos), 0.0, psc * FLOOR_SCALE)
    c = rays.column_angles()
    # The view of yaw 180 looks along local +y = metric heading rho' + 90 deg; x = 12 m at 9.5 m.
    heading = math.radians(prot - REDRAW_ROT + 180 - 90)
    got = Z.layout_depth_columns(cam, 180.0, c)
    # Column i looks at heading - c_i in the (true top view) metric frame.
    want = ranges(ROOM_M - np.asarray(pos), np.stack([np.cos(heading - c), np.sin(heading - c)], -1)) * np.cos(c)
    np.testing.assert_allclose(got, want, rtol=1e-9)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else b"" for p in sorted(root.rglob("*"))}


def test_another_dataset_as_out_is_refused_untouched(tmp_path, capsys):
    """An S3D-layout dataset (scene folders without the .complete marker, its own split.yaml):
    prepare_zind neither rewrites its split.yaml nor adds scenes to it."""
    write_tour(tmp_path / "raw", name="0000")
    out = tmp_path / "s3d"
    (out / "scene_03000").mkdir(parents=True)
    (out / "scene_03000" / "map.png").write_bytes(b"png")
    (out / "split.yaml").write_text(yaml.safe_dump({"train": ["scene_03000"]}))
    before = _tree(out)
    code, lines = run_main(capsys, "--raw", tmp_path / "raw", "--out", out)
    assert code == 2 and len(lines) == 1 and "scene_03000" in lines[0] and ".complete" in lines[0]
    assert _tree(out) == before
    (out / "scene_03000" / "map.png").unlink()
    (out / "scene_03000").rmdir()  # a split.yaml alone is no output of ours either
    code, lines = run_main(capsys, "--raw", tmp_path / "raw", "--out", out)
    assert code == 2 and len(lines) == 1 and "split.yaml but no scene prepare_zind wrote" in lines[0]


def test_own_output_keeps_its_split_and_takes_new_tours(tmp_path, capsys):
    """prepare_zind into its own output merges split.yaml and deletes nothing it did not write."""
    write_tour(tmp_path / "raw", name="0000")
    out = tmp_path / "out"
    P.prepare(tmp_path / "raw", out, None, 1, FAST, progress=False)
    (out / "split.yaml").write_text(yaml.safe_dump({"train": ["scene_0000_floor_01"], "test": ["scene_0009_floor_01"]}))
    (out / P.PARTIAL_DIR / "keep_me").mkdir(parents=True)  # not one of ours: left alone
    write_tour(tmp_path / "raw", name="0001")
    P.prepare(tmp_path / "raw", out, None, 1, FAST, progress=False)
    split = yaml.safe_load((out / "split.yaml").read_text())
    assert split == {"train": ["scene_0000_floor_01", "scene_0001_floor_01"], "test": ["scene_0009_floor_01"],
                     "val": []}
    assert (out / P.PARTIAL_DIR / "keep_me").is_dir()
    # A scene folder without the .complete marker is not ours: refused, not replaced.
    write_tour(tmp_path / "raw", name="0002")
    (out / "scene_0002_floor_01").mkdir()
    (out / "scene_0002_floor_01" / "user.txt").write_text("do not delete")
    code, lines = run_main(capsys, "--raw", tmp_path / "raw", "--out", out)
    assert code == 2 and len(lines) == 1 and "scene_0002_floor_01" in lines[0] and ".complete" in lines[0]
    assert (out / "scene_0002_floor_01" / "user.txt").read_text() == "do not delete"
    assert yaml.safe_load((out / "split.yaml").read_text()) == split  # unchanged by the failed run
    # A scene the existing split.yaml has in another split is refused; split.yaml unchanged.
    (out / "scene_0002_floor_01" / "user.txt").unlink()
    (out / "scene_0002_floor_01").rmdir()
    (out / "split.yaml").write_text(yaml.safe_dump(dict(split, test=["scene_0000_floor_01"],
                                                        train=["scene_0001_floor_01"])))
    before = (out / "split.yaml").read_text()
    code, lines = run_main(capsys, "--raw", tmp_path / "raw", "--out", out)
    assert code == 2 and "scene_0000_floor_01 is in split 'test'" in lines[0]
    assert (out / "split.yaml").read_text() == before


def test_truncated_panorama_and_nan_yaws_are_refused(tmp_path, capsys):
    tour = write_tour(tmp_path / "raw")
    pano = tour / "panos" / "floor_01_partial_room_01_pano_1.jpg"
    pano.write_bytes(pano.read_bytes()[: pano.stat().st_size // 2])
    code, lines = run_main(capsys, "--raw", tmp_path / "raw", "--out", tmp_path / "out")
    assert code == 2 and len(lines) == 1 and "pano_1.jpg" in lines[0] and "truncated" in lines[0]
    assert not (tmp_path / "out" / "split.yaml").exists()
    for bad in (["--yaws", "nan"], ["--yaws", "0", "inf"], ["--padding-m", "nan"]):
        code, lines = run_main(capsys, "--raw", tmp_path / "raw", "--out", tmp_path / "out2", *bad)
        assert code == 2 and len(lines) == 1 and bad[0] in lines[0], (bad, lines)
    assert not (tmp_path / "out2").exists()
