"""Image branch of the stage-1 condition encoder: photo -> 240 image tokens + global descriptor.

Official path (``ImagePatchEncoder`` + ``image_norm`` + ``image_mixer``): zero-pad the
normalised image on the bottom/right to a multiple of 14 (360x640 -> 364x644), DINOv2 ViT-S
patch tokens (26x46), bilinear resize of the token grid to 6x40 (``align_corners=False``, no
antialiasing), 1x1 conv 384 -> d, + position MLP of ``linspace(-0.5, 0.5)`` coordinates, LayerNorm,
pre-norm transformer layer(s), LayerNorm. The global descriptor is the token mean.
``backbone_type='cnn'`` swaps the frozen ViT for a small trainable CNN with the same contract.
"""

from __future__ import annotations

import math

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.models.encoders import interpolate
from cf2loc_jax.models.encoders.cnn import SmallCNN
from cf2loc_jax.models.encoders.layers import MLP, LayerNorm, Linear, TransformerEncoderLayer
from cf2loc_jax.models.encoders.vit import DinoViT, ViTConfig

BACKBONES = ("dinov2_vits14", "cnn")


def pad_to_multiple(image: jax.Array, multiple: int) -> jax.Array:
    """Zero-pad ``[B, H, W, C]`` at the bottom and right to multiples of ``multiple``."""
    h, w = image.shape[1:3]
    ph = int(math.ceil(h / multiple) * multiple) - h
    pw = int(math.ceil(w / multiple) * multiple) - w
    return jnp.pad(image, ((0, 0), (0, ph), (0, pw), (0, 0)))


def token_grid_coordinates(rows: int, cols: int) -> np.ndarray:
    """``[rows*cols, 2]`` (x, y) on ``linspace(-0.5, 0.5)``, row-major, as the official image
    position MLP sees them."""
    x = np.linspace(-0.5, 0.5, cols, dtype=np.float64).astype(np.float32)
    y = np.linspace(-0.5, 0.5, rows, dtype=np.float64).astype(np.float32)
    gy, gx = np.meshgrid(y, x, indexing="ij")
    return np.stack([gx, gy], -1).reshape(-1, 2)


class ImageEncoder(nn.Module):
    """``[B, H, W, 3]`` normalised photo -> (tokens ``[B, rows*cols, d]``, global ``[B, d]``)."""

    feature_dim: int = 128
    backbone_type: str = "dinov2_vits14"
    vit: ViTConfig = ViTConfig()
    cnn_channels: tuple[int, ...] = (32, 64, 96, 128)
    freeze_backbone: bool = True
    token_grid: tuple[int, int] = (6, 40)
    num_heads: int = 4
    num_layers: int = 1
    dropout: float = 0.1

    def setup(self):
        if self.backbone_type == "dinov2_vits14":
            self.backbone = DinoViT(self.vit)
        elif self.backbone_type == "cnn":
            self.backbone = SmallCNN(self.cnn_channels)
        else:
            raise ValueError(
                f"image backbone must be one of {BACKBONES}, got {self.backbone_type!r}"
            )
        d = self.feature_dim
        self.proj = Linear(d)
        self.pos_mlp = MLP(d, d)
        self.image_norm = LayerNorm()
        self.mixer_layers = [
            TransformerEncoderLayer(d, self.num_heads, 4 * d, self.dropout)
            for _ in range(self.num_layers)
        ]
        self.mixer_norm = LayerNorm()

    def backbone_features(self, image: jax.Array) -> jax.Array:
        """Backbone feature grid ``[B, h, w, C]`` (ViT: patch tokens of the zero-padded image)."""
        chex.assert_rank(image, 4)
        chex.assert_axis_dimension(image, -1, 3)
        if self.backbone_type == "dinov2_vits14":
            image = pad_to_multiple(image, self.vit.patch_size)
        features = self.backbone(image)
        return jax.lax.stop_gradient(features) if self.freeze_backbone else features

    def grid_features(self, image: jax.Array) -> jax.Array:
        """The backbone's features resized to the token grid ``[B, rows, cols, C]``: what the first
        trained layer reads, constant while the backbone is frozen (the feature cache stores it)."""
        return interpolate.resize_bilinear(self.backbone_features(image), self.token_grid)

    def __call__(self, image: jax.Array | None, train: bool = False,
                 grid: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        """Tokens and global descriptor of ``image``, or of its cached :meth:`grid_features` ``grid``."""
        rows, cols = self.token_grid
        grid = self.grid_features(image) if grid is None else grid
        b = grid.shape[0]
        chex.assert_shape(grid, (b, rows, cols, None))
        tokens = self.proj(grid.reshape(b, rows * cols, -1))
        tokens = tokens + self.pos_mlp(jnp.asarray(token_grid_coordinates(rows, cols)))
        tokens = self.image_norm(tokens)
        for layer in self.mixer_layers:
            tokens = layer(tokens, train)
        tokens = self.mixer_norm(tokens)
        chex.assert_shape(tokens, (b, rows * cols, self.feature_dim))
        return tokens, jnp.mean(tokens, axis=1)
