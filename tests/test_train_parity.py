"""One stage-1 training step against the official code (tests/fixtures/train_step.npz from
tools/make_parity_fixtures): the official ``training_step`` + ``backward`` + ``clip_grad_norm_`` +
``AdamW.step`` of the tiny official model in train mode on a fixed batch, with the steps and noise
it drew. Ours, from the converted weights and the same draws: the loss and its parts, every trained
tensor's gradient, the BatchNorm running statistics after the step, and every parameter after our
AdamW step with global-norm clipping. It guards the update step and everything that feeds it (the
feature cache included: the cached step is tested equal to this one)."""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cf2loc_jax.models import experiment
from cf2loc_jax.models.stage1 import Stage1Config, Stage1Model
from cf2loc_jax.training import train
from cf2loc_jax.weights import keys as weights
from conftest import softmax_invariant
from test_parity import FIXTURES, unpack_state, vit_config


@pytest.fixture(scope="module")
def step():
    fx = np.load(FIXTURES / "train_step.npz")
    cfg = json.loads(str(fx["config_json"]))
    official = {**cfg, "diffusion_coordinate_convention": "metric_cell_center_v1"}
    model_cfg = Stage1Config.from_official(official, vit=vit_config(json.loads(str(fx["vit_json"]))))
    before = unpack_state(fx)
    c = experiment.stage1_base()
    c.optim.lr = c.optim.min_lr = cfg["lr"]
    c.optim.weight_decay = cfg["weight_decay"]
    c.optim.grad_clip = float(fx["grad_clip"])
    model = Stage1Model(model_cfg)
    variables = weights.convert_stage1(before, model_cfg).variables

    def ours(state_dict):  # an official-layout dict of tensors -> our variables' layout
        return weights.convert_stage1({**before, **state_dict}, model_cfg).variables

    batch = {"image": fx["image"].astype(np.float32), "floorplan": fx["floorplan"].astype(np.float32) / 255.0,
             "pose": fx["pose"], "wh": fx["wh"], "resolution": np.full(2, cfg["datasets"]["map_res"], np.float32)}
    draws = (jnp.asarray(fx["diffusion_t"]), jnp.asarray(fx["diffusion_noise"]))
    loss_fn = functools.partial(train.stage1_loss, model, config=c, train=True, draws=draws)
    key = jax.random.PRNGKey(0)
    (loss, (logs, new_stats)), grads = jax.jit(jax.value_and_grad(
        lambda p, s, b: loss_fn(p, s, b, key), has_aux=True))(variables["params"], variables["batch_stats"], batch)
    tx = train.make_optimizer(c, variables["params"], steps_per_epoch=10)
    updates, _ = jax.jit(tx.update)(grads, tx.init(variables["params"]), variables["params"])
    params = optax.apply_updates(variables["params"], updates)
    trained = {k[len("grad::"):] for k in fx.files if k.startswith("grad::")}
    official_grads = ours({k: fx["grad::" + k] for k in trained} | {k: np.zeros_like(v) for k, v in before.items()
                                                                     if k not in trained and "backbone" in k})
    official_after = ours({k[len("after::"):]: fx[k] for k in fx.files if k.startswith("after::")})
    return dict(fx=fx, loss=loss, logs=logs, grads=grads, stats=new_stats, params=params, before=variables,
                official_grads=official_grads["params"], official_after=official_after)


def _pairs(ours, theirs, skip_frozen: bool = True):
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(ours)[0], jax.tree.leaves(theirs)):
        name = jax.tree_util.keystr(path)
        if not (skip_frozen and "backbone" in name):
            yield name, np.asarray(a), np.asarray(b)


def test_loss_and_its_parts(step):
    fx = step["fx"]
    np.testing.assert_allclose(float(step["loss"]), float(fx["loss"]), rtol=1e-5)
    for part in ("xy_noise_loss", "theta_noise_loss"):
        np.testing.assert_allclose(float(step["logs"][part]), float(fx[f"loss/{part}"]), rtol=1e-5)


# The first map convolution's kernel gradient is the one tensor that differs beyond rounding: by
# 0.3 % of its largest element, in 3 of its 64 output channels (4, 30, 38). PyTorch's own two CPU
# paths (oneDNN and the native one) differ from each other there by 0.07 %; every other trained tensor
# agrees with the official within 1e-4 of its largest element (most within 1e-6). Where the gradient
# flows back through the max-pool after it, equal maxima in a window send it to different elements in
# the two frameworks (an equally valid subgradient); we have not pinned it further.
LOOSE = {"['map_encoder']['floorplan']['conv1']['kernel']": 1e-2}


def test_every_trained_tensors_gradient(step):
    n = 0
    norm = 0.0
    for name, ours, theirs in _pairs(step["grads"], step["official_grads"]):
        scale = max(float(np.abs(theirs).max()), 1e-6)
        if name in LOOSE:
            assert np.linalg.norm(ours - theirs) <= LOOSE[name] * np.linalg.norm(theirs), name
        else:
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-4 * scale + 1e-7, err_msg=name)
        norm += float(np.sum(np.square(ours.astype(np.float64))))
        n += 1
    assert n >= 100  # every trained tensor, not a few
    np.testing.assert_allclose(np.sqrt(norm), float(step["fx"]["grad_norm"]), rtol=1e-5)
    assert float(step["fx"]["grad_clip"]) < float(step["fx"]["grad_norm"])  # clipping acts in this step


def test_batchnorm_running_statistics_after_the_step(step):
    n = 0
    for name, ours, theirs in _pairs(step["stats"], step["official_after"]["batch_stats"]):
        np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6, err_msg=name)
        n += 1
    assert n >= 20


def test_parameters_after_one_adamw_step_with_clipping(step):
    """Every trained parameter's AdamW step (clipped gradient, bias-corrected moments, decoupled
    decay) within 1 % of the learning rate. AdamW's first step is about ``lr * sign(g)``: where a
    gradient is within its rounding of zero (the softmax-invariant biases, conftest; elements below
    1e-3 of their tensor's largest gradient) the sign is rounding, so those are left out. The first
    step is also blind to the gradient's scale, so clipping is checked by the norm (see above)."""
    lr = json.loads(str(step["fx"]["config_json"]))["lr"]
    flat = lambda tree: {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}  # noqa: E731
    before, grads = flat(step["before"]["params"]), flat(step["official_grads"])
    n, counts = 0, np.zeros(2, np.int64)
    for name, ours, theirs in _pairs(step["params"], step["official_after"]["params"], skip_frozen=False):
        if "backbone" in name:  # frozen: untouched
            np.testing.assert_array_equal(ours, before[name], err_msg=name)
            continue
        g = grads[name]
        matters = ~softmax_invariant(name, ours.size).reshape(ours.shape)
        keep = matters & (np.abs(g) > 1e-3 * np.abs(g).max())
        if not keep.any():
            continue
        moved = theirs - before[name]
        assert np.abs(moved[keep]).min() > 0.5 * lr, name  # the step is visible
        np.testing.assert_allclose((ours - before[name])[keep], moved[keep], rtol=0, atol=0.01 * lr, err_msg=name)
        counts += (keep.sum(), matters.sum())
        n += 1
    assert n >= 100 and counts[0] >= 0.9 * counts[1], counts  # nearly every element is compared
