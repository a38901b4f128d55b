"""The stage-1 network of CF2Loc: condition encoder (image + floorplan) and pose denoiser.

One Flax module with separate entry points, each usable through ``apply(..., method=...)``:

- :meth:`Stage1Model.encode`: image + floorplan -> :class:`Encoding` (map tokens and their
  coordinates, image tokens, global image descriptor); run once per query.
- :meth:`Stage1Model.encode_image`: the image tokens alone (what the stage-2 refiner reads).
- :meth:`Stage1Model.context`: an :class:`Encoding` + map size and resolution -> :class:`Context`
  holding the per-block map keys/values, computed once and reused by every sampler step.
- :meth:`Stage1Model.denoise`: ``(state [B, P, 4], t [B, P], context) -> eps [B, P, 4]``.
- ``__call__`` chains the three (used by ``init`` and by the training loss).

:class:`Stage1Config` holds the architecture; its defaults are the official S3D model
(configs/PoseQueryDiffusion_S3D.yaml) and :meth:`Stage1Config.from_official` reads an official
flat config / checkpoint ``hyper_parameters``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import chex
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from cf2loc_jax.models.denoiser import MapKV, PoseDenoiser, RelativePose
from cf2loc_jax.models.encoders import interpolate
from cf2loc_jax.models.encoders.image_encoder import BACKBONES, ImageEncoder
from cf2loc_jax.models.encoders.layers import Linear
from cf2loc_jax.models.encoders.map_encoder import (
    CONVENTIONS,
    LEGACY_CONVENTION,
    MAP_INPUT_CHANNELS,
    MapEncoder,
)
from cf2loc_jax.models.encoders.vit import ViTConfig


@dataclasses.dataclass(frozen=True)
class Stage1Config:
    """Stage-1 architecture (official key in brackets where one exists)."""

    feature_dim: int = 128  # diffusion_feature_dim
    num_heads: int = 4  # diffusion_num_heads
    dropout: float = 0.1  # diffusion_dropout
    image_backbone: str = "dinov2_vits14"  # image_encoder: vits | "cnn" (ours, CPU configs)
    vit: ViTConfig = ViTConfig()
    cnn_channels: tuple[int, ...] = (32, 64, 96, 128)
    freeze_image_backbone: bool = True  # freeze_image_backbone (stop_gradient on its output)
    image_token_grid: tuple[int, int] = (6, 40)  # image_token_grid
    image_layers: int = 1  # diffusion_image_layers
    map_input_mode: str = "gray"  # diffusion_map_input_mode: gray | semantic_onehot
    map_feature_dim: int = 64  # diffusion_map_feature_dim
    map_resnet_widths: tuple[int, int] = (64, 128)  # ResNet-18's; narrower only in CPU configs (ours)
    # Ours, off officially: a linear head that reads depth40 off the image tokens (trained with
    # an auxiliary L1 loss). It stands in for DA-V2's depth pretraining when the image backbone
    # is trained from scratch (CPU configs); the official checkpoints have no such head.
    depth_head: bool = False
    depth_columns: int = 40
    map_context_blocks: int = 2  # diffusion_map_context_blocks
    denoiser_layers: int = 2  # diffusion_denoiser_layers
    pose_fourier_bands: int = 4  # diffusion_pose_fourier_bands
    coordinate_convention: str = LEGACY_CONVENTION  # diffusion_coordinate_convention
    metric_relative_max_m: float = 20.0  # diffusion_metric_relative_max_m
    metric_relative_scale_m: float = 5.0  # diffusion_metric_relative_scale_m
    # Ours, on officially: False drops the denoiser's relative-pose attention bias and its
    # parameters (the ablation of bin/ablate); official checkpoints always have it.
    relative_bias: bool = True

    def __post_init__(self):
        checks = [
            (self.image_backbone in BACKBONES, f"image_backbone must be one of {BACKBONES}"),
            (self.map_input_mode in MAP_INPUT_CHANNELS,
             f"map_input_mode must be one of {sorted(MAP_INPUT_CHANNELS)}"),
            (self.coordinate_convention in CONVENTIONS,
             f"coordinate_convention must be one of {CONVENTIONS}"),
            (self.feature_dim % self.num_heads == 0, "feature_dim must be divisible by num_heads"),
            (self.vit.embed_dim % self.vit.num_heads == 0, "vit.embed_dim must divide by its heads"),
            (self.map_feature_dim % min(8, self.map_feature_dim) == 0,
             "map_feature_dim must be divisible by 8 (GroupNorm)"),
            (all(c % min(8, c) == 0 for c in self.cnn_channels), "cnn_channels must divide by 8"),
            (self.metric_relative_max_m > 0 and self.metric_relative_scale_m > 0,
             "metric_relative_max_m and metric_relative_scale_m must be positive"),
            (len(self.image_token_grid) == 2, "image_token_grid must be (rows, cols)"),
            (not (self.image_backbone == "cnn" and self.freeze_image_backbone),
             "the cnn backbone starts from random weights: set freeze_image_backbone=False"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"Stage1Config: {msg}")

    @property
    def map_channels(self) -> int:
        return MAP_INPUT_CHANNELS[self.map_input_mode]

    @classmethod
    def from_official(cls, cfg: Mapping[str, Any], **overrides) -> "Stage1Config":
        """From an official flat config (YAML or a checkpoint's ``hyper_parameters``).

        Uses the official code's defaults for absent keys (a missing
        ``diffusion_coordinate_convention`` means ``legacy_normalized_v0``);
        ``diffusion_map_input_mode`` is required there and here.
        """
        if cfg.get("image_encoder", "vits") != "vits":
            raise ValueError(f"only the vits image encoder is supported, got {cfg['image_encoder']!r}")
        if "diffusion_map_input_mode" not in cfg:
            raise ValueError("official config lacks diffusion_map_input_mode")
        fields = dict(
            feature_dim=int(cfg.get("diffusion_feature_dim", 128)),
            num_heads=int(cfg.get("diffusion_num_heads", 4)),
            dropout=float(cfg.get("diffusion_dropout", 0.1)),
            freeze_image_backbone=bool(cfg.get("freeze_image_backbone", True)),
            image_token_grid=tuple(int(v) for v in cfg.get("image_token_grid", (6, 40))),
            image_layers=int(cfg.get("diffusion_image_layers", 1)),
            map_input_mode=str(cfg["diffusion_map_input_mode"]),
            map_feature_dim=int(cfg.get("diffusion_map_feature_dim", 64)),
            map_context_blocks=int(cfg.get("diffusion_map_context_blocks", 2)),
            denoiser_layers=int(cfg.get("diffusion_denoiser_layers", 2)),
            pose_fourier_bands=int(cfg.get("diffusion_pose_fourier_bands", 4)),
            coordinate_convention=str(
                cfg.get("diffusion_coordinate_convention", LEGACY_CONVENTION)
            ),
            metric_relative_max_m=float(cfg.get("diffusion_metric_relative_max_m", 20.0)),
            metric_relative_scale_m=float(cfg.get("diffusion_metric_relative_scale_m", 5.0)),
        )
        fields.update(overrides)
        return cls(**fields)


@flax.struct.dataclass
class Encoding:
    """What the condition encoder computes once per query."""

    map_tokens: jax.Array  # [B, N, d]
    map_coords: jax.Array  # [N, 2] normalised (x, y) of the map tokens
    image_tokens: jax.Array  # [B, T, d]
    image_global: jax.Array  # [B, d]


@flax.struct.dataclass
class Context:
    """Everything a denoiser step needs besides the particle states and times."""

    map_kv: MapKV  # per block (keys, values) [B, heads, N, d/heads]
    map_coords: jax.Array  # [N, 2]
    image_global: jax.Array  # [B, d]
    wh: jax.Array  # [B, 2] full-resolution map width, height in pixels
    map_res: jax.Array  # [B] metres per pixel


class Stage1Model(nn.Module):
    """Condition encoder + pose denoiser (see the module docstring for the entry points)."""

    config: Stage1Config = Stage1Config()

    def setup(self):
        c = self.config
        self.image_encoder = ImageEncoder(
            feature_dim=c.feature_dim,
            backbone_type=c.image_backbone,
            vit=c.vit,
            cnn_channels=c.cnn_channels,
            freeze_backbone=c.freeze_image_backbone,
            token_grid=c.image_token_grid,
            num_heads=c.num_heads,
            num_layers=c.image_layers,
            dropout=c.dropout,
        )
        self.map_encoder = MapEncoder(
            feature_dim=c.feature_dim,
            map_feature_dim=c.map_feature_dim,
            resnet_widths=c.map_resnet_widths,
            input_mode=c.map_input_mode,
            context_blocks=c.map_context_blocks,
            num_heads=c.num_heads,
            dropout=c.dropout,
            coordinate_convention=c.coordinate_convention,
        )
        self.denoiser = PoseDenoiser(
            feature_dim=c.feature_dim,
            num_heads=c.num_heads,
            num_layers=c.denoiser_layers,
            dropout=c.dropout,
            fourier_bands=c.pose_fourier_bands,
            relative=RelativePose(
                c.coordinate_convention, c.metric_relative_max_m, c.metric_relative_scale_m
            ),
            relative_bias=c.relative_bias,
        )

        if c.depth_head:
            self.depth_proj = Linear(1, name="depth_head")

    def predict_depth(self, image_tokens: jax.Array) -> jax.Array:
        """``depth_columns`` depths ``[B, D]`` in metres (image left to right) from the image
        tokens: mean over token rows, linear resampling of the token columns to ``D``, a linear
        map, softplus. Only with ``config.depth_head``."""
        b = image_tokens.shape[0]
        rows, cols = self.config.image_token_grid
        per_column = jnp.mean(image_tokens.reshape(b, rows, cols, -1), axis=1)  # [B, cols, d]
        resample = jnp.asarray(interpolate.bilinear_matrix(cols, self.config.depth_columns))  # [D, cols]
        per_column = jnp.einsum("kc,bcd->bkd", resample, per_column)
        return jax.nn.softplus(self.depth_proj(per_column)[..., 0])

    def backbone_features(self, image: jax.Array) -> jax.Array:
        """The image backbone's feature grid ``[B, h, w, C]`` (for tests and benchmarks)."""
        return self.image_encoder.backbone_features(image)

    def image_grid(self, image: jax.Array) -> jax.Array:
        """The frozen image path's output ``[B, rows, cols, C]`` (backbone features on the token
        grid): what ``encode(..., image_grid=)`` takes instead of the photo (the feature cache)."""
        chex.assert_rank(image, 4)
        return self.image_encoder.grid_features(image)

    def encode_image(self, image: jax.Array | None, image_grid: jax.Array | None = None) -> jax.Array:
        """Image tokens ``[B, T, d]`` alone (eval mode): what the refiner reads from stage 1;
        from the photo or its cached :meth:`image_grid`."""
        chex.assert_rank(image if image_grid is None else image_grid, 4)
        return self.image_encoder(image, False, image_grid)[0]

    def encode(self, image: jax.Array | None, floorplan: jax.Array, train: bool = False,
               image_grid: jax.Array | None = None) -> Encoding:
        """``image [B, H, W, 3]`` (normalised) or its cached :meth:`image_grid`, ``floorplan [B, h, w, C]``
        -> :class:`Encoding`."""
        source = image if image_grid is None else image_grid
        chex.assert_rank([source, floorplan], 4)
        chex.assert_equal_shape_prefix([source, floorplan], 1)
        image_tokens, image_global = self.image_encoder(image, train, image_grid)
        map_tokens, map_coords = self.map_encoder(floorplan, image_tokens, train)
        return Encoding(map_tokens, map_coords, image_tokens, image_global)

    def context(self, encoding: Encoding, wh: jax.Array, map_res: jax.Array | float) -> Context:
        """Precompute the per-block map keys/values; ``wh [B, 2]``, ``map_res`` scalar or ``[B]``."""
        b = encoding.map_tokens.shape[0]
        chex.assert_shape(wh, (b, 2))
        res = jnp.broadcast_to(jnp.asarray(map_res, jnp.float32), (b,))
        return Context(
            self.denoiser.map_kv(encoding.map_tokens),
            encoding.map_coords,
            encoding.image_global,
            wh.astype(jnp.float32),
            res,
        )

    def denoise(
        self, state: jax.Array, t: jax.Array, context: Context, train: bool = False
    ) -> jax.Array:
        """Predicted noise ``[B, P, 4]`` for particle states ``[B, P, 4]`` at integer steps ``t [B, P]``."""
        return self.denoiser(
            state,
            t,
            context.map_kv,
            context.map_coords,
            context.image_global,
            context.wh,
            context.map_res,
            train,
        )

    def __call__(self, image, floorplan, state, t, wh, map_res, train: bool = False,
                 image_grid: jax.Array | None = None) -> jax.Array:
        """eps for ``state`` (the training forward pass; ``image`` may be None with a cached
        ``image_grid``); with ``depth_head`` the depth40 estimate is sown into the ``intermediates``
        collection as ``depth``."""
        encoding = self.encode(image, floorplan, train, image_grid)
        if self.config.depth_head:
            self.sow("intermediates", "depth", self.predict_depth(encoding.image_tokens))
        return self.denoise(state, t, self.context(encoding, wh, map_res), train)
