"""Floorplan model: JSON schema, validation, rasters, semantic decoding, refiner crops."""

import json
import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cf2loc_jax.floorplan import plan as F

from cf2loc_jax.floorplan import geometry as plan_geometry
from cf2loc_jax.core import geometry as G
from cf2loc_jax.floorplan import rays
from cf2loc_jax.core.errors import InputError

T = 0.12  # wall thickness of the two-room fixture


def _box_edges(r):
    return [[r[i], r[(i + 1) % len(r)]] for i in range(len(r))]


def two_rooms(door=True) -> F.Floorplan:
    """Two rooms side by side, a 0.12 m wall between them, one door and one window.

    Coordinates sit on pixel centres of the 0.02 m raster (odd multiples of 0.01 m).
    """
    r1 = np.array([[0.51, 0.51], [4.51, 0.51], [4.51, 3.51], [0.51, 3.51]])
    r2 = np.array([[4.63, 0.51], [7.51, 0.51], [7.51, 3.51], [4.63, 3.51]])
    walls = _box_edges(r1) + _box_edges(r2)
    fp = F.Floorplan.fit(
        walls, [r1, r2], wall_thickness=T, room_labels=("living", "bed"),
        doors=[[[4.57, 1.51], [4.57, 2.41]]] if door else [], windows=[[[1.01, 0.45], [2.01, 0.45]]],
    )
    return fp.with_door_gaps() if door else fp


@pytest.fixture(scope="module")
def fp():
    return two_rooms()


# --------------------------------------------------------------------------- model + JSON


def test_fit_covers_geometry_plus_margin(fp):
    assert fp.width_px == math.ceil((7.51 + 0.5) / 0.02)
    assert fp.height_px == math.ceil((3.51 + 0.5) / 0.02)
    assert fp.width_m == pytest.approx(fp.width_px * 0.02)


def test_arrays_are_read_only(fp):
    with pytest.raises(ValueError):
        fp.walls[0, 0, 0] = 1.0


def test_json_round_trip(fp, tmp_path):
    path = tmp_path / "plan.json"
    fp.to_json(path)
    back = F.Floorplan.from_json(path)
    for name in ("walls", "doors", "windows"):
        np.testing.assert_allclose(getattr(back, name), getattr(fp, name), atol=1e-6)
    assert len(back.rooms) == 2 and back.room_labels == ("living", "bed")
    np.testing.assert_allclose(back.rooms[1], fp.rooms[1])
    assert (back.resolution, back.width_px, back.height_px, back.wall_thickness) == (
        fp.resolution, fp.width_px, fp.height_px, fp.wall_thickness)
    np.testing.assert_array_equal(plan_geometry.render_gray(back), plan_geometry.render_gray(fp))


def test_json_nested_under_floorplan_key_and_fitted_size(fp, tmp_path):
    d = fp.to_dict()
    del d["width_px"], d["height_px"]
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"floorplan": d, "furniture": []}))
    back = F.Floorplan.from_json(path)
    assert (back.width_px, back.height_px) == (fp.width_px, fp.height_px)


def test_with_resolution_keeps_metres(fp):
    fine = fp.with_resolution(0.01)
    assert fine.width_m == pytest.approx(fp.width_m) and fine.height_px == 2 * fp.height_px
    g = plan_geometry.render_gray(fine)
    # The top wall of room 1 at y = 0.51 m is row floor(51) at 0.01 m/px.
    assert g[51, 200] == 0 and g[50, 200] == 255 and g[52, 200] == 255


def test_door_gap_is_open_and_closed_across_the_wall(fp):
    g = plan_geometry.render_gray(fp)
    # At the door's height the wall between the rooms is open ...
    row = int(1.96 / 0.02)
    assert np.all(g[row, int(4.4 / 0.02):int(4.8 / 0.02)] == 255)
    # ... and a ray from room 1 through the door reaches room 2's far wall.
    d = rays.depth_columns(g, np.array([[2.0 / 0.02, row + 0.5, 0.0]]), 0.02, num=40)
    centre = np.abs(rays.column_angles()).argmin()
    assert d[0, centre] == pytest.approx(7.51 - 2.0, abs=0.03)
    # The jambs close the wall body: a row inside the wall above the door is blocked.
    assert g[int(1.51 / 0.02), int(4.57 / 0.02)] == 0
    assert len(fp.walls) == 8 + 2 + 2


# --------------------------------------------------------------------------- validation


def _write(tmp_path, d):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    return path


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["rooms"].__setitem__(0, {"polygon": [[1, 1], [3, 3], [3, 1], [1, 3]]}), "self-intersecting"),
        (lambda d: d["walls"].append([[2, 2], [2, 2]]), "zero length"),
        (lambda d: d["doors"].append([[2.0, 2.0], [2.0, 2.8]]), "not on a wall"),
        (lambda d: d["windows"].append([[1.0, 1.5], [2.0, 1.5]]), "not on a wall"),
        (lambda d: d.__setitem__("rooms", []), "no free space"),
        (lambda d: d.__setitem__("rooms", [{"polygon": [[1.001, 1.001], [1.004, 1.001], [1.004, 1.004]]}]),
         "below the 1 m² minimum"),
        (lambda d: d["walls"].append([[2, 3], [20, 3]]), "outside"),
        (lambda d: d.__setitem__("resolution", -0.02), "resolution"),
        (lambda d: d.__setitem__("resolution", 1e-6), "raster"),
        (lambda d: d.pop("walls"), "missing required key 'walls'"),
        (lambda d: d.__setitem__("walls", [[1, 2, 3]]), "segments"),
        (lambda d: d["rooms"].__setitem__(0, {"polygon": [[1, 1], [2, 1]]}), "at least 3 vertices"),
        (lambda d: d.__setitem__("version", 7), "unsupported version"),
    ],
)
def test_invalid_floorplans_raise_one_line_input_error(fp, tmp_path, mutate, message):
    d = fp.to_dict()
    mutate(d)
    path = _write(tmp_path, d)
    with pytest.raises(InputError) as e:
        F.Floorplan.from_json(path)
    text = str(e.value)
    assert message in text and str(path) in text and "\n" not in text


def test_unreadable_json(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        F.Floorplan.from_json(path)
    with pytest.raises(InputError, match="cannot read"):
        F.Floorplan.from_json(tmp_path / "missing.json")


def test_valid_fixture_validates(fp):
    assert fp.validate() is fp
    assert two_rooms(door=False).validate()


def test_self_intersection_helper():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert plan_geometry.polygon_self_intersection(square) is None
    assert plan_geometry.polygon_self_intersection(np.array([[0, 0], [2, 0], [2, 1], [1, 0], [0, 1]], float)) is not None
    el = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float)
    assert plan_geometry.polygon_self_intersection(el) is None
    assert plan_geometry.polygon_area(el) == pytest.approx(3.0)


# --------------------------------------------------------------------------- rasters


def test_render_gray_is_one_pixel_lines_on_white(fp):
    g = plan_geometry.render_gray(fp)
    assert g.dtype == np.uint8 and g.shape == (fp.height_px, fp.width_px)
    assert set(np.unique(g)) == {0, 255}
    col = g[:, int(2.0 / 0.02)]
    rows = np.nonzero(col == 0)[0]
    assert rows.tolist() == [25, 175]  # y = 0.51 and 3.51 m: 1 px each, in row floor(y / res)


def test_gray_map_depth_matches_metric_distance(fp):
    g = plan_geometry.render_gray(fp)
    pose = np.array([[2.0 / 0.02, 2.0 / 0.02, -math.pi / 2]])  # looking up (-y) at the top wall
    d = rays.depth_columns(g, pose, 0.02)
    centre = np.abs(rays.column_angles()).argmin()
    assert d[0, centre] == pytest.approx(2.0 - 0.51, abs=0.02)


def test_free_mask_inside_rooms_only(fp):
    m = plan_geometry.free_mask(fp)
    assert m[int(2 / 0.02), int(2 / 0.02)] and not m[5, 5]
    assert not m[int(2 / 0.02), int(4.57 / 0.02)]  # inside the wall between the rooms
    assert m.sum() == pytest.approx((4.0 * 3.0 + 2.88 * 3.0) / 0.02**2, rel=0.03)


def test_semantic_render_decodes_to_expected_classes(fp):
    rgb = F.render_semantic(fp)
    assert rgb.dtype == np.uint8 and rgb.shape == (fp.height_px, fp.width_px, 3)
    lab = F.semantic_labels(rgb)
    px = lambda x, y: lab[int(y / 0.02), int(x / 0.02)]  # noqa: E731
    assert px(2.0, 2.0) == F.LABEL_FREE and px(6.0, 2.0) == F.LABEL_FREE
    assert px(4.57, 1.96) == F.LABEL_DOOR  # the door box
    assert px(1.5, 0.45) == F.LABEL_WINDOW  # the window box in the outer wall
    assert px(4.57, 1.0) == F.LABEL_WALL  # the wall body between the rooms
    assert px(0.1, 0.1) == F.LABEL_FREE  # outside the house: white, as in SemRayLoc
    # Walls are SemRayLoc-thick (~0.1 m), not 1 px.
    assert (lab[:, int(2.0 / 0.02)] == F.LABEL_WALL).sum() >= 2 * 4
    assert set(np.unique(lab)) <= {0, 1, 2, 3}


def test_semantic_labels_thresholds():
    colours = np.array([[[200, 60, 60], [60, 60, 200], [100, 100, 100], [230, 230, 230],
                         [160, 160, 160], [130, 100, 100], [121, 0, 70], [255, 255, 0]]], np.uint8)
    np.testing.assert_array_equal(F.semantic_labels(colours)[0], [2, 3, 1, 0, 4, 1, 2, 4])


def test_onehot():
    lab = np.array([[0, 1, 2], [3, 4, 0]], np.uint8)
    oh = F.onehot(lab)
    assert oh.shape == (2, 3, 5) and oh.dtype == np.float32
    np.testing.assert_array_equal(oh.sum(-1), 1.0)
    np.testing.assert_array_equal(oh.argmax(-1), lab)
    with pytest.raises(ValueError):
        F.onehot(np.array([5]))


def test_read_floorplan_png(fp, tmp_path):
    g, rgb = plan_geometry.render_gray(fp)[:200, :400], F.render_semantic(fp)
    cv2.imwrite(str(tmp_path / "map.png"), g)
    cv2.imwrite(str(tmp_path / "sem.png"), rgb[..., ::-1])
    np.testing.assert_array_equal(F.read_floorplan_png(tmp_path / "map.png"), g)
    np.testing.assert_array_equal(F.read_floorplan_png(tmp_path / "sem.png", "rgb"), rgb)
    np.testing.assert_array_equal(F.read_floorplan_png(tmp_path / "sem.png", "labels"), F.semantic_labels(rgb))
    coarse = F.read_floorplan_png(tmp_path / "map.png", resolution=0.02, target_resolution=0.04)
    assert coarse.shape == (100, 200)
    # Every 2x2 block holding a wall pixel stays an obstacle (< 255).
    blocks = g.reshape(100, 2, 200, 2)
    np.testing.assert_array_equal(coarse < 255, blocks.min(axis=(1, 3)) < 255)
    with pytest.raises(InputError, match="not found"):
        F.read_floorplan_png(tmp_path / "none.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot decode"):
        F.read_floorplan_png(tmp_path / "junk.png")


# --------------------------------------------------------------------------- crops

HEADINGS = [0.0, 0.7, math.pi / 2, 2.5, math.pi, 4.0, 5.5]


def _dark_centroid(img):
    rr, cc = np.nonzero(img < 128)
    assert rr.size > 0
    return np.array([cc.mean(), rr.mean()]), rr, cc


@pytest.mark.parametrize("theta", HEADINGS)
@pytest.mark.parametrize("out_size", [250, 128])
def test_oriented_crop_puts_wall_at_predicted_pixel(theta, out_size):
    res = 0.02
    pose = np.array([201.3, 188.6, theta])
    # A wall 1.2 m ahead, from 0.4 m left to 0.6 m right of the pose (local frame, metres).
    local = np.array([[1.2, -0.4], [1.2, 0.6]])
    world = G.transform_points(pose, local / res)
    m = np.full((400, 420), 255, np.uint8)
    pts = np.round(world * 16).astype(np.int32)
    cv2.line(m, tuple(map(int, pts[0])), tuple(map(int, pts[1])), 0, 3, cv2.LINE_AA, 4)
    crop = F.crop_oriented(m, pose, res, out_size=out_size)
    assert crop.shape == (out_size, out_size) and crop.dtype == np.uint8
    centroid, rr, _ = _dark_centroid(crop)
    expect = F.crop_pixel_from_local(local.mean(0), res, out_size=out_size)
    np.testing.assert_allclose(centroid, expect, atol=1.0)
    # Perpendicular to the heading = horizontal in the crop, ahead = above the centre.
    assert rr.max() - rr.min() <= 3 * out_size / 250 + 2
    assert expect[1] < out_size / 2


@pytest.mark.parametrize("theta", [0.0, 2.0])
def test_axis_aligned_crop_ignores_heading(theta):
    res = 0.02
    pose = np.array([150.0, 170.0, theta])
    m = np.full((300, 300), 255, np.uint8)
    offset_m = np.array([0.8, -1.1])  # map-axis offset (dx, dy)
    p = pose[:2] + offset_m / res
    cv2.circle(m, (int(round(p[0])), int(round(p[1]))), 2, 0, -1)
    crop = F.crop_axis_aligned(m, pose, res, out_size=250)
    centroid, _, _ = _dark_centroid(crop)
    np.testing.assert_allclose(centroid, F.crop_pixel_from_local(offset_m, res, out_size=250, oriented=False),
                               atol=1.0)


def test_crop_matches_official_padded_formulation():
    """Folding the official copyMakeBorder pad into the affine map changes nothing."""
    rng = np.random.default_rng(0)
    m = rng.integers(0, 256, (120, 140), dtype=np.uint8)
    res, size_m = 0.05, 3.0
    for pose in ([10.5, 20.25, 1.0], [130.0, 100.0, 4.0], [70.0, 60.0, 0.0]):
        x, y, th = pose
        c = int(round(size_m / res))
        padded = cv2.copyMakeBorder(m, c, c, c, c, cv2.BORDER_CONSTANT, value=255)
        mat = cv2.getRotationMatrix2D((x + c, y + c), math.degrees(th) + 90, 1.0)
        mat[0, 2] += c / 2 - (x + c)
        mat[1, 2] += c / 2 - (y + c)
        ref = cv2.warpAffine(padded, mat, (c, c), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=255)
        ref = cv2.resize(ref, (64, 64), interpolation=cv2.INTER_AREA)
        got = F.crop_oriented(m, np.array(pose), res, size_m=size_m, out_size=64)
        assert np.abs(got.astype(int) - ref.astype(int)).max() <= 1


def test_nearest_crop_of_onehot_stays_onehot(fp):
    oh = F.onehot(F.semantic_labels(F.render_semantic(fp)))
    pose = np.array([50.0, 30.0, 2.2])  # near the corner: part of the crop is off the map
    crop = F.crop_oriented(oh, pose, fp.resolution, out_size=64, nearest=True, border_value=0)
    assert crop.shape == (64, 64, 5)
    assert set(np.unique(crop)) <= {0.0, 1.0}
    assert set(np.unique(crop.sum(-1))) == {0.0, 1.0}  # 0 = off the map (border)
    lab = F.crop_oriented(F.semantic_labels(F.render_semantic(fp)), pose, fp.resolution, out_size=64,
                          nearest=True, border_value=F.LABEL_OTHER)
    assert lab.dtype == np.uint8 and (lab == F.LABEL_OTHER).any() and (lab == F.LABEL_FREE).any()


@settings(max_examples=30, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.sampled_from([0.01, 0.02]), st.booleans())
def test_crop_pixel_mapping_round_trip(a, b, res, oriented):
    local = np.array([a, b])
    uv = F.crop_pixel_from_local(local, res, oriented=oriented)
    np.testing.assert_allclose(F.local_from_crop_pixel(uv, res, oriented=oriented), local, atol=1e-9)


def test_polygon_mask_matches_point_in_polygon():
    el = np.array([[0.31, 0.27], [2.05, 0.27], [2.05, 1.13], [1.17, 1.13], [1.17, 1.9], [0.31, 1.77]])
    res, h, w = 0.05, 44, 46
    mask = plan_geometry.polygon_mask([el], res, h, w)
    rr, cc = np.mgrid[:h, :w]
    contour = (el / res).astype(np.float32).reshape(-1, 1, 2)
    ref = np.array([cv2.pointPolygonTest(contour, (float(c) + 0.5, float(r) + 0.5), False) > 0
                    for r, c in zip(rr.ravel(), cc.ravel())]).reshape(h, w)
    np.testing.assert_array_equal(mask, ref)
    assert mask.sum() * res**2 == pytest.approx(abs(plan_geometry.polygon_area(el)), rel=0.05)


def test_schema_doc_example_is_valid():
    import os
    doc = os.path.join(os.path.dirname(__file__), "..", "docs", "floorplan_schema.md")
    example = open(doc).read().split("```json")[1].split("```")[0]
    fp = F.Floorplan.from_dict(json.loads(example))
    assert len(fp.rooms) == 2 and len(fp.doors) == 1 and fp.width_px == 401


def test_crop_grid_matches_crop_pixels():
    res, n = 0.02, 250  # one grid cell per crop pixel (no resize)
    grid = F.crop_grid_local_m(n)
    assert grid.shape == (n * n, 2)
    vv, uu = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    pix = F.local_from_crop_pixel(np.stack([uu.ravel(), vv.ravel()], -1), res, out_size=n)
    # Same cells up to the half raw pixel by which the official grid centres the pose.
    np.testing.assert_allclose(pix - grid, np.broadcast_to([0.5 * res, -0.5 * res], grid.shape), atol=1e-9)
    # Token 0 is the top-left: ahead of and to the left of the pose.
    assert grid[0, 0] > 2.4 and grid[0, 1] < -2.4
