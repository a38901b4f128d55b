"""Recall conventions and errors."""

import math
import os

import numpy as np
import pytest

from cf2loc_jax.evaluation import metrics


def test_errors_and_both_conventions():
    true = np.array([[100.0, 100.0, 0.0]] * 4)
    pred = true.copy()
    pred[0, 0] += 5.0  # 0.1 m at 0.02 m/px: counted by <= but not by <
    pred[1, 0] += 50.0  # 1.0 m exactly
    pred[2, 2] = math.radians(350.0)  # 10 deg off across the wrap
    pred[3, 1] += 100.0  # 2 m
    xy, th = metrics.pose_errors(pred, true, 0.02)
    np.testing.assert_allclose(xy, [0.1, 1.0, 0.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(th, [0, 0, 10, 0], atol=1e-9)
    r = metrics.recalls(xy, th)
    assert r["recall_le_0.1m"] == 50.0 and r["recall_lt_0.1m"] == 25.0
    assert r["recall_le_1m"] == 75.0 and r["recall_lt_1m"] == 50.0
    assert r["recall_le_1m_30deg"] == 75.0
    s = metrics.summary(xy, th)
    assert s["count"] == 4 and s["median_xy_m"] == np.median(xy)
    tab = metrics.table({"stage 1": s}, intervals=False).splitlines()
    assert "<= 0.1m" in tab[0] and tab[2].startswith("| stage 1 | 50.0 | 50.0 | 75.0 | 75.0 | 4 |")
    lo, hi = metrics.wilson_interval(50.0, 4)
    assert f"| 50.0 ({lo:.1f}-{hi:.1f}) |" in metrics.table({"stage 1": s}).splitlines()[2]


def test_oracle_recall_uses_first_n_particles():
    true = np.array([[0.0, 0.0, 0.0]])
    parts = np.zeros((1, 64, 3))
    parts[0, :, 0] = 1000.0  # all far ...
    parts[0, 40, 0] = 10.0  # ... but particle 40 (in the first 64, not the first 32)
    r = metrics.oracle_recalls(parts, true, 0.02)
    assert r["best_of_8_le_1m"] == 0 and r["best_of_32_le_1m"] == 0 and r["best_of_64_le_1m"] == 100
    few = metrics.oracle_recalls(parts[:, :20], true, 0.02)  # 20 particles: best-of-8 and best-of-20, no more
    assert sorted(few) == ["best_of_20_le_1m", "best_of_20_le_1m_30deg", "best_of_8_le_1m", "best_of_8_le_1m_30deg"]


def test_random_pose_chance_level():
    free = np.zeros((500, 500), bool)
    free[:, :] = True  # 10 m x 10 m at 0.02 m/px
    true = np.array([[250.0, 250.0, 0.0]])
    hit, hit30 = metrics.random_pose_hits(free, true, 0.02, samples=20000)
    assert abs(hit[0] - math.pi / 100.0) < 0.01  # area of the 1 m disc over 100 m^2
    assert abs(hit30[0] - hit[0] / 6.0) < 0.006


def leaky_plan():
    """Two rooms either side of a 0.12 m wall whose body is open at both ends (as room outlines
    leave it): the door's gap is cut in both faces but nothing closes the body at its jambs, so
    the doorway reaches into the wall body and through it to the outside."""
    from cf2loc_jax.floorplan import plan as F

    a = [[0.51, 0.51], [4.51, 0.51], [4.51, 3.51], [0.51, 3.51]]
    b = [[4.63, 0.51], [7.51, 0.51], [7.51, 3.51], [4.63, 3.51]]
    walls = [[a[0], a[1]], [a[2], a[3]], [a[3], a[0]], [b[0], b[1]], [b[1], b[2]], [b[2], b[3]]]
    for x in (4.51, 4.63):
        walls += [[[x, 0.51], [x, 1.51]], [[x, 2.41], [x, 3.51]]]
    return F.Floorplan.fit(walls, [np.array(a), np.array(b)], 0.02, wall_thickness=0.12,
                           doors=[[[4.57, 1.51], [4.57, 2.41]]])


def test_chance_level_counts_the_rooms_not_a_leaking_flood_fill(tmp_path):
    from cf2loc_jax.floorplan import plan as F
    from cf2loc_jax.floorplan import geometry as plan_geometry
    from cf2loc_jax.floorplan import check as floorplan_check
    from cf2loc_jax.data import layouts as L
    from cf2loc_jax.synthetic.houses import PRESETS
    from cf2loc_jax.synthetic.render import Camera
    from cf2loc_jax.synthetic.writer import DatasetSpec, write_dataset

    fp = leaky_plan()
    found = floorplan_check.find_problems(fp)
    # Valid, with a warning about exactly this leak: each room opens into the wall body.
    assert [(f.kind, f.subject) for f in found] == [("open-to-outside", "room 0"), ("open-to-outside", "room 1")]
    gray = plan_geometry.render_gray(fp)
    true = np.array([[2.0 / 0.02, 2.0 / 0.02, 0.0]])
    flood = F.flood_free_space(gray, true)
    rooms, source = F.camera_free_space(gray, 0.02, true, None)
    assert source == F.FREE_SPACE_FLOOD and np.array_equal(rooms, flood)
    path = tmp_path / "leaky.json"
    fp.to_json(path)
    rooms, source = F.camera_free_space(gray, 0.02, true, str(path))
    assert source == F.FREE_SPACE_ROOMS and np.array_equal(rooms, plan_geometry.free_mask(fp))
    assert flood[5, 5] and not rooms[5, 5]  # the flood fill reached the outside corner
    assert flood.sum() > 1.5 * rooms.sum()
    # Through a dataset rendered from the plan: the rooms give the higher, honest chance level.
    root = tmp_path / "ds"
    spec = DatasetSpec(scenes=1, views_per_scene=3, seed=0, camera=Camera(24, 40), house=PRESETS["small"],
                       val_fraction=0.0, test_fraction=1.0, floorplans=(str(path),))
    write_dataset(root, spec, progress=False)
    ds = L.open_dataset(root, "s3d", "test")
    by_rooms = metrics.chance_level(ds, np.arange(len(ds)))
    assert by_rooms["free_space"] == f"{F.FREE_SPACE_ROOMS} (1 scene)"
    os.remove(root / "scene_00000" / "scene.json")  # a raster-only dataset: the labelled fallback
    ds = L.open_dataset(root, "s3d", "test")
    by_flood = metrics.chance_level(ds, np.arange(len(ds)))
    assert by_flood["free_space"] == f"{F.FREE_SPACE_FLOOD} (1 scene)"
    assert by_rooms["recall_le_1m"] > by_flood["recall_le_1m"] + 1.0  # percentage points (512 samples a query)


def test_wilson_interval_covers_the_truth_about_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    p, n, hits = 0.22, 160, 0
    for _ in range(2000):
        k = rng.binomial(n, p)
        lo, hi = metrics.wilson_interval(100.0 * k / n, n)
        hits += lo <= 100 * p <= hi
    assert 0.93 <= hits / 2000 <= 0.97
    lo, hi = metrics.wilson_interval(0.0, 20)
    assert lo == 0.0 and 10.0 < hi < 20.0  # stays in range at 0 %
    assert metrics.wilson_interval(0.0, 640)[0] == 0.0 and metrics.wilson_interval(100.0, 640)[1] == 100.0
    # 160 photos: about +-6 points at 22 % (the quickstart's old test split).
    lo, hi = metrics.wilson_interval(21.9, 160)
    assert 5.0 < 21.9 - lo < 7.5 and 5.0 < hi - 21.9 < 7.5


def test_score_auc_ranks_right_candidates_within_queries():
    """1 when every right candidate (1 m + 30 deg) outscores the wrong ones of its query, 0 when
    reversed, 0.5 for a constant score; invalid candidates and queries without both kinds are left out."""
    xy = np.array([[0.2, 3.0, 0.5, 4.0], [5.0, 5.0, 5.0, 0.1], [0.1, 0.1, 0.1, 0.1]])
    th = np.array([[5.0, 5.0, 90.0, 5.0], [5.0, 5.0, 5.0, 5.0], [1.0, 1.0, 1.0, 1.0]])
    valid = np.ones(xy.shape, bool)
    right_first = np.array([[2.0, 1.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    assert metrics.score_auc(xy, th, right_first, valid) == 1.0
    assert metrics.score_auc(xy, th, -right_first, valid) == 0.0
    assert metrics.score_auc(xy, th, np.zeros_like(xy), valid) == 0.5
    # query 0: candidate 2 is near but 90 deg off, so it is wrong; hiding the others leaves it alone
    mixed = right_first.copy()
    mixed[0, 2] = 3.0  # a wrong candidate now beats the right one in query 0
    assert metrics.score_auc(xy, th, mixed, valid) == pytest.approx(0.5 * (2 / 3 + 1.0))
    only_right = valid.copy()
    only_right[0, 1:] = False
    assert metrics.score_auc(xy, th, mixed, only_right) == 1.0  # query 0 no longer counts
    assert metrics.score_auc(xy[2:], th[2:], right_first[2:], valid[2:]) is None
