"""Official state dicts map onto our variables completely, both ways, at full size.

tests/fixtures/official_keys.json holds the key names and shapes of the official
``PoseQueryDiffusionLocalizer`` state dicts at the official S3D (gray, legacy) and semantic
(one-hot, metric) configs and of DA-V2's ``depth_anything_v2_vits.pth`` (written by
tools/make_parity_fixtures from the official code).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from cf2loc_jax.weights import keys as weights
from cf2loc_jax.models.encoders.vit import ViTConfig
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.models.stage1 import Stage1Config

KEYS = json.loads((Path(__file__).parent / "fixtures" / "official_keys.json").read_text())


def synthetic(shapes: dict[str, list[int]]) -> dict[str, np.ndarray]:
    """A state dict with every key: distinct values per tensor so mix-ups show."""
    out = {}
    for i, (key, shape) in enumerate(sorted(shapes.items())):
        if key.endswith("num_batches_tracked"):
            out[key] = np.zeros(shape, np.int64)
        else:
            out[key] = np.full(shape, float(i), np.float32)
    return out


def leaves(tree) -> dict[str, tuple[int, ...]]:
    return {
        jax.tree_util.keystr(path): tuple(np.shape(leaf))
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
    }


@pytest.mark.parametrize("name", ["stage1_s3d", "stage1_semantic"])
def test_official_stage1_maps_completely(name):
    shapes = KEYS[name]
    config = Stage1Config.from_official(KEYS[name + "_config"])
    assert len(shapes) == 351
    converted = weights.convert_stage1(synthetic(shapes), config)
    expected = weights.stage1_variable_shapes(config)
    assert leaves(converted.variables) == leaves(
        {"params": expected["params"], "batch_stats": expected["batch_stats"]}
    )
    assert sorted(converted.buffers) == sorted(weights.SCHEDULE_BUFFERS)
    assert converted.ignored == sorted(
        [k for k in shapes if k.endswith("num_batches_tracked")]
        + ["condition_encoder.image_encoder.backbone.mask_token"]
    )
    mapped = {e.key for e in weights.stage1_entries(config)}
    assert mapped | set(converted.ignored) | set(converted.buffers) == set(shapes)
    n_params = sum(int(np.prod(s)) for s in leaves(converted.params).values())
    n_official = sum(
        int(np.prod(s))
        for k, s in shapes.items()
        if "running_" not in k and "num_batches" not in k and "mask_token" not in k
        and k not in weights.SCHEDULE_BUFFERS
    )
    assert n_params == n_official


def test_layouts_are_transposed_as_pytorch_stores_them():
    shapes = KEYS["stage1_s3d"]
    config = Stage1Config.from_official(KEYS["stage1_s3d_config"])
    sd = synthetic(shapes)
    rng = np.random.default_rng(0)
    probes = {
        "denoiser.pose_mlp.0.weight": ("denoiser", "pose_mlp", "fc1", "kernel"),
        "condition_encoder.map_encoder.layer2.0.conv1.weight": (
            "map_encoder", "floorplan", "layer2_0", "conv1", "kernel"),
        "condition_encoder.map_projection.weight": ("map_encoder", "projection", "kernel"),
        "condition_encoder.map_image_attn.in_proj_weight": (
            "map_encoder", "image_attn", "in_proj_kernel"),
        "condition_encoder.image_encoder.backbone.patch_embed.proj.weight": (
            "image_encoder", "backbone", "patch_embed_kernel"),
    }
    for key in probes:
        sd[key] = rng.standard_normal(shapes[key]).astype(np.float32)
    params = weights.convert_stage1(sd, config).params

    def get(path):
        node = params
        for k in path:
            node = node[k]
        return node

    w = sd["denoiser.pose_mlp.0.weight"]
    np.testing.assert_array_equal(get(probes["denoiser.pose_mlp.0.weight"]), w.T)
    w = sd["condition_encoder.map_encoder.layer2.0.conv1.weight"]  # [O, I, kh, kw]
    k = get(probes["condition_encoder.map_encoder.layer2.0.conv1.weight"])  # [kh, kw, I, O]
    assert k[1, 2, 3, 4] == w[4, 3, 1, 2]
    w = sd["condition_encoder.map_projection.weight"]
    np.testing.assert_array_equal(get(probes["condition_encoder.map_projection.weight"]), w[:, :, 0, 0].T)
    w = sd["condition_encoder.map_image_attn.in_proj_weight"]  # rows q, k, v
    k = get(probes["condition_encoder.map_image_attn.in_proj_weight"])
    np.testing.assert_array_equal(k[:, 128:256], w[128:256].T)  # the key block stays second
    w = sd["condition_encoder.image_encoder.backbone.patch_embed.proj.weight"]
    k = get(probes["condition_encoder.image_encoder.backbone.patch_embed.proj.weight"])
    assert k[5, 7, 2, 100] == w[100, 2, 5, 7]
    bn = weights.convert_stage1(sd, config).batch_stats["map_encoder"]["floorplan"]["bn1"]
    i = sorted(shapes).index("condition_encoder.map_encoder.bn1.running_var")
    assert np.all(bn["var"] == i)


def test_dav2_checkpoint_maps_backbone_and_sets_head_aside():
    shapes = KEYS["dav2_vits"]
    assert any(k.startswith("depth_head.") for k in shapes)
    params = weights.convert_dav2(synthetic(shapes))
    assert leaves(params) == leaves(weights.vit_param_shapes(ViTConfig()))
    config = Stage1Config.from_official(KEYS["stage1_s3d_config"])
    stage1 = weights.convert_stage1(synthetic(KEYS["stage1_s3d"]), config).params
    merged = weights.with_backbone(stage1, params)
    assert leaves(merged) == leaves(stage1)
    assert merged["image_encoder"]["backbone"] is params


def test_strictness_names_the_offending_keys():
    shapes = KEYS["stage1_s3d"]
    config = Stage1Config.from_official(KEYS["stage1_s3d_config"])
    sd = synthetic(shapes)
    with pytest.raises(InputError, match=r"1 unexpected keys: denoiser\.extra\.weight"):
        weights.convert_stage1(dict(sd, **{"denoiser.extra.weight": np.zeros(3)}), config)
    missing = dict(sd)
    del missing["denoiser.blocks.1.ffn.3.bias"]
    with pytest.raises(InputError, match=r"1 missing keys: denoiser\.blocks\.1\.ffn\.3\.bias"):
        weights.convert_stage1(missing, config)
    wrong = dict(sd, **{"denoiser.output.3.weight": np.zeros((5, 128), np.float32)})
    with pytest.raises(InputError, match=r"shape mismatches: denoiser\.output\.3\.weight"):
        weights.convert_stage1(wrong, config)
    # A checkpoint of the other map input mode does not load silently.
    semantic = Stage1Config.from_official(KEYS["stage1_semantic_config"])
    with pytest.raises(InputError, match="map_encoder.conv1.weight"):
        weights.convert_stage1(sd, semantic)
    with pytest.raises(InputError, match="DINOv2 backbone"):
        weights.convert_stage1(sd, Stage1Config(image_backbone="cnn", freeze_image_backbone=False))
