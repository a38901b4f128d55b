"""Recall conventions and errors."""

import math

import numpy as np

from cf2loc_jax import metrics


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
    tab = metrics.table({"stage 1": s}).splitlines()
    assert "<= 0.1m" in tab[0] and tab[2].startswith("| stage 1 | 50.0 | 50.0 | 75.0 | 75.0 | 4 |")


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
