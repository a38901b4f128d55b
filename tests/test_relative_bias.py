"""The denoiser's channels-first relative bias is the official ``MLP(4 -> 32 -> heads)``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.models.denoiser import RELATIVE_BIAS_HIDDEN, RelativeBias, RelativePose
from cf2loc_jax.models.encoders.layers import MLP
from cf2loc_jax.models.encoders.map_encoder import METRIC_CONVENTION, map_token_coordinates


def test_relative_bias_equals_the_mlp_on_channels_last_features():
    r = np.random.default_rng(0)
    b, p, heads = 2, 5, 4
    state = r.standard_normal((b, p, 4)).astype(np.float32)
    coords = jnp.asarray(map_token_coordinates(4, 6, METRIC_CONVENTION))
    wh = np.array([[500.0, 400.0], [300.0, 420.0]], np.float32)
    rel = RelativePose(METRIC_CONVENTION, max_m=3.0, scale_m=2.0)
    last = rel.features(state, coords, wh, 0.02)  # [B, P, N, 4]
    first = rel.features(state, coords, wh, 0.02, axis=1)  # [B, 4, P, N]
    np.testing.assert_array_equal(jnp.moveaxis(first, 1, -1), last)

    mlp = MLP(RELATIVE_BIAS_HIDDEN, heads)
    params = jax.tree_util.tree_map(
        lambda x: x * 3.0 + 0.1, mlp.init(jax.random.key(0), last)["params"]
    )  # spread the biases too: a bias dropped or misplaced would show
    ours = RelativeBias(RELATIVE_BIAS_HIDDEN, heads).apply({"params": params}, first)
    reference = mlp.apply({"params": params}, last).transpose(0, 3, 1, 2)
    assert ours.shape == (b, heads, p, coords.shape[0])
    np.testing.assert_allclose(ours, reference, rtol=1e-5, atol=1e-5)
    assert float(jnp.std(reference)) > 0.1
