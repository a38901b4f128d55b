"""Building blocks with PyTorch semantics, so that official weights give official numbers.

Each layer here matches its ``torch.nn`` namesake in arithmetic (exact-erf GELU, two-pass
LayerNorm/GroupNorm variance, BatchNorm running statistics with PyTorch's momentum and unbiased
running variance, ``nn.MultiheadAttention``'s packed q, k, v projection, the pre-norm
``nn.TransformerEncoderLayer``) and in default initialisation (``kaiming_uniform(a=sqrt(5))``
for linear and conv layers), so that training from scratch starts where the official code does.
Tensors are channels-last (NHWC); attention runs in a (batch, heads, tokens, dim) layout with
plain matmuls.
"""

from __future__ import annotations

import math
from typing import Callable

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

Initializer = Callable[..., jax.Array]


SQRT_HALF = 0.7071067811865476


def gelu(x: jax.Array) -> jax.Array:
    """``torch.nn.GELU()``: the exact form ``x * 0.5 * (1 + erf(x / sqrt(2)))``, as PyTorch writes it.

    ``jax.nn.gelu(approximate=False)`` computes the same function through ``erfc`` with two
    polynomial branches and a select; on the CPU that is twice the cost of ``lax.erf`` (measured
    in ``bench.stage1``: the denoiser's relative-bias MLP evaluates 42M GELUs per query).
    """
    return x * 0.5 * (1.0 + jax.lax.erf(x * jnp.asarray(SQRT_HALF, x.dtype)))


def uniform_init(bound: float) -> Initializer:
    """``U(-bound, bound)``."""

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def kaiming_normal_fan_out(key, shape, dtype=jnp.float32):
    """``kaiming_normal_(mode='fan_out', nonlinearity='relu')`` for an HWIO kernel (torchvision ResNet)."""
    kh, kw, _, c_out = shape
    return jax.random.normal(key, shape, dtype) * math.sqrt(2.0 / (c_out * kh * kw))


def matmul(a: jax.Array, b: jax.Array, dtype: str = "float32") -> jax.Array:
    """``a @ b`` with both inputs rounded to ``dtype`` and the products accumulated in float32
    (``"float32"``: the plain fp32 matmul). The reduced-precision path of ``precision=bf16``."""
    if dtype == "float32":
        return jnp.matmul(a, b)
    return jnp.matmul(a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)


class Linear(nn.Module):
    """``nn.Linear``: kernel ``[in, out]`` (the transpose of PyTorch's weight), PyTorch init."""

    features: int
    use_bias: bool = True
    kernel_init: Initializer | None = None
    bias_init: Initializer | None = None
    matmul_dtype: str = "float32"  # reduced-precision inputs (fp32 accumulation): :func:`matmul`

    @nn.compact
    def weights(self, fan_in: int) -> tuple[jax.Array, jax.Array | None]:
        """``(kernel [fan_in, features], bias [features] or None)``, created on first use.

        For callers that apply the layer in another arrangement than a matmul over the last
        axis (the denoiser's relative bias does), with the same parameters and init."""
        bound = 1.0 / math.sqrt(fan_in)
        kernel = self.param(
            "kernel", self.kernel_init or uniform_init(bound), (fan_in, self.features)
        )
        if not self.use_bias:
            return kernel, None
        return kernel, self.param("bias", self.bias_init or uniform_init(bound), (self.features,))

    def __call__(self, x: jax.Array) -> jax.Array:
        kernel, bias = self.weights(x.shape[-1])
        y = matmul(x, kernel, self.matmul_dtype)
        return y if bias is None else y + bias


class Conv2d(nn.Module):
    """``nn.Conv2d`` on NHWC input with symmetric zero padding; kernel HWIO, PyTorch init."""

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    use_bias: bool = True
    kernel_init: Initializer | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        chex.assert_rank(x, 4)
        c_in = x.shape[-1]
        k = self.kernel_size
        bound = 1.0 / math.sqrt(c_in * k * k)
        kernel = self.param(
            "kernel", self.kernel_init or uniform_init(bound), (k, k, c_in, self.features)
        )
        p = self.padding
        y = jax.lax.conv_general_dilated(
            x,
            kernel,
            window_strides=(self.stride, self.stride),
            padding=((p, p), (p, p)),
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        if self.use_bias:
            y = y + self.param("bias", uniform_init(bound), (self.features,))
        return y


def _normalize(x: jax.Array, axes: tuple[int, ...], eps: float) -> jax.Array:
    mean = jnp.mean(x, axis=axes, keepdims=True)
    centred = x - mean
    var = jnp.mean(centred * centred, axis=axes, keepdims=True)
    return centred * jax.lax.rsqrt(var + eps)


class LayerNorm(nn.Module):
    """``nn.LayerNorm`` over the last axis (two-pass variance, like PyTorch)."""

    eps: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (d,))
        bias = self.param("bias", nn.initializers.zeros, (d,))
        return _normalize(x, (-1,), self.eps) * scale + bias


class GroupNorm(nn.Module):
    """``nn.GroupNorm(num_groups, C)`` on NHWC input."""

    num_groups: int
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        chex.assert_rank(x, 4)
        b, h, w, c = x.shape
        if c % self.num_groups:
            raise ValueError(f"GroupNorm: {c} channels not divisible by {self.num_groups} groups")
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        g = x.reshape(b, h, w, self.num_groups, c // self.num_groups)
        g = _normalize(g, (1, 2, 4), self.eps).reshape(b, h, w, c)
        return g * scale + bias


class BatchNorm2d(nn.Module):
    """``nn.BatchNorm2d`` on NHWC input, with PyTorch's semantics.

    ``train=False`` normalises with the running statistics (collection ``batch_stats``);
    ``train=True`` normalises with the biased batch statistics and, unless initialising, updates
    ``running = (1 - momentum) * running + momentum * batch`` using the *unbiased* batch variance,
    exactly as PyTorch does (call ``apply`` with ``mutable=['batch_stats']``).
    """

    momentum: float = 0.1
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        chex.assert_rank(x, 4)
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        running_mean = self.variable("batch_stats", "mean", jnp.zeros, (c,), jnp.float32)
        running_var = self.variable("batch_stats", "var", jnp.ones, (c,), jnp.float32)
        if train:
            n = x.shape[0] * x.shape[1] * x.shape[2]
            mean = jnp.mean(x, axis=(0, 1, 2))
            centred = x - mean
            var = jnp.mean(centred * centred, axis=(0, 1, 2))
            if not self.is_initializing():
                m = self.momentum
                unbiased = var * (n / max(n - 1, 1))
                running_mean.value = (1.0 - m) * running_mean.value + m * mean
                running_var.value = (1.0 - m) * running_var.value + m * unbiased
            return centred * jax.lax.rsqrt(var + self.eps) * scale + bias
        inv = jax.lax.rsqrt(running_var.value + self.eps) * scale
        return (x - running_mean.value) * inv + bias


class MLP(nn.Module):
    """``Sequential(Linear(hidden), GELU, [Dropout], Linear(out))``: names ``fc1``, ``fc2``."""

    hidden: int
    out: int
    dropout: float = 0.0

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        h = gelu(Linear(self.hidden, name="fc1")(x))
        if self.dropout > 0.0:
            h = nn.Dropout(self.dropout)(h, deterministic=not train)
        return Linear(self.out, name="fc2")(h)


def split_heads(x: jax.Array, num_heads: int) -> jax.Array:
    """``[B, T, H*D] -> [B, H, T, D]``."""
    b, t, c = x.shape
    return x.reshape(b, t, num_heads, c // num_heads).transpose(0, 2, 1, 3)


def merge_heads(x: jax.Array) -> jax.Array:
    """``[B, H, T, D] -> [B, T, H*D]``."""
    b, h, t, d = x.shape
    return x.transpose(0, 2, 1, 3).reshape(b, t, h * d)


def attention_weights(q: jax.Array, k: jax.Array, bias: jax.Array | None = None) -> jax.Array:
    """``softmax(q k^T / sqrt(D) + bias)`` for ``q [B, H, Tq, D]``, ``k [B, H, Tk, D]``."""
    logits = jnp.matmul(q, jnp.swapaxes(k, -1, -2)) * (q.shape[-1] ** -0.5)
    if bias is not None:
        logits = logits + bias
    return jax.nn.softmax(logits, axis=-1)


class MultiheadAttention(nn.Module):
    """``nn.MultiheadAttention(batch_first=True)`` with ``need_weights=False``.

    Parameters: ``in_proj_kernel [E, 3E]`` (PyTorch's ``in_proj_weight`` transposed: columns
    q, k, v), ``in_proj_bias [3E]`` and ``out_proj``. Dropout acts on the attention weights.
    """

    dim: int
    num_heads: int
    dropout: float = 0.0

    @nn.compact
    def __call__(self, query: jax.Array, key_value: jax.Array, train: bool = False) -> jax.Array:
        chex.assert_rank([query, key_value], 3)
        chex.assert_axis_dimension(query, -1, self.dim)
        chex.assert_axis_dimension(key_value, -1, self.dim)
        d = self.dim
        if d % self.num_heads:
            raise ValueError(f"MultiheadAttention: dim {d} not divisible by {self.num_heads} heads")
        w = self.param("in_proj_kernel", nn.initializers.xavier_uniform(), (d, 3 * d))
        b = self.param("in_proj_bias", nn.initializers.zeros, (3 * d,))
        q = jnp.matmul(query, w[:, :d]) + b[:d]
        kv = jnp.matmul(key_value, w[:, d:]) + b[d:]
        k, v = kv[..., :d], kv[..., d:]
        q, k, v = (split_heads(t, self.num_heads) for t in (q, k, v))
        probs = attention_weights(q, k)
        self.sow("intermediates", "attention", probs)  # kept only when asked for (cf2loc_jax.diagnose)
        if self.dropout > 0.0:
            probs = nn.Dropout(self.dropout)(probs, deterministic=not train)
        out = merge_heads(jnp.matmul(probs, v))
        return Linear(d, bias_init=nn.initializers.zeros, name="out_proj")(out)


class TransformerEncoderLayer(nn.Module):
    """``nn.TransformerEncoderLayer(norm_first=True, activation='gelu', batch_first=True)``."""

    dim: int
    num_heads: int
    ff_dim: int
    dropout: float = 0.1
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        def drop(t):
            return nn.Dropout(self.dropout)(t, deterministic=not train) if self.dropout else t

        h = LayerNorm(self.eps, name="norm1")(x)
        h = MultiheadAttention(self.dim, self.num_heads, self.dropout, name="self_attn")(
            h, h, train
        )
        x = x + drop(h)
        h = LayerNorm(self.eps, name="norm2")(x)
        h = drop(gelu(Linear(self.ff_dim, name="linear1")(h)))
        h = Linear(self.dim, name="linear2")(h)
        return x + drop(h)
