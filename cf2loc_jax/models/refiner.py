"""Stage 2 of CF2Loc: the dense local refiner (official ``DensePoseLocalRefiner``).

Given the stage-1 image tokens and a floorplan crop around a candidate pose (local patch
rotation: :mod:`cf2loc_jax.models.crops`, the candidate's heading pointing image-up), the refiner

1. encodes the crop with the ResNet floorplan encoder (d wide, no projection) into a grid of
   tokens, adds a position MLP of ``linspace(-1, 1)`` coordinates and a LayerNorm;
2. adds ``Linear(global image)`` and ``MLP(4 -> d -> d)`` of the candidate's state
   ``[x/W*2-1, y/H*2-1, sin, cos]`` to every token;
3. cross-attends from the map tokens to the image tokens (post-LN residual), then an FFN;
4. heads: per-token heatmap logits (softmax with temperature ``tau``); the residual translation
   ``dxy = sum_j pi_j u_j`` over the tokens' cell centres ``u_j`` in local metres (forward,
   right); a pi-weighted 2-vector whose ``atan2`` is ``dtheta`` (clamped to +-max); a score
   logit from the pi-pooled features.

The residual is applied in the candidate's frame (:func:`apply_residual`); among several
candidates of one query the refined pose with the highest score wins (:func:`pick_best`).
:func:`refiner_loss` is the official objective. Parameter names follow the official modules,
so :mod:`cf2loc_jax.weights.keys` maps released checkpoints one to one.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from cf2loc_jax.core import geometry
from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.models.encoders.image_encoder import ImageEncoder
from cf2loc_jax.models.encoders.layers import MLP, LayerNorm, Linear, MultiheadAttention, gelu
from cf2loc_jax.models.encoders.map_encoder import (
    LEGACY_CONVENTION,
    MAP_INPUT_CHANNELS,
    OFFICIAL_RESNET_WIDTHS,
    ResNetFloorplanEncoder,
    map_token_coordinates,
)
from cf2loc_jax.models.stage1 import Stage1Config

CANDIDATE_SOURCES = ("top_k", "mean_shift")


@dataclasses.dataclass(frozen=True)
class RefinerConfig:
    """Dense refiner architecture (official key in brackets)."""

    feature_dim: int = 128  # refiner_feature_dim (= the stage-1 image tokens' width)
    num_heads: int = 4  # refiner_num_heads
    dropout: float = 0.1  # refiner_dropout
    map_input_mode: str = "gray"  # refiner_map_input_mode: gray | semantic_onehot
    map_context_blocks: int = 2  # refiner_map_context_blocks
    map_resnet_widths: tuple[int, int] = OFFICIAL_RESNET_WIDTHS  # narrower only in CPU configs (ours)
    crop_size_m: float = 5.0  # refiner_crop_size_meters
    crop_out_size: int = 256  # refiner_crop_output_size
    oriented_crop: bool = True  # datasets.refiner_oriented_crop (False: the axis-aligned ablation)
    max_delta_m: float = 1.5  # refiner_max_delta_m (candidate jitter radius)
    max_delta_deg: float = 45.0  # refiner_max_delta_theta_deg (dtheta clamp)
    temperature: float = 1.0  # refiner_dense_temperature
    # The official refiner carries its own copy of the stage-1 image branch. When a converted
    # checkpoint's copy differs from stage 1's, it is kept here and run (as the official
    # evaluation does); otherwise both stages share the stage-1 image tokens.
    own_image_branch: bool = False
    image: Stage1Config = Stage1Config()  # the image branch's settings when own_image_branch

    def __post_init__(self):
        checks = [
            (self.map_input_mode in MAP_INPUT_CHANNELS, f"map_input_mode must be one of {sorted(MAP_INPUT_CHANNELS)}"),
            (self.feature_dim % self.num_heads == 0, "feature_dim must be divisible by num_heads"),
            (self.feature_dim % 2 == 0, "feature_dim must be even (heads are d/2 wide)"),
            (self.crop_size_m > 0 and math.isfinite(self.crop_size_m), "crop_size_m must be a positive number"),
            (self.crop_out_size >= 8, "crop_out_size must be >= 8 (the encoder downsamples by 8)"),
            (self.max_delta_m > 0 and 0 < self.max_delta_deg <= 180, "max_delta_m > 0, 0 < max_delta_deg <= 180"),
            (self.temperature > 0, "temperature must be > 0"),
            (0.0 <= self.dropout < 1.0, "dropout must lie in [0, 1)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"RefinerConfig: {msg}")

    @property
    def map_channels(self) -> int:
        return MAP_INPUT_CHANNELS[self.map_input_mode]

    @property
    def representation(self) -> str:
        """The data pipeline's name for the crop's representation."""
        return "gray" if self.map_input_mode == "gray" else "onehot"

    @classmethod
    def from_official(cls, cfg: Mapping[str, Any], **overrides) -> "RefinerConfig":
        """From an official refiner YAML / checkpoint config (official defaults for absent keys)."""
        if cfg.get("refiner_arch", "dense_heatmap") != "dense_heatmap":
            raise ValueError(f"only the dense_heatmap refiner is supported, got {cfg['refiner_arch']!r}")
        datasets = cfg.get("datasets", {}) or {}
        fields = dict(
            feature_dim=int(cfg.get("refiner_feature_dim", 128)),
            num_heads=int(cfg.get("refiner_num_heads", cfg.get("diffusion_num_heads", 4))),
            dropout=float(cfg.get("refiner_dropout", 0.1)),
            map_input_mode=str(cfg.get("refiner_map_input_mode", cfg.get("diffusion_map_input_mode", "gray"))),
            map_context_blocks=int(cfg.get("refiner_map_context_blocks", 2)),
            crop_size_m=float(cfg.get("refiner_crop_size_meters", 5.0)),
            crop_out_size=int(cfg.get("refiner_crop_output_size", 256)),
            oriented_crop=bool(datasets.get("refiner_oriented_crop", True)),
            max_delta_m=float(cfg.get("refiner_max_delta_m", 1.5)),
            max_delta_deg=float(cfg.get("refiner_max_delta_theta_deg", 45.0)),
            temperature=float(cfg.get("refiner_dense_temperature", 1.0)),
        )
        fields.update(overrides)
        return cls(**fields)


class RefinerOutput(NamedTuple):
    """Per candidate: residual ``dxy_m [M, 2]`` (forward, right metres), ``dtheta [M]`` (rad),
    ``score_logit [M]``, ``heatmap_logits [M, N]`` over the crop's token cells."""

    dxy_m: jax.Array
    dtheta: jax.Array
    score_logit: jax.Array
    heatmap_logits: jax.Array


class Head(nn.Module):
    """``Sequential(LayerNorm, Linear(d/2), GELU, Linear(out))`` (names ``norm``, ``fc1``, ``fc2``)."""

    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = LayerNorm(name="norm")(x)
        h = gelu(Linear(x.shape[-1] // 2, name="fc1")(h))
        return Linear(self.out, name="fc2")(h)


def token_local_m(tokens_per_side: int, crop_size_m: float) -> np.ndarray:
    """``[n*n, 2]`` (forward, right) metres of the token cell centres (official dense coordinates)."""
    return floorplan.crop_grid_local_m(tokens_per_side, crop_size_m).astype(np.float32)


class DenseRefiner(nn.Module):
    """Crop + candidate + image tokens -> :class:`RefinerOutput` (see the module docstring)."""

    config: RefinerConfig = RefinerConfig()

    def setup(self):
        c = self.config
        d = c.feature_dim
        if c.own_image_branch:
            i = c.image
            self.image_encoder = ImageEncoder(
                feature_dim=i.feature_dim, backbone_type=i.image_backbone, vit=i.vit, cnn_channels=i.cnn_channels,
                freeze_backbone=True, token_grid=i.image_token_grid, num_heads=i.num_heads,
                num_layers=i.image_layers, dropout=i.dropout,
            )
        self.local_map_encoder = ResNetFloorplanEncoder(d, c.map_input_mode, c.map_context_blocks, c.map_resnet_widths)
        self.map_pos_mlp = MLP(d, d)
        self.map_norm = LayerNorm()
        self.pose_mlp = MLP(d, d)
        self.image_global_projection = Linear(d)
        self.dense_image_attn = MultiheadAttention(d, c.num_heads, c.dropout)
        self.dense_image_attn_norm = LayerNorm()
        self.dense_ffn = MLP(2 * d, d, c.dropout)
        self.dense_ffn_norm = LayerNorm()
        self.heatmap_head = Head(1)
        self.theta_head = Head(2)
        self.dense_score_head = Head(1)
        self.drop = nn.Dropout(c.dropout)

    def encode_image(self, image: jax.Array) -> jax.Array:
        """Image tokens ``[B, T, d]`` from the refiner's own image branch (eval mode, frozen)."""
        tokens, _ = self.image_encoder(image, False)
        return jax.lax.stop_gradient(tokens)

    def __call__(self, local_map: jax.Array, candidate: jax.Array, wh: jax.Array, image_tokens: jax.Array,
                 train: bool = False) -> RefinerOutput:
        """``local_map [M, S, S, C]`` (gray in [0, 1] or one-hot), ``candidate [M, 3]`` px,
        ``wh [M, 2]``, ``image_tokens [M, T, d]``."""
        c = self.config
        m = local_map.shape[0]
        chex.assert_rank([local_map, candidate, wh, image_tokens], [4, 2, 2, 3])
        chex.assert_shape([candidate], (m, 3))
        chex.assert_shape([wh], (m, 2))
        chex.assert_axis_dimension(image_tokens, 0, m)
        chex.assert_axis_dimension(image_tokens, 2, c.feature_dim)
        features = self.local_map_encoder(local_map, train)
        rows, cols = features.shape[1:3]
        if rows != cols:
            raise ValueError(f"the dense refiner needs a square crop token grid, got {rows}x{cols}")
        tokens = features.reshape(m, rows * cols, -1)
        tokens = tokens + self.map_pos_mlp(jnp.asarray(map_token_coordinates(rows, cols, LEGACY_CONVENTION)))
        tokens = self.map_norm(tokens)
        image_global = jnp.mean(image_tokens, axis=1)
        state = geometry.pose_to_state(candidate.astype(jnp.float32), wh.astype(jnp.float32))
        tokens = tokens + self.image_global_projection(image_global)[:, None]
        tokens = tokens + self.pose_mlp(state)[:, None]
        attended = self.dense_image_attn(tokens, image_tokens, train)
        fused = self.dense_image_attn_norm(tokens + self.drop(attended, deterministic=not train))
        ffn = self.dense_ffn(fused, train)
        fused = self.dense_ffn_norm(fused + self.drop(ffn, deterministic=not train))

        logits = self.heatmap_head(fused)[..., 0]  # [M, N]
        prob = jax.nn.softmax(logits / c.temperature, axis=-1)
        local = jnp.asarray(token_local_m(rows, c.crop_size_m))
        dxy = prob @ local
        theta_vec = jnp.einsum("mn,mnd->md", prob, self.theta_head(fused))
        max_th = math.radians(c.max_delta_deg)
        dtheta = jnp.clip(jnp.arctan2(theta_vec[:, 0], theta_vec[:, 1]), -max_th, max_th)
        pooled = jnp.einsum("mn,mnd->md", prob, fused)
        score = self.dense_score_head(pooled)[:, 0]
        return RefinerOutput(dxy, dtheta, score, logits)


CROP_MAX_MAP_RATIO = 2.0  # a crop over twice the map's larger side is mostly border: refused


def check_crop_fits(crop_size_m: float, width_m: float, height_m: float, where: str | None = None) -> None:
    """One-line :class:`InputError` when the refiner's crop does not fit the map (wrong
    resolution, or a crop size meant for another dataset)."""
    from cf2loc_jax.core.errors import InputError

    if not crop_size_m <= CROP_MAX_MAP_RATIO * max(width_m, height_m):
        raise InputError(f"the refiner's {crop_size_m:g} m crop does not fit a {width_m:.2f} x {height_m:.2f} m map "
                         f"(at most {CROP_MAX_MAP_RATIO:g}x its larger side): wrong resolution, or "
                         "set model.crop_size_m", where)


# --------------------------------------------------------------------------- poses


def apply_residual(candidate: jax.Array, dxy_m: jax.Array, dtheta: jax.Array, resolution: jax.Array,
                   wh: jax.Array) -> jax.Array:
    """Refined pose ``[..., 3]`` px: the candidate moved by ``dxy_m`` (its own frame, metres),
    turned by ``dtheta``, clipped to the map (official ``apply_local_delta_to_pose``)."""
    res = jnp.asarray(resolution, jnp.float32)[..., None, None]
    xy = geometry.transform_points(candidate, dxy_m[..., None, :] / res)[..., 0, :]
    xy = jnp.clip(xy, 0.0, jnp.maximum(wh - 1.0, 0.0))
    return jnp.concatenate([xy, geometry.wrap_angle(candidate[..., 2:3] + dtheta[..., None])], axis=-1)


def pick_best(refined: jax.Array, score: jax.Array, valid: jax.Array | None = None) -> jax.Array:
    """The refined pose ``[B, 3]`` with the highest score among ``[B, K]`` candidates."""
    if valid is not None:
        score = jnp.where(valid, score, -jnp.inf)
    best = jnp.argmax(score, axis=-1)
    return jnp.take_along_axis(refined, best[:, None, None], axis=1)[:, 0]


# --------------------------------------------------------------------------- loss


def heatmap_target(local_m: jax.Array, target_dxy_m: jax.Array, sigma_m: float) -> jax.Array:
    """Normalised Gaussian ``[M, N]`` around the true residual over the token cells."""
    d2 = jnp.sum(jnp.square(local_m[None] - target_dxy_m[:, None]), axis=-1)
    t = jnp.exp(-0.5 * d2 / max(sigma_m, 1e-6) ** 2)
    return t / jnp.maximum(jnp.sum(t, axis=-1, keepdims=True), 1e-8)


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    """``torch.nn.functional.smooth_l1_loss`` elementwise (``beta = 1``)."""
    a = jnp.abs(x)
    return jnp.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


def refiner_loss_terms(out: RefinerOutput, batch: Mapping[str, jax.Array], crop_size_m: float,
                       heatmap_sigma_m: float) -> dict[str, jax.Array]:
    """The official loss terms (means over the batch). A ``residual_weight`` per sample (hard
    negatives: 0) restricts the residual terms (xy, theta, heatmap) to the weighted samples;
    without it (or all ones) they are the official means."""
    n = out.heatmap_logits.shape[-1]
    side = int(round(math.sqrt(n)))
    local = jnp.asarray(token_local_m(side, crop_size_m))
    target = heatmap_target(local, batch["target_dxy_m"], heatmap_sigma_m)
    score_t = batch["score_target"]
    w = batch.get("residual_weight")
    w = jnp.ones_like(score_t) if w is None else w
    mean = lambda x: jnp.sum(w * x) / jnp.maximum(jnp.sum(w), 1.0)  # noqa: E731
    return {
        "xy_loss": mean(jnp.mean(smooth_l1(out.dxy_m - batch["target_dxy_m"]), axis=-1)),
        "theta_loss": mean(1.0 - jnp.cos(out.dtheta - batch["target_dtheta"])),
        "score_loss": jnp.mean(optax.sigmoid_binary_cross_entropy(out.score_logit, score_t)),
        "heatmap_loss": mean(-jnp.sum(target * jax.nn.log_softmax(out.heatmap_logits, axis=-1), axis=-1)),
    }

