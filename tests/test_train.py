"""Stage-1 training, resuming, multi-device steps, and the evaluate/localize commands."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.core import sharding
from cf2loc_jax.evaluation import evaluate
from cf2loc_jax.models import experiment
from cf2loc_jax.training import train
from cf2loc_jax.training import init as train_init
from cf2loc_jax.data.pipeline import stage1_loader
from cf2loc_jax.localization.inference import SamplerConfig, query_keys
from conftest import tiny_config

ROOT = Path(__file__).resolve().parents[1]


def _first_batch(config, split="train", training=False):
    ds = experiment.open_split(config, split, progress=False)
    with stage1_loader(ds, experiment.data_config(config), training=training) as loader:
        return next(loader)


def test_run_directory_and_metrics(trained_run):
    run, _, result = trained_run
    assert result["step"] == 6
    records = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    train_recs = [r for r in records if r["split"] == "train"]
    val_recs = [r for r in records if r["split"] == "val"]
    assert [r["step"] for r in train_recs] == [1, 2, 3, 4, 5, 6]
    assert [r["step"] for r in val_recs] == [3, 6]
    assert all(np.isfinite(r["loss"]) and r["lr"] > 0 for r in train_recs)
    for key in ("recall_le_1m", "recall_lt_1m", "best_of_16_le_1m", "median_xy_m"):
        assert key in val_recs[-1]
    assert (run / "config.json").exists() and (run / "checkpoints" / "best").is_dir()
    assert sorted(os.listdir(run / "checkpoints" / "latest")) == ["4", "6"]  # keep_checkpoints=2


def test_frozen_backbone_gets_no_update_but_the_rest_does():
    c = experiment.stage1_base()  # official: frozen DA-V2 ViT-S (one block here, to stay cheap)
    c.model.vit.depth = 1
    model = experiment.build_model(c)
    b = experiment.example_batch(c, 1)
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), b["image"], b["floorplan"], jnp.zeros((1, 1, 4)),
                            jnp.zeros((1, 1), jnp.int32), b["wh"], b["resolution"])["params"]
    params = jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), shapes)
    grads = jax.tree.map(lambda p: jnp.full_like(p, 0.5), params)  # even if a gradient leaked through
    tx = train.make_optimizer(c, params, steps_per_epoch=10)
    updates, _ = jax.jit(tx.update)(grads, tx.init(params), params)
    backbone = jax.tree.leaves(updates["image_encoder"]["backbone"])
    assert len(backbone) >= 16 and all(float(jnp.abs(u).max()) == 0.0 for u in backbone)
    rest = [u for k, v in updates.items() for u in jax.tree.leaves(v) if k != "image_encoder"]
    rest += jax.tree.leaves(updates["image_encoder"]["proj"])
    assert rest and all(float(jnp.abs(u).min()) > 0.0 for u in rest)


def test_lr_schedule_is_cosine_per_epoch():
    c = experiment.stage1_base()
    lr = train.lr_schedule(c.optim, steps_per_epoch=10, epochs=30)
    assert float(lr(0)) == pytest.approx(1e-4) and float(lr(9)) == pytest.approx(1e-4)
    assert float(lr(150)) == pytest.approx(1e-5 + 0.5 * (1e-4 - 1e-5))  # epoch 15 of 30
    assert float(lr(300)) == pytest.approx(1e-5)


def test_tiny_config_overfits_four_samples(tiny_dataset):
    c = tiny_config(tiny_dataset, **{"data.rot90_p": 0.0})
    model = experiment.build_model(c)
    state, tx = train.create_state(model, c, jax.random.PRNGKey(1), 3)
    mesh = sharding.make_mesh(1)
    step = train.jit_train_step(model, tx, c, train.lr_schedule(c.optim, 3, c.train.epochs), mesh, state)
    batch = _first_batch(c)
    dev_batch = sharding.put_batch(batch, mesh)
    localize = evaluate.localize_fn(model, SamplerConfig.from_config(c), mesh)
    keys = query_keys(0, batch["frame_id"])

    def recall(st):
        out = jax.device_get(localize(st.variables(), dev_batch["image"], dev_batch["floorplan"], dev_batch["wh"],
                                      dev_batch["resolution"], keys))
        err = np.linalg.norm(out.pose[:, :2] - batch["pose"][:, :2], axis=-1) * batch["resolution"]
        return float(np.mean(err <= 1.0)), float(np.median(err))

    recall0, err0 = recall(state)
    state = sharding.put_replicated(state, mesh)
    losses = []
    for _ in range(300):
        state, logs = step(state, dev_batch)
        losses.append(float(logs["loss"]))
    first, last = np.mean(losses[:20]), np.mean(losses[-20:])
    assert last < 0.5 * first, (first, last)
    recall1, err1 = recall(state)
    assert recall1 > recall0 and recall1 >= 0.75 and err1 < err0, (recall0, recall1, err0, err1)


def test_resume_continues_with_the_same_metrics(tiny_dataset, tmp_path):
    c4 = tiny_config(tiny_dataset, **{"train.max_steps": 4, "train.eval_every_steps": 100})
    c2 = tiny_config(tiny_dataset, **{"train.max_steps": 2, "train.eval_every_steps": 100})
    train.train_and_evaluate(c4, str(tmp_path / "a"), progress=False)
    train.train_and_evaluate(c2, str(tmp_path / "b"), progress=False)  # stops (and saves) at step 2
    train.train_and_evaluate(c4, str(tmp_path / "b"), progress=False)  # resumes at 2, runs 3..4

    def losses(run):
        recs = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
        return {r["step"]: r["loss"] for r in recs if r["split"] == "train"}

    a, b = losses(tmp_path / "a"), losses(tmp_path / "b")
    assert sorted(b) == [1, 2, 3, 4]
    np.testing.assert_allclose([b[s] for s in (1, 2, 3, 4)], [a[s] for s in (1, 2, 3, 4)], rtol=1e-6)


@pytest.fixture(scope="module")
def tiny_model(tiny_dataset):
    c = tiny_config(tiny_dataset)
    model = experiment.build_model(c)
    variables = train_init.init_variables(model, c, jax.random.PRNGKey(0))
    batch = _first_batch(c, "test")
    return c, model, variables, batch


def test_stage1_localize_is_deterministic_and_batch_independent(tiny_model):
    c, model, variables, batch = tiny_model
    sampler = SamplerConfig.from_config(c)
    fn = evaluate.localize_fn(model, sampler, sharding.make_mesh(1))
    run = lambda b, keys: jax.device_get(fn(variables, b["image"], b["floorplan"], b["wh"], b["resolution"], keys))
    keys = query_keys(7, batch["frame_id"])
    out = run(batch, keys)
    chex.assert_shape(out.particles, (4, sampler.num_particles, 3))
    chex.assert_shape(out.modes, (4, 1, 3))
    np.testing.assert_array_equal(run(batch, keys).particles, out.particles)
    assert not np.allclose(run(batch, query_keys(8, batch["frame_id"])).particles, out.particles)
    order = np.array([2, 0, 3, 1])  # a query's result does not depend on its batch neighbours
    shuffled = run({k: v[order] for k, v in batch.items()}, keys[order])
    np.testing.assert_allclose(shuffled.particles, out.particles[order], atol=1e-4)
    theta = out.particles[..., 2]
    assert np.all((theta >= 0) & (theta < 2 * np.pi))
    assert np.all((out.particles[..., :2] >= 0) & (out.particles[..., :2] <= batch["wh"][:, None, :]))


def test_one_step_on_eight_devices_equals_one_device(tiny_dataset, tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tests" / "multidevice_step.py"), str(tiny_dataset), str(ROOT / "tests"),
         str(tmp_path / "xla")],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert np.isfinite(result["loss"])
    assert result["max_abs_diff"] <= 1e-5, result
    np.testing.assert_allclose(*result["grad_norm"], rtol=1e-5)


def test_depth_head_adds_an_auxiliary_loss_that_reaches_the_image_encoder(tiny_dataset):
    c = tiny_config(tiny_dataset, **{"model.depth_head": True, "train.depth_loss_weight": 2.0})
    model = experiment.build_model(c)
    variables = train_init.init_variables(model, c, jax.random.PRNGKey(0))
    assert "depth_head" in variables["params"]
    batch = jax.tree.map(jnp.asarray, _first_batch(c))
    grad_fn = jax.jit(jax.grad(lambda p: train.stage1_loss(model, p, variables["batch_stats"], batch,
                                                           jax.random.PRNGKey(1), c, True), has_aux=True))
    grads, (logs, _) = grad_fn(variables["params"])
    diff_only = logs["xy_noise_loss"] + logs["theta_noise_loss"]
    np.testing.assert_allclose(logs["loss"], diff_only + 2.0 * logs["depth_l1"], rtol=1e-6)
    depth = model.apply(variables, model.apply(variables, batch["image"], batch["floorplan"],
                                               method=model.encode).image_tokens, method=model.predict_depth)
    chex.assert_shape(depth, (4, 40))
    assert float(jnp.min(depth)) > 0.0
    np.testing.assert_allclose(logs["depth_l1"], jnp.mean(jnp.abs(depth - batch["depth"])), rtol=1e-5)
    assert float(jnp.abs(grads["depth_head"]["kernel"]).max()) > 0
    # Without the head (the official model) there is no such parameter and no such term.
    plain = train_init.init_variables(experiment.build_model(tiny_config(tiny_dataset)), c, jax.random.PRNGKey(0))
    assert "depth_head" not in plain["params"]
