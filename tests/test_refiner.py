"""Stage 2: the dense refiner and its in-jit crop against the official code (tests/fixtures/refiner.npz).

Crops: the official ``crop_to_refiner_tensor`` (OpenCV) vs :func:`cf2loc_jax.models.crops.local_crops`
(a gather + resampling matrices): grey levels agree within 1 of 255 (OpenCV's fixed-point
resize weights), labels everywhere but at rounding ties. Network: the official
``DensePoseLocalRefiner`` at a tiny config, converted by :func:`cf2loc_jax.weights.keys.convert_refiner`,
on the official crops: every output within 1e-4.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.models import crops, refiner
from cf2loc_jax.weights import keys as weights
from cf2loc_jax.models.refiner import DenseRefiner, RefinerConfig
from cf2loc_jax.models.stage1 import Stage1Config, Stage1Model
from tests.test_parity import _load, assert_close, unpack_state, vit_config

CROP_CASES = {  # name -> (size_m, out_px, oriented, nearest)
    "oriented_5m_64": (5.0, 64, True, False),
    "oriented_5m_256": (5.0, 256, True, False),
    "oriented_3m_96": (3.0, 96, True, False),
    "axis_5m_64": (5.0, 64, False, False),
    "onehot_5m_64": (5.0, 64, True, True),
}


@pytest.fixture(scope="module")
def fx():
    return _load("refiner.npz")


def _ours(fx, name):
    size_m, out, oriented, nearest = CROP_CASES[name]
    src = fx["raw_labels"] if nearest else fx["raw_map"]
    border = floorplan.LABEL_OTHER if nearest else 255.0
    fn = jax.jit(lambda m, p: crops.local_crops(m, p, float(fx["map_res"]), size_m, out, oriented, nearest, border))
    return np.asarray(fn(jnp.asarray(src[..., None]), jnp.asarray(fx["candidates"])))[..., 0]


@pytest.mark.parametrize("name", sorted(CROP_CASES))
def test_jit_crop_matches_official(fx, name):
    ours, theirs = _ours(fx, name), fx[f"crop/{name}"].astype(np.float32)
    assert ours.shape == theirs.shape
    if CROP_CASES[name][3]:
        assert np.mean(ours != theirs) < 1e-3
    else:
        d = np.abs(ours - theirs)
        assert d.max() <= 1.0 and d.mean() < 0.2, (d.max(), d.mean())
    # The test has teeth: a crop turned by 90 degrees or mirrored is far off.
    for wrong in (np.rot90(ours, 1, axes=(1, 2)), ours[:, :, ::-1], ours[:, ::-1]):
        assert np.mean(np.abs(wrong - theirs)) > 5 * max(np.mean(np.abs(ours - theirs)), 0.1)


def test_host_crop_is_the_official_one(fx):
    """floorplan.crop_oriented (training's crop) reproduces the official crop exactly."""
    for name in ("oriented_5m_64", "oriented_3m_96", "axis_5m_64"):
        size_m, out, oriented, _ = CROP_CASES[name]
        fn = floorplan.crop_oriented if oriented else floorplan.crop_axis_aligned
        got = np.stack([fn(fx["raw_map"], c, float(fx["map_res"]), size_m, out) for c in fx["candidates"]])
        np.testing.assert_array_equal(got, fx[f"crop/{name}"])


def test_crop_heading_points_up():
    """A wall straight ahead of the pose appears above the crop centre, one to its right on the right."""
    img = np.full((400, 400), 255, np.uint8)
    img[100:300, 290:293] = 0  # a wall 1.8 m ahead of a pose at x=200 looking along +x (theta 0)
    img[290:293, 150:250] = 0  # a wall 1.8 m to the pose's right (+y is right of +x here)
    c = np.asarray(crops.local_crops(jnp.asarray(img[..., None]), jnp.array([[200.0, 200.0, 0.0]]), 0.02, 5.0, 250))
    c = c[0, ..., 0]
    rows, cols = np.nonzero(c < 128)
    ahead = rows < 125 - 50
    right = cols > 125 + 50
    assert ahead.any() and right.any()
    assert abs(np.median(rows[ahead]) - (125 - 90)) <= 2  # 90 px = 1.8 m above the centre
    assert abs(np.median(cols[right]) - (125 + 90)) <= 2


# --------------------------------------------------------------------------- network


def tiny_configs(fx) -> tuple[Stage1Config, RefinerConfig]:
    cfg = json.loads(str(fx["config_json"]))
    vit = vit_config(json.loads(str(fx["vit_json"])))
    s1 = Stage1Config.from_official(dict(cfg, diffusion_coordinate_convention="metric_cell_center_v1"), vit=vit)
    return s1, RefinerConfig.from_official(cfg, map_input_mode="gray")


@pytest.fixture(scope="module")
def converted(fx):
    s1_cfg, r_cfg = tiny_configs(fx)
    s1 = weights.convert_stage1(unpack_state(fx, "stage1_"), s1_cfg)
    state = unpack_state(fx, "refiner_")
    r = weights.convert_refiner({"refiner." + k: v for k, v in state.items()}, r_cfg)
    return s1_cfg, r_cfg, s1.variables, r.variables


@pytest.fixture(scope="module")
def outputs(fx, converted):
    s1_cfg, r_cfg, s1_vars, r_vars = converted
    tokens = Stage1Model(s1_cfg).apply(s1_vars, jnp.asarray(fx["image"], jnp.float32), method=Stage1Model.encode_image)
    local = jnp.asarray(fx["crop/oriented_5m_64"][..., None], jnp.float32) / 255.0
    out = DenseRefiner(r_cfg).apply(r_vars, local, jnp.asarray(fx["candidates"]), jnp.asarray(fx["wh"]), tokens)
    return tokens, out


def test_refiner_outputs_match_official(fx, outputs):
    tokens, out = outputs
    assert_close(tokens, fx["image_tokens"])
    assert_close(out.heatmap_logits, fx["heatmap_logits"])
    assert_close(out.dxy_m, fx["dxy_m"])
    assert_close(out.dtheta, fx["dtheta"])
    assert_close(out.score_logit, fx["score_logit"])
    assert_close(refiner.token_local_m(8, 5.0), fx["local_m"], 1e-6)


def test_refined_pose_matches_official(fx, outputs):
    _, out = outputs
    res = float(fx["map_res"])
    refined = refiner.apply_residual(jnp.asarray(fx["candidates"]), out.dxy_m, out.dtheta,
                                     jnp.full((len(fx["candidates"]),), res), jnp.asarray(fx["wh"]))
    assert_close(np.asarray(refined)[:, :2] * res, fx["refined"][:, :2] * res)
    d = np.abs((np.asarray(refined)[:, 2] - fx["refined"][:, 2] + np.pi) % (2 * np.pi) - np.pi)
    assert d.max() <= 1e-4


def test_loss_terms_match_official(fx, outputs):
    _, out = outputs
    batch = {k: jnp.asarray(fx[k]) for k in ("target_dxy_m", "target_dtheta", "score_target")}
    terms = refiner.refiner_loss_terms(out, batch, 5.0, 0.2)
    for ours, theirs in (("xy_loss", "delta_xy_loss"), ("theta_loss", "delta_theta_loss"),
                         ("score_loss", "score_loss"), ("heatmap_loss", "dense_heatmap_loss")):
        assert abs(float(terms[ours]) - float(fx[f"loss/{theirs}"])) <= 1e-4, ours


def test_targets_match_official(fx):
    """The data pipeline's residual and score targets equal the official dataset's."""
    from cf2loc_jax.data.config import DataConfig
    from cf2loc_jax.data.transforms import refiner_targets

    cfg = DataConfig()
    for i, (truth, cand) in enumerate(zip(fx["truth"], fx["candidates"])):
        t = refiner_targets(truth.astype(np.float64), cand.astype(np.float64), float(fx["map_res"]), cfg)
        np.testing.assert_allclose(t["target_dxy_m"], fx["target_dxy_m"][i], atol=1e-4)
        assert abs(t["target_dtheta"] - fx["target_dtheta"][i]) <= 1e-5
        assert abs(t["score_target"] - fx["score_target"][i]) <= 1e-5


def test_jit_crop_path_close_to_official(fx, converted, outputs):
    """The whole refiner on our in-jit crops stays close to the official outputs (crops differ
    by at most one grey level in a few pixels)."""
    s1_cfg, r_cfg, _, r_vars = converted
    tokens, _ = outputs
    local = jnp.asarray(_ours(fx, "oriented_5m_64")[..., None]) / 255.0
    out = DenseRefiner(r_cfg).apply(r_vars, local, jnp.asarray(fx["candidates"]), jnp.asarray(fx["wh"]), tokens)
    assert_close(out.dxy_m, fx["dxy_m"], 2e-3)
    assert_close(out.score_logit, fx["score_logit"], 2e-3)


def test_residual_frame_and_clipping():
    """apply_residual moves along the candidate's heading (forward) and its right, clips to the map."""
    cand = jnp.array([[100.0, 100.0, math.pi / 2]])  # heading +y
    out = refiner.apply_residual(cand, jnp.array([[1.0, 0.0]]), jnp.array([0.1]), jnp.array([0.02]), jnp.array([[500.0, 500.0]]))
    np.testing.assert_allclose(np.asarray(out), [[100.0, 150.0, math.pi / 2 + 0.1]], atol=1e-4)
    out = refiner.apply_residual(cand, jnp.array([[0.0, 1.0]]), jnp.array([0.0]), jnp.array([0.02]), jnp.array([[500.0, 500.0]]))
    np.testing.assert_allclose(np.asarray(out)[0, :2], [50.0, 100.0], atol=1e-4)  # right of +y is -x
    out = refiner.apply_residual(cand, jnp.array([[-5.0, 0.0]]), jnp.array([0.0]), jnp.array([0.02]), jnp.array([[500.0, 500.0]]))
    np.testing.assert_allclose(np.asarray(out)[0, :2], [100.0, 0.0], atol=1e-4)


def test_pick_best_uses_score_and_validity():
    refined = jnp.arange(2 * 3 * 3, dtype=jnp.float32).reshape(2, 3, 3)
    score = jnp.array([[0.1, 0.9, 0.5], [2.0, 1.0, 3.0]])
    valid = jnp.array([[True, True, True], [True, True, False]])
    best = np.asarray(refiner.pick_best(refined, score, valid))
    np.testing.assert_array_equal(best, np.asarray(refined)[[0, 1], [1, 0]])


def test_full_size_official_keys_map(fx):
    """Every key of the official full-size refiners maps or is on the never-read list."""
    from tests.test_convert import KEYS

    for name, mode in (("refiner_s3d", "gray"), ("refiner_semantic", "semantic_onehot")):
        shapes = {k: np.zeros(v, np.float32) for k, v in KEYS[name].items()}
        assert all(k.startswith("refiner.") for k in shapes)
        for own in (False, True):
            cfg = RefinerConfig(map_input_mode=mode, own_image_branch=own)
            done = weights.convert_refiner(shapes, cfg)
            n = sum(x.size for x in jax.tree.leaves(done.variables))
            assert n > 0
            assert all(k.startswith(weights.REFINER_UNUSED) or k.endswith("num_batches_tracked")
                       or (not own and k.startswith(("refiner.image_encoder.", "refiner.image_norm.", "refiner.image_mixer.")))
                       for k in done.ignored)
