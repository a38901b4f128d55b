"""Numerical parity with the official PyTorch code (golden fixtures from tools/make_parity_fixtures).

Every comparison is max |JAX - official| <= 1e-4 on the official module's own outputs, with the
official weights converted by cf2loc_jax.weights.keys. Sampled poses are compared in the
normalised diffusion state (and in pixels at the same tolerance scaled by the map half-size).
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.weights import keys as weights
from cf2loc_jax.models.encoders import interpolate
from cf2loc_jax.models.encoders.map_encoder import CONVENTIONS, ResNetFloorplanEncoder
from cf2loc_jax.models.encoders.vit import DinoViT, ViTConfig, pos_embed_scale
from cf2loc_jax.models.stage1 import Encoding, Stage1Config, Stage1Model

FIXTURES = Path(__file__).parent / "fixtures"
TOL = 1e-4
SHORT = {"legacy": CONVENTIONS[0], "metric": CONVENTIONS[1]}


def _load(name: str):
    return np.load(FIXTURES / name)


def unpack_state(npz, prefix: str = "") -> dict[str, np.ndarray]:
    """Official state dict from a fixture: int8 codes * power-of-two scale, plus raw tensors."""
    out = {}
    for k in npz.files:
        if k.startswith(prefix + "q::"):
            key = k[len(prefix) + 3 :]
            out[key] = npz[k].astype(np.float32) * npz[f"{prefix}s::{key}"]
        elif k.startswith(prefix + "r::"):
            out[k[len(prefix) + 3 :]] = npz[k]
    return out


def vit_config(spec: dict) -> ViTConfig:
    return ViTConfig(
        embed_dim=spec["embed_dim"],
        depth=spec["depth"],
        num_heads=spec["num_heads"],
        mlp_ratio=spec["mlp_ratio"],
        pos_grid=spec["img_size"] // 14,
    )


def assert_close(ours, theirs, tol: float = TOL):
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    assert ours.shape == theirs.shape, (ours.shape, theirs.shape)
    err = float(np.max(np.abs(ours - theirs)))
    assert err <= tol, f"max |JAX - official| = {err:.3g} > {tol}"


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def s1():
    return _load("stage1.npz")


@pytest.fixture(scope="module")
def s1_state(s1):
    return unpack_state(s1)


def s1_config(s1, convention: str, **overrides) -> Stage1Config:
    cfg = dict(json.loads(str(s1["config_json"])), diffusion_coordinate_convention=convention)
    cfg.update(overrides)
    return Stage1Config.from_official(cfg, vit=vit_config(json.loads(str(s1["vit_json"]))))


@pytest.fixture(scope="module")
def s1_inputs(s1):
    return dict(
        image=s1["image"].astype(np.float32),
        floorplan=s1["floorplan"].astype(np.float32) / np.float32(255.0),
        wh=s1["wh"],
        map_res=json.loads(str(s1["config_json"]))["datasets"]["map_res"],
    )


def _image_branch(model, image):
    return model.backbone_features(image), model.image_encoder(image)


def _map_branch(model, floorplan, image_tokens):
    return model.map_encoder(floorplan, image_tokens)


@pytest.fixture(scope="module")
def image_branch(s1, s1_state, s1_inputs):
    """Backbone grid, image tokens and global descriptor (convention-independent), one compile."""
    config = s1_config(s1, SHORT["legacy"])
    variables = weights.convert_stage1(s1_state, config).variables
    run = jax.jit(functools.partial(Stage1Model(config).apply, method=_image_branch))
    grid, (tokens, global_) = run(variables, s1_inputs["image"])
    return grid, tokens, global_


@pytest.fixture(scope="module", params=sorted(SHORT))
def encoded(request, s1, s1_state, s1_inputs, image_branch):
    """Per convention: the model, its variables, the encoding and the sampler context.

    The map branch runs on our image tokens (whose parity is tested on its own), exactly as
    :meth:`Stage1Model.encode` chains the two branches.
    """
    short = request.param
    config = s1_config(s1, SHORT[short])
    model = Stage1Model(config)
    variables = weights.convert_stage1(s1_state, config).variables
    _, image_tokens, image_global = image_branch
    map_branch = jax.jit(functools.partial(model.apply, method=_map_branch))
    map_tokens, map_coords = map_branch(variables, s1_inputs["floorplan"], image_tokens)
    enc = Encoding(map_tokens, map_coords, image_tokens, image_global)
    ctx = model.apply(
        variables, enc, s1_inputs["wh"], s1_inputs["map_res"], method=Stage1Model.context
    )
    denoise = jax.jit(functools.partial(model.apply, method=Stage1Model.denoise))
    return dict(short=short, model=model, variables=variables, enc=enc, ctx=ctx, denoise=denoise)


# --------------------------------------------------------------------------- interpolation


def _resize(x: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The separable resize of :func:`interpolate.resize_separable`, in NumPy (fast to test)."""
    return np.einsum("hH,bHWc,wW->bhwc", rows, x, cols)


def test_bicubic_matches_torch_with_dinov2_scale_factors():
    fx = _load("interp.npz")
    x = fx["bicubic_in"]
    cases = [k for k in fx.files if k.startswith("bicubic_") and k != "bicubic_in"]
    assert len(cases) == 5
    for key in cases:
        gh, gw = (int(v) for v in key.split("_")[1].split("x"))
        sh, sw = (gh + 0.1) / 37, (gw + 0.1) / 37
        rows = interpolate.bicubic_matrix(37, interpolate.output_size(37, sh), sh)
        cols = interpolate.bicubic_matrix(37, interpolate.output_size(37, sw), sw)
        assert_close(_resize(x, rows, cols), fx[key], 1e-5)
    ours = interpolate.resize_bicubic_scale(jnp.asarray(x), (26.1 / 37, 46.1 / 37))
    assert_close(ours, fx["bicubic_26x46"], 1e-5)


def test_bilinear_matches_torch_align_corners_false():
    fx = _load("interp.npz")
    x = fx["bilinear_in"]
    cases = [k for k in fx.files if k.startswith("bilinear_") and k != "bilinear_in"]
    assert len(cases) == 4
    for key in cases:
        h, w = (int(v) for v in key.split("_")[1].split("x"))
        rows, cols = interpolate.bilinear_matrix(26, h), interpolate.bilinear_matrix(46, w)
        assert_close(_resize(x, rows, cols), fx[key], 1e-5)
    assert_close(interpolate.resize_bilinear(jnp.asarray(x), (6, 40)), fx["bilinear_6x40"], 1e-5)


# --------------------------------------------------------------------------- backbone


def test_vit_tokens_match_official_dinov2():
    fx = _load("vit.npz")
    cfg = vit_config(json.loads(str(fx["config_json"])))
    assert cfg.depth == 3 and pos_embed_scale((4, 7), cfg) != (4 / 37, 7 / 37)
    state = {"pretrained." + k: v for k, v in unpack_state(fx).items()}
    params = weights.convert_dav2(state, cfg)
    image = fx["image"].astype(np.float32)
    tokens = jax.jit(DinoViT(cfg).apply)({"params": params}, image)
    b, gh, gw, d = tokens.shape
    assert (gh, gw) == (4, 7)
    assert_close(np.asarray(tokens).reshape(b, gh * gw, d), fx["tokens"])


def test_stage1_backbone_tokens(s1, image_branch):
    tokens = image_branch[0]
    assert tokens.shape[1:3] == (5, 10)  # 68x137 zero-padded to 70x140
    assert_close(np.asarray(tokens).reshape(tokens.shape[0], -1, tokens.shape[-1]), s1["backbone_tokens"])


# --------------------------------------------------------------------------- condition encoder


def test_image_tokens_and_global_descriptor(image_branch, s1):
    assert_close(image_branch[1], s1["image_tokens"])
    assert_close(image_branch[2], s1["image_global"])


def test_map_tokens_gray(encoded, s1):
    short = encoded["short"]
    assert_close(encoded["enc"].map_coords, s1[f"{short}/map_coords"], 1e-6)
    assert_close(encoded["enc"].map_tokens, s1[f"{short}/map_tokens"])


def test_map_tokens_semantic_onehot(s1, s1_state):
    """The map branch alone (on the official image tokens, checked above) with 5-channel input."""
    config = s1_config(s1, SHORT["metric"], diffusion_map_input_mode="semantic_onehot")
    state = dict(s1_state, **unpack_state(s1, "semantic_"))
    variables = weights.convert_stage1(state, config).variables
    onehot = np.eye(5, dtype=np.float32)[s1["labels"]]
    map_branch = jax.jit(functools.partial(Stage1Model(config).apply, method=_map_branch))
    map_tokens, _ = map_branch(variables, onehot, s1["image_tokens"])
    assert_close(map_tokens, s1["semantic/map_tokens"])


def test_batchnorm_train_mode_statistics_and_update(s1, s1_state, s1_inputs):
    config = s1_config(s1, SHORT["legacy"])
    variables = weights.convert_stage1(s1_state, config).variables
    sub = lambda tree: tree["map_encoder"]["floorplan"]  # noqa: E731
    encoder = ResNetFloorplanEncoder(
        config.map_feature_dim, config.map_input_mode, config.map_context_blocks
    )
    features, updated = jax.jit(
        functools.partial(encoder.apply, train=True, mutable=["batch_stats"])
    )(
        {"params": sub(variables["params"]), "batch_stats": sub(variables["batch_stats"])},
        s1_inputs["floorplan"],
    )
    assert_close(features, s1["train/map_features"])
    prefix = "condition_encoder.map_encoder."
    checked = 0
    for entry in weights.stage1_entries(config):
        if entry.collection == "batch_stats":
            node = updated["batch_stats"]
            for k in entry.path[2:]:
                node = node[k]
            assert_close(node, s1["train/" + entry.key[len(prefix) :]], 1e-5)
            checked += 1
    assert checked == 20


# --------------------------------------------------------------------------- denoiser


def test_denoiser_eps_at_several_t(encoded, s1):
    t = s1["den_t"].astype(np.int32)
    assert {0, 999, 500}.issubset(set(t.ravel().tolist()))
    eps = encoded["denoise"](encoded["variables"], s1["den_state"], t, encoded["ctx"])
    assert_close(eps, s1[f"{encoded['short']}/eps"])


def test_conventions_give_different_eps(s1):
    assert np.abs(s1["legacy/eps"] - s1["metric/eps"]).max() > 1e-2


# --------------------------------------------------------------------------- sampler + KDE


def _official_schedule_buffers(s1) -> dict[str, np.ndarray]:
    return {k: s1["r::" + k] for k in weights.SCHEDULE_BUFFERS}


def test_ddim_particles_match_official(encoded, s1):
    diffusion = pytest.importorskip(
        "cf2loc_jax.models.diffusion",
        reason="cf2loc_jax.models.diffusion (cosine schedule + DDIM) is not on this branch yet",
    )
    from cf2loc_jax.core import geometry

    buffers = _official_schedule_buffers(s1)
    schedule = diffusion.cosine_schedule(num_steps=1000, s=0.008)
    assert_close(schedule.betas, buffers["betas"], 1e-6)
    assert_close(schedule.alphas_cumprod, buffers["alpha_cumprod"], 1e-6)
    assert_close(schedule.sqrt_alphas_cumprod, buffers["sqrt_alpha_cumprod"], 1e-6)
    assert_close(schedule.sqrt_one_minus_alphas_cumprod, buffers["sqrt_one_minus_alpha_cumprod"], 1e-6)

    variables, ctx = encoded["variables"], encoded["ctx"]

    def denoise_fn(state, t):
        return encoded["denoise"](variables, state, t, ctx)

    timesteps = diffusion.ddim_timesteps(1000, 10)
    final = diffusion.ddim_sample(denoise_fn, schedule, jnp.asarray(s1["ddim_noise"]), timesteps)
    short = encoded["short"]
    assert_close(final, s1[f"{short}/ddim_state"])
    poses = np.asarray(geometry.state_to_pose(final, jnp.asarray(s1["wh"])[:, None]))
    official = s1[f"{short}/ddim_poses"]
    half = s1["wh"].max() / 2
    assert_close(poses[..., :2], official[..., :2], TOL * half)
    dtheta = np.abs((poses[..., 2] - official[..., 2] + math.pi) % (2 * math.pi) - math.pi)
    assert dtheta.max() <= TOL


def test_kde_pick_matches_official_select_pose_mode(s1):
    kde = pytest.importorskip(
        "cf2loc_jax.models.kde", reason="cf2loc_jax.models.kde (SE(2) KDE) is not on this branch yet"
    )
    cfg = json.loads(str(s1["config_json"]))
    for short in SHORT:
        poses = jnp.asarray(s1[f"{short}/ddim_poses"])
        density = kde.kde_density(
            poses, cfg["datasets"]["map_res"], cfg["diffusion_mode_sigma_m"], cfg["diffusion_mode_sigma_deg"]
        )
        assert_close(density, s1[f"{short}/kde_density"])
        picked = kde.select_top_k(poses, density, 1)
        picked = picked[0] if isinstance(picked, tuple) else picked
        assert_close(np.asarray(picked).reshape(poses.shape[0], 3), s1[f"{short}/kde_pose"], 1e-5)
