"""``config.precision``: fp32 by default (parity), bf16 rounds the ViT's matmul inputs only."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.models import experiment
from cf2loc_jax.models.encoders.layers import matmul
from cf2loc_jax.models.encoders.vit import DinoViT, ViTConfig
from cf2loc_jax.core.errors import InputError

TINY = ViTConfig(embed_dim=32, depth=2, num_heads=2, pos_grid=4)


def test_default_is_fp32_and_not_architecture():
    config = experiment.stage1_base()
    assert config.precision == "fp32"
    assert "matmul_dtype" not in config.model.vit  # a runtime switch, never saved as architecture
    assert experiment.model_config(config).vit.matmul_dtype == "float32"
    config.precision = "bf16"
    assert experiment.model_config(config).vit.matmul_dtype == "bfloat16"


def test_unknown_precision_is_refused():
    config = experiment.stage1_base()
    config.precision = "fp8"
    with pytest.raises(InputError, match="config.precision"):
        experiment.model_config(config)


def test_bf16_matmul_accumulates_in_fp32():
    a = jnp.asarray(np.random.default_rng(0).standard_normal((8, 512)), jnp.float32)
    b = jnp.ones((512, 4), jnp.float32)
    exact = matmul(a.astype(jnp.bfloat16).astype(jnp.float32), b)
    out = matmul(a, b, "bfloat16")
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(out, exact, rtol=1e-5, atol=1e-4)  # only the inputs are rounded


def test_bf16_vit_is_close_to_fp32_but_not_equal():
    image = jnp.asarray(np.random.default_rng(1).standard_normal((1, 28, 42, 3)), jnp.float32)
    fp32 = DinoViT(TINY)
    variables = fp32.init(jax.random.PRNGKey(0), image)
    ref = fp32.apply(variables, image)
    low = DinoViT(ViTConfig(**{**TINY.__dict__, "matmul_dtype": "bfloat16"})).apply(variables, image)
    assert low.dtype == jnp.float32
    err = float(jnp.max(jnp.abs(low - ref)))
    assert 0 < err < 0.1 * float(jnp.max(jnp.abs(ref)))
