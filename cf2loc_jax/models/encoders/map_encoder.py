"""Map branch of the stage-1 condition encoder: floorplan -> image-conditioned map tokens.

Official path (``ResNetFloorplanEncoder`` + the map half of ``ImageConditionedMapEncoder``):
the floorplan (256x256; 1 gray channel, the mean of RGB if 3 are given, or 5 one-hot semantic
channels) goes through ResNet-18 ``conv1/bn1/relu/maxpool/layer1/layer2`` (BatchNorm), a 1x1
conv 128 -> 64 + GroupNorm + GELU and residual GroupNorm context blocks, then a 1x1 conv 64 -> d
(no bias): 32x32 map tokens in row-major order. A position MLP of the token coordinates is
added, then LayerNorm, cross-attention from map tokens to the image tokens with a residual
LayerNorm, and an FFN with a residual LayerNorm.

Token coordinates follow the model's coordinate convention:
``legacy_normalized_v0`` puts token centres on ``linspace(-1, 1)`` (the S3D gray checkpoint);
``metric_cell_center_v1`` puts them at cell centres ``(i + 0.5) / n * 2 - 1`` of the same
normalised map extent the pose state uses.
"""

from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.models.encoders.layers import (
    MLP,
    BatchNorm2d,
    Conv2d,
    GroupNorm,
    LayerNorm,
    Linear,
    MultiheadAttention,
    gelu,
    kaiming_normal_fan_out,
)

LEGACY_CONVENTION = "legacy_normalized_v0"
METRIC_CONVENTION = "metric_cell_center_v1"
CONVENTIONS = (LEGACY_CONVENTION, METRIC_CONVENTION)

MAP_INPUT_CHANNELS = {"gray": 1, "semantic_onehot": 5}
MAP_STRIDE = 8  # conv1 (2) * maxpool (2) * layer2 (2)


def map_token_coordinates(rows: int, cols: int, convention: str) -> np.ndarray:
    """``[rows*cols, 2]`` normalised (x, y) of the map tokens, row-major."""
    if convention == METRIC_CONVENTION:
        x = ((np.arange(cols, dtype=np.float32) + np.float32(0.5)) / np.float32(cols)) * 2 - 1
        y = ((np.arange(rows, dtype=np.float32) + np.float32(0.5)) / np.float32(rows)) * 2 - 1
    elif convention == LEGACY_CONVENTION:
        x = np.linspace(-1.0, 1.0, cols, dtype=np.float64).astype(np.float32)
        y = np.linspace(-1.0, 1.0, rows, dtype=np.float64).astype(np.float32)
    else:
        raise ValueError(f"coordinate convention must be one of {CONVENTIONS}, got {convention!r}")
    gy, gx = np.meshgrid(y.astype(np.float32), x.astype(np.float32), indexing="ij")
    return np.stack([gx, gy], -1).reshape(-1, 2)


class BasicBlock(nn.Module):
    """torchvision's ResNet ``BasicBlock`` (with a 1x1 conv + BN downsample when needed)."""

    features: int
    stride: int = 1

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        conv = dict(use_bias=False, kernel_init=kaiming_normal_fan_out)
        h = Conv2d(self.features, 3, self.stride, 1, name="conv1", **conv)(x)
        h = nn.relu(BatchNorm2d(name="bn1")(h, train))
        h = Conv2d(self.features, 3, 1, 1, name="conv2", **conv)(h)
        h = BatchNorm2d(name="bn2")(h, train)
        if self.stride != 1 or x.shape[-1] != self.features:
            x = Conv2d(self.features, 1, self.stride, 0, name="downsample_conv", **conv)(x)
            x = BatchNorm2d(name="downsample_bn")(x, train)
        return nn.relu(x + h)


class ContextBlock(nn.Module):
    """``gelu(x + GN(conv(gelu(GN(conv(x))))))`` with 3x3 convs, no bias."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        groups = min(8, self.features)
        h = Conv2d(self.features, 3, 1, 1, use_bias=False, name="conv1")(x)
        h = gelu(GroupNorm(groups, name="norm1")(h))
        h = Conv2d(self.features, 3, 1, 1, use_bias=False, name="conv2")(h)
        return gelu(x + GroupNorm(groups, name="norm2")(h))


OFFICIAL_RESNET_WIDTHS = (64, 128)  # ResNet-18 stem/layer1, layer2


class ResNetFloorplanEncoder(nn.Module):
    """``[B, H, W, C]`` floorplan -> ``[B, H/8, W/8, feature_dim]``.

    ``widths`` are the stem/layer1 and layer2 channels: ResNet-18's (64, 128) officially; CPU
    configs may narrow them (a deviation: such weights do not load into the official model).
    """

    feature_dim: int = 64
    input_mode: str = "gray"
    context_blocks: int = 2
    widths: tuple[int, int] = OFFICIAL_RESNET_WIDTHS

    @nn.compact
    def __call__(self, floorplan: jax.Array, train: bool = False) -> jax.Array:
        chex.assert_rank(floorplan, 4)
        if self.input_mode not in MAP_INPUT_CHANNELS:
            raise ValueError(
                f"map input mode must be one of {sorted(MAP_INPUT_CHANNELS)}, got {self.input_mode!r}"
            )
        x = floorplan.astype(jnp.float32)
        if self.input_mode == "gray" and x.shape[-1] == 3:
            x = jnp.mean(x, axis=-1, keepdims=True)
        chex.assert_axis_dimension(x, -1, MAP_INPUT_CHANNELS[self.input_mode])
        # conv1 is rebuilt by the official code for 1/5 input channels: PyTorch's default init.
        stem, wide = self.widths
        x = Conv2d(stem, 7, 2, 3, use_bias=False, name="conv1")(x)
        x = nn.relu(BatchNorm2d(name="bn1")(x, train))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        for name, features, stride in (("layer1", stem, 1), ("layer2", wide, 2)):
            x = BasicBlock(features, stride, name=f"{name}_0")(x, train)
            x = BasicBlock(features, 1, name=f"{name}_1")(x, train)
        x = Conv2d(self.feature_dim, 1, use_bias=False, name="proj")(x)
        x = gelu(GroupNorm(min(8, self.feature_dim), name="proj_norm")(x))
        for i in range(self.context_blocks):
            x = ContextBlock(self.feature_dim, name=f"context_{i}")(x)
        return x


class MapEncoder(nn.Module):
    """Floorplan + image tokens -> (map tokens ``[B, N, d]``, coordinates ``[N, 2]``)."""

    feature_dim: int = 128
    map_feature_dim: int = 64
    input_mode: str = "gray"
    context_blocks: int = 2
    resnet_widths: tuple[int, int] = OFFICIAL_RESNET_WIDTHS
    num_heads: int = 4
    dropout: float = 0.1
    coordinate_convention: str = LEGACY_CONVENTION

    @nn.compact
    def __call__(
        self, floorplan: jax.Array, image_tokens: jax.Array, train: bool = False
    ) -> tuple[jax.Array, jax.Array]:
        d = self.feature_dim
        b = floorplan.shape[0]
        chex.assert_rank(image_tokens, 3)
        chex.assert_axis_dimension(image_tokens, 0, b)
        features = ResNetFloorplanEncoder(
            self.map_feature_dim, self.input_mode, self.context_blocks, self.resnet_widths, name="floorplan"
        )(floorplan, train)
        rows, cols = features.shape[1:3]
        tokens = Linear(d, use_bias=False, name="projection")(features.reshape(b, rows * cols, -1))
        coords = jnp.asarray(map_token_coordinates(rows, cols, self.coordinate_convention))
        tokens = tokens + MLP(d, d, name="pos_mlp")(coords)
        tokens = LayerNorm(name="norm")(tokens)
        attended = MultiheadAttention(d, self.num_heads, self.dropout, name="image_attn")(
            tokens, image_tokens, train
        )
        tokens = LayerNorm(name="image_norm")(tokens + attended)
        ffn = MLP(4 * d, d, self.dropout, name="ffn")(tokens, train)
        tokens = LayerNorm(name="ffn_norm")(tokens + ffn)
        chex.assert_shape(tokens, (b, rows * cols, d))
        return tokens, coords
