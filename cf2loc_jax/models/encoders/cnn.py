"""A small trainable CNN image backbone for CPU-sized configs.

Not part of the official model: it stands in for the frozen DINOv2 ViT when no pretrained
weights are available (the embedded synthetic default). It has the ViT backbone's contract,
``[B, H, W, 3] -> [B, h, w, C]`` feature grid, so the rest of the image branch (resize to the
token grid, projection, position MLP, transformer) is shared unchanged. Each stage is a stride-2
3x3 convolution, GroupNorm and GELU, followed by a stride-1 3x3 residual convolution.
"""

from __future__ import annotations

import chex
import flax.linen as nn
import jax

from cf2loc_jax.models.encoders.layers import Conv2d, GroupNorm, gelu


class SmallCNN(nn.Module):
    """Feature grid at stride ``2 ** len(channels)``; ``channels[-1]`` output channels."""

    channels: tuple[int, ...] = (32, 64, 96, 128)
    groups: int = 8

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        chex.assert_rank(image, 4)
        x = image
        for i, c in enumerate(self.channels):
            x = Conv2d(c, 3, stride=2, padding=1, use_bias=False, name=f"down_{i}")(x)
            x = gelu(GroupNorm(min(self.groups, c), name=f"down_norm_{i}")(x))
            h = Conv2d(c, 3, padding=1, use_bias=False, name=f"res_{i}")(x)
            x = gelu(x + GroupNorm(min(self.groups, c), name=f"res_norm_{i}")(h))
        return x
