"""Stage-1 networks: PyTorch-semantics layers, shapes at the official config, jit/eager agreement,
dropout and BatchNorm modes, and properties of the denoiser (parity itself: test_parity.py)."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.models.denoiser import PoseDenoiser, RelativePose, sinusoidal_embedding
from cf2loc_jax.models.encoders import interpolate, layers
from cf2loc_jax.models.encoders.image_encoder import ImageEncoder, pad_to_multiple
from cf2loc_jax.models.encoders.map_encoder import (
    LEGACY_CONVENTION,
    METRIC_CONVENTION,
    map_token_coordinates,
)
from cf2loc_jax.models.encoders.vit import ViTConfig
from cf2loc_jax.models.stage1 import Stage1Config, Stage1Model

def key(seed: int) -> jax.Array:
    """A PRNG key whose sampling compiles fast on CPU (threefry takes seconds per call here)."""
    return jax.random.key(seed, impl="rbg")


KEYS = json.loads((Path(__file__).parent / "fixtures" / "official_keys.json").read_text())

TINY = Stage1Config(
    feature_dim=16,
    num_heads=2,
    image_backbone="cnn",
    freeze_image_backbone=False,
    cnn_channels=(8, 16),
    image_token_grid=(2, 4),
    map_feature_dim=8,
    map_context_blocks=1,
    denoiser_layers=1,
    pose_fourier_bands=2,
    coordinate_convention=METRIC_CONVENTION,
)


def tiny_inputs(batch: int = 2, particles: int = 5, seed: int = 0):
    r = np.random.default_rng(seed)
    return dict(
        image=r.standard_normal((batch, 32, 64, 3)).astype(np.float32),
        floorplan=r.uniform(0, 1, (batch, 32, 32, 1)).astype(np.float32),
        state=r.standard_normal((batch, particles, 4)).astype(np.float32),
        t=r.integers(0, 1000, (batch, particles)).astype(np.int32),
        wh=np.array([[500.0, 400.0], [300.0, 420.0]][:batch], np.float32),
        map_res=0.02,
    )


def random_variables(module, *args, seed: int = 0, method=None, **kwargs):
    """Seeded variables of ``module`` without compiling its ``init`` (shapes via eval_shape)."""
    shapes = jax.eval_shape(
        functools.partial(module.init, method=method, **kwargs), key(0), *args
    )
    r = np.random.default_rng(seed)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if name.endswith("['var']"):
            return r.uniform(0.5, 1.5, leaf.shape).astype(np.float32)
        fan_in = leaf.shape[-2] if len(leaf.shape) >= 2 else 1
        return (r.standard_normal(leaf.shape) / math.sqrt(fan_in)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(fill, shapes)


def _forward_with_context(model, image, floorplan, state, t, wh, map_res):
    ctx = model.context(model.encode(image, floorplan), wh, map_res)
    return model.denoise(state, t, ctx), ctx


@functools.lru_cache(maxsize=None)
def tiny():
    """The tiny model, its variables, inputs, and (one compile) its eval-mode eps and context."""
    model = Stage1Model(TINY)
    x = tiny_inputs()
    variables = random_variables(model, *x.values())
    forward = jax.jit(functools.partial(model.apply, method=_forward_with_context))
    eps, ctx = forward(variables, *x.values())
    return model, variables, x, eps, ctx


# --------------------------------------------------------------------------- layers


def test_gelu_is_the_exact_erf_form():
    x = np.linspace(-4, 4, 101).astype(np.float32)
    exact = 0.5 * x * (1 + np.array([math.erf(v / math.sqrt(2)) for v in x]))
    np.testing.assert_allclose(layers.gelu(jnp.asarray(x)), exact, atol=1e-6)
    assert np.abs(np.asarray(jax.nn.gelu(x, approximate=True)) - exact).max() > 1e-4


def test_layer_and_group_norm_use_two_pass_variance():
    r = np.random.default_rng(1)
    x = (1e3 + r.standard_normal((2, 3, 5, 16))).astype(np.float32)  # large mean: E[x^2]-E[x]^2 fails
    y = layers.LayerNorm(1e-5).apply({"params": {"scale": np.ones(16), "bias": np.zeros(16)}}, x)
    x64 = x.astype(np.float64)
    ref = (x64 - x64.mean(-1, keepdims=True)) / np.sqrt(x64.var(-1, keepdims=True) + 1e-5)
    np.testing.assert_allclose(y, ref, atol=2e-3)
    g = layers.GroupNorm(4).apply({"params": {"scale": np.ones(16), "bias": np.zeros(16)}}, x)
    xg = x64.reshape(2, 3, 5, 4, 4)
    ref = (xg - xg.mean((1, 2, 4), keepdims=True)) / np.sqrt(xg.var((1, 2, 4), keepdims=True) + 1e-5)
    np.testing.assert_allclose(g, ref.reshape(x.shape), atol=2e-3)


def test_batchnorm_has_pytorch_train_and_eval_semantics():
    r = np.random.default_rng(2)
    x = r.standard_normal((3, 4, 5, 6)).astype(np.float32) * 2 + 1
    bn = layers.BatchNorm2d()
    variables = bn.init(key(0), x, train=True)
    np.testing.assert_array_equal(variables["batch_stats"]["mean"], np.zeros(6))  # init: no update
    y, new = bn.apply(variables, x, train=True, mutable=["batch_stats"])
    mean, var = x.mean((0, 1, 2)), x.var((0, 1, 2))
    np.testing.assert_allclose(y, (x - mean) / np.sqrt(var + 1e-5), atol=1e-5)
    n = 3 * 4 * 5
    np.testing.assert_allclose(new["batch_stats"]["mean"], 0.1 * mean, atol=1e-6)
    np.testing.assert_allclose(new["batch_stats"]["var"], 0.9 + 0.1 * var * n / (n - 1), atol=1e-6)
    stats = {"mean": np.full(6, 0.5, np.float32), "var": np.full(6, 4.0, np.float32)}
    y_eval = bn.apply({"params": variables["params"], "batch_stats": stats}, x, train=False)
    np.testing.assert_allclose(y_eval, (x - 0.5) / np.sqrt(4.0 + 1e-5), atol=1e-5)


def test_multihead_attention_packs_q_k_v_like_pytorch():
    r = np.random.default_rng(3)
    d, h = 8, 2
    q_in = r.standard_normal((1, 3, d)).astype(np.float32)
    kv_in = r.standard_normal((1, 5, d)).astype(np.float32)
    w = r.standard_normal((d, 3 * d)).astype(np.float32) * 0.3
    b = r.standard_normal(3 * d).astype(np.float32) * 0.1
    wo = r.standard_normal((d, d)).astype(np.float32) * 0.3
    params = {"in_proj_kernel": w, "in_proj_bias": b, "out_proj": {"kernel": wo, "bias": np.zeros(d)}}
    out = layers.MultiheadAttention(d, h).apply({"params": params}, q_in, kv_in)
    q = q_in @ w[:, :d] + b[:d]
    k = kv_in @ w[:, d : 2 * d] + b[d : 2 * d]
    v = kv_in @ w[:, 2 * d :] + b[2 * d :]
    heads = []
    for i in range(h):
        s = slice(i * d // h, (i + 1) * d // h)
        logits = q[0, :, s] @ k[0, :, s].T / math.sqrt(d // h)
        p = np.exp(logits - logits.max(-1, keepdims=True))
        heads.append((p / p.sum(-1, keepdims=True)) @ v[0, :, s])
    np.testing.assert_allclose(out[0], np.concatenate(heads, -1) @ wo, atol=1e-5)


def test_interpolation_matrices():
    for n_in, n_out in ((26, 6), (46, 40), (3, 40), (5, 5)):
        m = interpolate.bilinear_matrix(n_in, n_out)
        np.testing.assert_allclose(m.sum(1), 1.0, atol=1e-6)
        assert (m >= 0).all()
    np.testing.assert_array_equal(interpolate.bilinear_matrix(7, 7), np.eye(7))
    scale = 26.1 / 37
    by_scale = interpolate.bicubic_matrix(37, 26, scale)
    np.testing.assert_allclose(by_scale.sum(1), 1.0, atol=1e-6)
    # PyTorch maps coordinates by the given scale factor, not by out/in: the maps differ.
    assert np.abs(by_scale - interpolate.bicubic_matrix(37, 26)).max() > 1e-2
    assert interpolate.output_size(37, scale) == 26 and interpolate.output_size(37, 46.1 / 37) == 46


def test_pad_to_multiple_of_the_patch_size():
    x = jnp.ones((1, 360, 640, 3))
    y = pad_to_multiple(x, 14)
    assert y.shape == (1, 364, 644, 3)
    assert float(y[:, 360:].sum()) == 0 and float(y[:, :, 640:].sum()) == 0
    assert float(y[:, :360, :640].sum()) == 360 * 640 * 3


def test_token_coordinate_conventions():
    legacy = map_token_coordinates(2, 3, LEGACY_CONVENTION)
    metric = map_token_coordinates(2, 3, METRIC_CONVENTION)
    np.testing.assert_allclose(legacy[:3, 0], [-1, 0, 1])
    np.testing.assert_allclose(legacy[::3, 1], [-1, 1])
    np.testing.assert_allclose(metric[:3, 0], [-2 / 3, 0, 2 / 3], atol=1e-7)
    np.testing.assert_allclose(metric[::3, 1], [-0.5, 0.5])
    with pytest.raises(ValueError, match="coordinate convention"):
        map_token_coordinates(2, 2, "pixels")


def test_relative_pose_features_are_in_the_particle_frame():
    # Facing +y (theta = 90 deg: sin 1, cos 0): a token straight ahead has local (d, 0).
    state = jnp.array([[[0.0, 0.0, 1.0, 0.0]]])
    coords = jnp.array([[0.0, 0.5], [0.5, 0.0]])
    f = RelativePose(LEGACY_CONVENTION).features(state, coords, jnp.ones((1, 2)), 1.0)
    np.testing.assert_allclose(f[0, 0, 0], [0.5, 0.0, 0.5, 0.25], atol=1e-4)
    np.testing.assert_allclose(f[0, 0, 1], [0.0, -0.5, 0.5, 0.25], atol=1e-4)
    # Metric: offsets in metres (normalised * wh / 2 * res), clipped, then scaled.
    wh = jnp.array([[400.0, 400.0]])
    metric = RelativePose(METRIC_CONVENTION, max_m=1.5, scale_m=0.5)
    f = metric.features(state, coords, wh, 0.02)
    np.testing.assert_allclose(f[0, 0, 0], [1.5 / 0.5, 0.0, 3.0, 9.0], atol=1e-4)  # 2 m clipped
    f = metric.features(state, coords, wh, 0.01)
    np.testing.assert_allclose(f[0, 0, 0], [2.0, 0.0, 2.0, 4.0], atol=1e-4)  # 1 m


def test_sinusoidal_time_embedding():
    e = np.asarray(sinusoidal_embedding(jnp.array([0, 10]), 8))
    np.testing.assert_allclose(e[0], [0, 0, 0, 0, 1, 1, 1, 1])
    f = np.exp(-math.log(10000) * np.arange(4) / 3)
    np.testing.assert_allclose(e[1], np.concatenate([np.sin(10 * f), np.cos(10 * f)]), atol=1e-5)


# --------------------------------------------------------------------------- config


def test_official_defaults_are_the_defaults():
    assert Stage1Config.from_official(KEYS["stage1_s3d_config"]) == Stage1Config()
    sem = Stage1Config.from_official(KEYS["stage1_semantic_config"])
    assert sem.map_input_mode == "semantic_onehot" and sem.map_channels == 5
    assert sem.coordinate_convention == METRIC_CONVENTION
    assert (sem.metric_relative_max_m, sem.metric_relative_scale_m) == (20.0, 5.0)
    legacy = dict(KEYS["stage1_s3d_config"])
    assert "diffusion_coordinate_convention" not in legacy
    with pytest.raises(ValueError, match="map_input_mode"):
        Stage1Config(map_input_mode="rgb")
    with pytest.raises(ValueError, match="coordinate_convention"):
        Stage1Config(coordinate_convention="metric")
    with pytest.raises(ValueError, match="diffusion_map_input_mode"):
        Stage1Config.from_official({})
    with pytest.raises(ValueError, match="freeze_image_backbone=False"):
        Stage1Config(image_backbone="cnn")


def test_shapes_and_parameter_count_at_the_official_config():
    model = Stage1Model(Stage1Config())
    image = jax.ShapeDtypeStruct((2, 360, 640, 3), jnp.float32)
    floorplan = jax.ShapeDtypeStruct((2, 256, 256, 1), jnp.float32)
    state = jax.ShapeDtypeStruct((2, 64, 4), jnp.float32)
    t = jax.ShapeDtypeStruct((2, 64), jnp.int32)
    wh = jax.ShapeDtypeStruct((2, 2), jnp.float32)
    variables = jax.eval_shape(model.init, key(0), image, floorplan, state, t, wh, 0.02)
    count = lambda tree: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))  # noqa: E731
    # Official PoseQueryDiffusionLocalizer: 23,896,332 parameters, of which the ViT's unused
    # mask_token (384) has no counterpart here.
    assert count(variables["params"]) == 23_896_332 - 384
    assert count(variables["params"]["image_encoder"]["backbone"]) == 22_056_576 - 384
    assert count(variables["batch_stats"]) == 2 * (64 * 5 + 128 * 5)
    enc = jax.eval_shape(
        functools.partial(model.apply, method=Stage1Model.encode), variables, image, floorplan
    )
    assert enc.map_tokens.shape == (2, 1024, 128) and enc.map_coords.shape == (1024, 2)
    assert enc.image_tokens.shape == (2, 240, 128) and enc.image_global.shape == (2, 128)
    grid = jax.eval_shape(
        functools.partial(model.apply, method=Stage1Model.backbone_features), variables, image
    )
    assert grid.shape == (2, 26, 46, 384)
    ctx = jax.eval_shape(
        functools.partial(model.apply, method=Stage1Model.context), variables, enc, wh, 0.02
    )
    assert len(ctx.map_kv) == 2 and ctx.map_kv[0][0].shape == (2, 4, 1024, 32)
    eps = jax.eval_shape(
        functools.partial(model.apply, method=Stage1Model.denoise), variables, state, t, ctx
    )
    assert eps.shape == (2, 64, 4)
    semantic = Stage1Model(Stage1Config(map_input_mode="semantic_onehot"))
    fp5 = jax.ShapeDtypeStruct((2, 256, 256, 5), jnp.float32)
    v5 = jax.eval_shape(semantic.init, key(0), image, fp5, state, t, wh, 0.02)
    assert v5["params"]["map_encoder"]["floorplan"]["conv1"]["kernel"].shape == (7, 7, 5, 64)


# --------------------------------------------------------------------------- modes


class JitAgreesWithEager(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_denoise(self):
        model, variables, x, eps_ref, ctx = tiny()
        denoise = functools.partial(model.apply, method=Stage1Model.denoise)
        eps = self.variant(denoise)(variables, x["state"], x["t"], ctx)
        chex.assert_shape(eps, (2, 5, 4))
        np.testing.assert_allclose(eps, eps_ref, atol=1e-5)


def test_dropout_acts_only_in_train_mode():
    model, variables, x, eval_eps, _ = tiny()
    train = jax.jit(functools.partial(model.apply, train=True, mutable=["batch_stats"]))
    a, stats = train(variables, *x.values(), rngs={"dropout": key(1)})
    b, _ = train(variables, *x.values(), rngs={"dropout": key(1)})
    c, _ = train(variables, *x.values(), rngs={"dropout": key(2)})
    np.testing.assert_array_equal(a, b)
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 1e-4
    assert np.abs(np.asarray(a) - np.asarray(eval_eps)).max() > 1e-4
    before = variables["batch_stats"]["map_encoder"]["floorplan"]["bn1"]["mean"]
    after = stats["batch_stats"]["map_encoder"]["floorplan"]["bn1"]["mean"]
    assert np.abs(np.asarray(after) - np.asarray(before)).max() > 0


def _denoise_from_tokens(module, tokens, state, t, coords, image_global, wh, map_res):
    return module(state, t, module.map_kv(tokens), coords, image_global, wh, map_res)


def test_denoiser_treats_particles_independently_and_uses_metres():
    d = PoseDenoiser(feature_dim=16, num_heads=2, num_layers=2, dropout=0.0,
                     fourier_bands=2, relative=RelativePose(METRIC_CONVENTION))
    r = np.random.default_rng(4)
    state = r.standard_normal((2, 6, 4)).astype(np.float32)
    t = r.integers(0, 1000, (2, 6)).astype(np.int32)
    tokens = r.standard_normal((2, 9, 16)).astype(np.float32)
    coords = jnp.asarray(map_token_coordinates(3, 3, METRIC_CONVENTION))
    glob = r.standard_normal((2, 16)).astype(np.float32)
    wh = np.array([[500.0, 400.0], [300.0, 420.0]], np.float32)
    params = random_variables(d, tokens, state, t, coords, glob, wh, 0.02,
                              method=_denoise_from_tokens)
    run = jax.jit(lambda s, t, wh, res: d.apply(params, tokens, s, t, coords, glob, wh, res,
                                                method=_denoise_from_tokens))
    eps = run(state, t, wh, 0.02)
    perm = r.permutation(6)
    np.testing.assert_allclose(run(state[:, perm], t[:, perm], wh, 0.02), eps[:, perm], atol=1e-5)
    # Metric features see metres only: twice the pixels at half the resolution is the same map.
    np.testing.assert_allclose(run(state, t, wh * 2, 0.01), eps, atol=1e-5)
    assert np.abs(np.asarray(run(state, t, wh, 0.01)) - np.asarray(eps)).max() > 1e-4


def test_frozen_vit_gets_no_gradient_but_the_cnn_does():
    vit = ViTConfig(embed_dim=24, depth=1, num_heads=2, mlp_ratio=2.0, pos_grid=4)
    image = np.random.default_rng(5).standard_normal((1, 28, 42, 3)).astype(np.float32)
    for backbone, frozen in (("dinov2_vits14", True), ("cnn", False)):
        encoder = ImageEncoder(16, backbone, vit, (8,), frozen)
        variables = random_variables(encoder, image)
        features = functools.partial(encoder.apply, method=ImageEncoder.backbone_features)

        def loss(params):
            return jnp.sum(features({"params": params}, image) ** 2)

        grads = jax.jit(jax.grad(loss))(variables["params"])
        g_backbone = max(float(jnp.abs(g).max()) for g in jax.tree.leaves(grads["backbone"]))
        assert (g_backbone == 0) == frozen


@pytest.mark.parametrize("chunk", [1, 7, 16])
def test_query_chunked_vit_attention_gives_the_same_tokens(chunk):
    from cf2loc_jax.models.encoders.vit import DinoViT

    cfg = ViTConfig(embed_dim=24, depth=2, num_heads=2)
    image = jax.random.normal(jax.random.key(0), (2, 42, 56, 3))  # 3 x 4 patches + the class token: 13 rows
    params = DinoViT(cfg).init(jax.random.key(1), image)
    whole = DinoViT(cfg).apply(params, image)
    chunked = DinoViT(ViTConfig(embed_dim=24, depth=2, num_heads=2, attention_query_chunk=chunk)).apply(params, image)
    np.testing.assert_allclose(np.asarray(chunked), np.asarray(whole), atol=2e-5, rtol=0)
    with pytest.raises(ValueError, match="attention_query_chunk"):
        ViTConfig(attention_query_chunk=-1)
