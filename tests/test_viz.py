"""The localization picture puts its marks where the poses are."""

import math

import numpy as np

from cf2loc_jax.evaluation import viz


def test_marks_land_at_poses_and_photo_is_stacked(tmp_path):
    m = np.full((200, 300), 255, np.uint8)
    pose = np.array([150.0, 100.0, 0.0])  # pointing +x (right)
    img = viz.draw_localization(m, 0.02, pose=pose, max_side=300, arrow_m=1.0)
    assert img.shape == (200, 300, 3)
    red = np.all(img == viz.PRED, axis=-1)
    ys, xs = np.nonzero(red)
    assert red.sum() > 20 and xs.min() >= 148 and xs.max() <= 202 and abs(ys.mean() - 100) < 3
    truth = viz.draw_localization(m, 0.02, true_pose=np.array([50.0, 50.0, math.pi / 2]), max_side=300)
    ys, xs = np.nonzero(np.all(truth == viz.TRUE, axis=-1))
    assert ys.min() >= 48 and abs(xs.mean() - 50) < 3  # pointing down (+row)
    photo = np.zeros((36, 64, 3), np.uint8)
    stacked = viz.draw_localization(m, 0.02, particles=np.zeros((5, 3)), modes=np.zeros((1, 3)), photo=photo, max_side=300)
    assert stacked.shape == (200 + 4 + round(36 * 300 / 64), 300, 3)
    viz.write_png(tmp_path / "a" / "x.png", stacked)
    assert (tmp_path / "a" / "x.png").stat().st_size > 100
