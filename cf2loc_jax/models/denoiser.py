"""Stage-1 pose denoiser: predicts the diffusion noise of particle states given the map tokens.

Same network as the official ``PoseQueryDenoiser``: Fourier features of the 4-d state
``[x_n, y_n, sin, cos]`` (identity + sin/cos at ``pi * 2**b``) -> MLP, + sinusoidal time
embedding MLP, + a linear map of the global image descriptor; then blocks of pose -> map
cross-attention whose logits get a learned bias ``MLP(4 -> 32 -> heads)`` of the map-token
centre in each particle's frame ``[local_x, local_y, dist, dist**2]``, each with post-LN
residuals and an FFN; head ``LN -> Linear -> GELU -> Linear(4)``. Particles never attend to each
other, so the particle axis is just a token axis. ``relative_bias=False`` (ours, the ablation of
``bin/ablate``) drops the bias MLP and its parameters: plain content attention.

Relative-pose features by coordinate convention (:class:`RelativePose`):
``legacy_normalized_v0`` uses the normalised map coordinates directly; ``metric_cell_center_v1``
converts the offsets to metres (``* wh / 2 * map_res``), clips them to ``metric_relative_max_m``
and divides by ``metric_relative_scale_m``.

The map keys/values of each block depend only on the map tokens: :meth:`PoseDenoiser.map_kv`
computes them once per query, and the sampler reuses them across steps.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.models.encoders.layers import (
    MLP,
    LayerNorm,
    Linear,
    attention_weights,
    gelu,
    merge_heads,
    split_heads,
)
from cf2loc_jax.models.encoders.map_encoder import CONVENTIONS, LEGACY_CONVENTION, METRIC_CONVENTION

RELATIVE_BIAS_HIDDEN = 32  # official relative_bias: Linear(4, 32) -> GELU -> Linear(32, heads)
MapKV = tuple[tuple[jax.Array, jax.Array], ...]  # per block: keys, values [B, heads, N, head_dim]


def fourier_features(state: jax.Array, bands: int) -> jax.Array:
    """``[..., 4] -> [..., 4 * (1 + 2 * bands)]``: ``[s, sin(pi 2^0 s), cos(pi 2^0 s), ...]``."""
    feats = [state]
    for band in range(bands):
        arg = np.float32(math.pi * 2**band) * state
        feats += [jnp.sin(arg), jnp.cos(arg)]
    return jnp.concatenate(feats, axis=-1)


def time_frequencies(dim: int) -> np.ndarray:
    """Sinusoidal-embedding frequencies ``exp(-ln(1e4) * i / (dim/2 - 1))`` (float32, like torch)."""
    half = dim // 2
    expo = np.float32(-math.log(10000.0)) * np.arange(half, dtype=np.float32)
    return np.exp(expo / np.float32(max(half - 1, 1))).astype(np.float32)


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """``t [...]`` (integer steps) -> ``[..., dim]``: ``[sin(t f), cos(t f)]`` (zero-padded if odd)."""
    angles = t.astype(jnp.float32)[..., None] * jnp.asarray(time_frequencies(dim))
    emb = jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)
    if emb.shape[-1] < dim:
        emb = jnp.pad(emb, [(0, 0)] * (emb.ndim - 1) + [(0, dim - emb.shape[-1])])
    return emb


def _normalize(v: jax.Array, eps: float = 1e-6) -> jax.Array:
    """``F.normalize(v, dim=-1, eps)``."""
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), eps)


@dataclasses.dataclass(frozen=True)
class RelativePose:
    """How a particle sees each map token: ``[local_x, local_y, dist, dist**2]`` in its frame.

    ``legacy_normalized_v0`` uses normalised map coordinates as they are; ``metric_cell_center_v1``
    converts the offsets to metres, clips them to ``max_m`` and divides by ``scale_m``.
    """

    convention: str = LEGACY_CONVENTION
    max_m: float = 20.0  # diffusion_metric_relative_max_m
    scale_m: float = 5.0  # diffusion_metric_relative_scale_m

    def __post_init__(self):
        if self.convention not in CONVENTIONS:
            raise ValueError(f"coordinate convention must be one of {CONVENTIONS}, got {self.convention!r}")

    def features(
        self,
        state: jax.Array,
        coords: jax.Array,
        wh: jax.Array,
        map_res: jax.Array | float,
        axis: int = -1,
    ) -> jax.Array:
        """``state [B, P, 4]``, token ``coords [N, 2]``, ``wh [B, 2]`` px, ``map_res`` m/px
        (scalar or ``[B]``) -> ``[B, P, N, 4]`` (the 4 features stacked on ``axis``)."""
        b = state.shape[0]
        angle = _normalize(state[..., 2:4])
        sin_t, cos_t = angle[..., 0:1], angle[..., 1:2]  # [B, P, 1]
        delta = coords[None, None] - state[..., None, :2]  # [B, P, N, 2]
        metric = self.convention == METRIC_CONVENTION
        if metric:
            res = jnp.broadcast_to(jnp.asarray(map_res, state.dtype), (b,)).reshape(b, 1, 1, 1)
            delta = delta * wh.astype(state.dtype).reshape(b, 1, 1, 2) * 0.5 * res
        dx, dy = delta[..., 0], delta[..., 1]
        local_x = cos_t * dx + sin_t * dy
        local_y = -sin_t * dx + cos_t * dy
        dist = jnp.sqrt(dx * dx + dy * dy + 1e-8)
        if metric:
            local_x = jnp.clip(local_x, -self.max_m, self.max_m) / self.scale_m
            local_y = jnp.clip(local_y, -self.max_m, self.max_m) / self.scale_m
            dist = jnp.clip(dist, 0.0, self.max_m) / self.scale_m
        return jnp.stack([local_x, local_y, dist, dist * dist], axis=axis)


class RelativeBias(nn.Module):
    """``MLP(4 -> hidden -> heads)`` (names ``fc1``, ``fc2``) of the relative-pose features,
    computed channels-first: ``[B, 4, P, N] -> [B, heads, P, N]``, the attention-logit layout.

    Same function and parameters as ``MLP(hidden, heads)`` on ``[B, P, N, 4]`` (the official
    ``relative_bias``), arranged for the CPU, where this MLP is most of a sampler step (64
    particles x 1024 map tokens x 32 hidden units per block and step; ``bench.stage1``): the
    first layer is four broadcast multiply-adds that XLA fuses with the GELU into one loop (as
    a matmul with a contraction of 4 it runs as a separate call), and the second contracts the
    hidden axis straight into ``[B, heads, P*N]``, so the result needs no transpose. With the
    ``lax.erf`` GELU one call went from 6.5-10 ms to 2.1-3 ms on one core (the GELU form is
    most of that; this arrangement 7-30%, depending on the machine's load). Measured and not
    kept: processing ``P*N`` in cache-sized chunks, both blocks' MLPs in one call, an erf
    polynomial evaluated by Estrin's scheme, all within the noise.
    """

    hidden: int
    heads: int

    def setup(self):
        self.fc1 = Linear(self.hidden)
        self.fc2 = Linear(self.heads)

    def __call__(self, features: jax.Array) -> jax.Array:
        chex.assert_rank(features, 4)
        b, f, p, n = features.shape
        w1, b1 = self.fc1.weights(f)
        w2, b2 = self.fc2.weights(self.hidden)
        x = features.reshape(b, f, 1, p * n)
        h = b1[:, None]
        for i in range(f):
            h = h + x[:, i] * w1[i][:, None]  # [B, hidden, P*N]
        w2 = jnp.broadcast_to(w2, (b,) + w2.shape)
        out = jnp.einsum("bjh,bjm->bhm", w2, gelu(h)) + b2[:, None]
        return out.reshape(b, self.heads, p, n)


class PoseMapCrossAttention(nn.Module):
    """Particles attend to map tokens; logits biased by the particle-relative token position
    (unless ``relative_bias`` is off: then the module has no ``relative_bias`` parameters)."""

    dim: int
    num_heads: int
    dropout: float
    relative: RelativePose
    relative_bias_on: bool = True

    def setup(self):
        if self.dim % self.num_heads:
            raise ValueError(f"feature dim {self.dim} not divisible by {self.num_heads} heads")
        self.query = Linear(self.dim)
        self.key = Linear(self.dim)
        self.value = Linear(self.dim)
        self.output = Linear(self.dim)
        if self.relative_bias_on:
            self.relative_bias = RelativeBias(RELATIVE_BIAS_HIDDEN, self.num_heads)
        self.attn_dropout = nn.Dropout(self.dropout)

    def project_map(self, map_tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Map tokens ``[B, N, d]`` -> keys, values ``[B, heads, N, d/heads]``."""
        return (
            split_heads(self.key(map_tokens), self.num_heads),
            split_heads(self.value(map_tokens), self.num_heads),
        )

    def __call__(self, pose_tokens, state, kv, coords, wh, map_res, train: bool = False):
        key, value = kv
        q = split_heads(self.query(pose_tokens), self.num_heads)  # [B, H, P, D]
        chex.assert_equal_shape_prefix([q, key], 2)
        bias = None
        if self.relative_bias_on:
            rel = self.relative.features(state, coords, wh, map_res, axis=1)  # [B, 4, P, N]
            bias = self.relative_bias(rel)  # [B, H, P, N]
        probs = attention_weights(q, key, bias)
        self.sow("intermediates", "attention", probs)  # kept only when asked for (cf2loc_jax.diagnose)
        probs = self.attn_dropout(probs, deterministic=not train)
        return self.output(merge_heads(jnp.matmul(probs, value)))


class DenoiserBlock(nn.Module):
    """Cross-attention with a post-LN residual, then an FFN with a post-LN residual."""

    dim: int
    num_heads: int
    dropout: float
    relative: RelativePose
    relative_bias: bool = True

    def setup(self):
        self.cross_attn = PoseMapCrossAttention(self.dim, self.num_heads, self.dropout, self.relative,
                                                self.relative_bias)
        self.cross_norm = LayerNorm()
        self.ffn = MLP(4 * self.dim, self.dim, self.dropout)
        self.ffn_norm = LayerNorm()
        self.drop = nn.Dropout(self.dropout)

    def project_map(self, map_tokens):
        return self.cross_attn.project_map(map_tokens)

    def __call__(self, x, state, kv, coords, wh, map_res, train: bool = False):
        attended = self.cross_attn(x, state, kv, coords, wh, map_res, train)
        x = self.cross_norm(x + self.drop(attended, deterministic=not train))
        h = self.ffn(x, train)
        return self.ffn_norm(x + self.drop(h, deterministic=not train))


class PoseDenoiser(nn.Module):
    """``(state [B, P, 4], t [B, P], map K/V, ...)`` -> predicted noise ``[B, P, 4]``."""

    feature_dim: int = 128
    num_heads: int = 4
    num_layers: int = 2
    dropout: float = 0.1
    fourier_bands: int = 4
    relative: RelativePose = RelativePose()
    relative_bias: bool = True  # False: no relative-pose attention bias (ablation, ours)

    def setup(self):
        d = self.feature_dim
        self.pose_mlp = MLP(d, d)
        self.time_embedding = MLP(2 * d, d)
        self.image_global_projection = Linear(d)
        self.blocks = [
            DenoiserBlock(d, self.num_heads, self.dropout, self.relative, self.relative_bias)
            for _ in range(self.num_layers)
        ]
        self.output_norm = LayerNorm()
        self.output_mlp = MLP(d, 4)

    def map_kv(self, map_tokens: jax.Array) -> MapKV:
        """Per-block map keys and values; depend on the map tokens only (compute once per query)."""
        chex.assert_rank(map_tokens, 3)
        return tuple(block.project_map(map_tokens) for block in self.blocks)

    def __call__(
        self,
        state: jax.Array,
        t: jax.Array,
        map_kv: MapKV,
        map_coords: jax.Array,
        image_global: jax.Array,
        wh: jax.Array,
        map_res: jax.Array | float,
        train: bool = False,
    ) -> jax.Array:
        b, p = state.shape[:2]
        chex.assert_shape(state, (b, p, 4))
        chex.assert_shape(t, (b, p))
        chex.assert_shape(image_global, (b, self.feature_dim))
        chex.assert_shape(wh, (b, 2))
        if len(map_kv) != self.num_layers:
            raise ValueError(f"map K/V has {len(map_kv)} entries for {self.num_layers} blocks")
        x = self.pose_mlp(fourier_features(state, self.fourier_bands))
        x = x + self.time_embedding(sinusoidal_embedding(t, self.feature_dim))
        x = x + self.image_global_projection(image_global)[:, None]
        for block, kv in zip(self.blocks, map_kv):
            x = block(x, state, kv, map_coords, wh, map_res, train)
        eps = self.output_mlp(self.output_norm(x))
        chex.assert_shape(eps, (b, p, 4))
        return eps
