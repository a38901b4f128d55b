"""Training: ``python -m cf2loc_jax.train --config configs/NAME.py --workdir DIR [--config.x=y]``.

Stage 1 (``config.stage = 1``) trains the diffusion localizer; stage 2 (``configs/*_refiner.py``,
``--config.stage1_run=RUN``) trains the dense refiner on the frozen stage-1 run's image tokens.
A :class:`Task` holds what differs between the stages (model, loss, initial variables, loader,
validation, the frozen inputs); the loop, the update step and the checkpoints are shared.

One pure update function (``train_step``), jitted once with donation and explicit shardings over
a ``('data',)`` mesh: the global batch is split across devices, parameters and optimizer state
are replicated (one device is the trivial mesh). AdamW, cosine LR from ``optim.lr`` to
``optim.min_lr`` (per epoch, as the official ``CosineAnnealingLR``), weight decay, global-norm
clipping; the frozen image backbone gets no updates. Orbax keeps the latest checkpoints (with
the input iterator's state, so a resumed run sees exactly the batches it would have seen) and
the best one by validation recall; metrics go to ``DIR/metrics.jsonl``.

Crashes: a run killed at any moment resumes with the same command and ends bitwise where an
uninterrupted run ends (on CPU; ``tests/test_crash.py``, ``bin/kill_campaign``): orbax commits a
checkpoint by renaming it when complete, ``config.json`` is replaced atomically, and on resume
``metrics.jsonl`` is cut back to the restored step (records after it are recomputed).
Non-finite values: a step whose loss or gradient is not finite is dropped inside the jitted
update (parameters, optimizer and batch statistics keep their values), so no checkpoint ever
holds one; ``train.nonfinite = "skip"`` counts it and goes on, ``"stop"`` ends the run with one
line (exit 2); either way ``metrics.jsonl`` gets a ``"split": "nonfinite"`` record.
Multi-host (``--multihost``, :mod:`cf2loc_jax.core.distributed`): the mesh spans all processes, each
reads its rows of every global batch, only process 0 writes config and metrics; validation
splits the queries over the processes and merges the results.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from typing import Any, Callable

import flax
import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from tqdm import tqdm

from cf2loc_jax.core import configlib, distributed, faults, geometry, runtime, sharding
from cf2loc_jax.evaluation import evaluate, metrics
from cf2loc_jax.models import diffusion, experiment, refiner
from cf2loc_jax.training import cache
from cf2loc_jax.training.init import initial_variables, with_stage1
from cf2loc_jax.weights import checkpoints
from cf2loc_jax.data import camera as camera_record
from cf2loc_jax.data.feature_cache import FIELDS as CACHE_FIELDS
from cf2loc_jax.data.pipeline import stage1_loader, stage2_loader
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli
from cf2loc_jax.models.refiner import DenseRefiner
from cf2loc_jax.models.stage1 import Stage1Model
from cf2loc_jax.core.validate import output_dir


NONFINITE_ACTIONS = ("skip", "stop")
NONFINITE_KEYS = ("nonfinite_loss", "nonfinite_grads")  # 1.0 where the step's loss / a gradient was not finite


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar
    params: Any
    batch_stats: Any
    opt_state: Any
    key: jax.Array  # base PRNG key; step keys are fold_in(key, step)

    def variables(self) -> dict:
        return {"params": self.params, "batch_stats": self.batch_stats}


# --------------------------------------------------------------------------- optimizer


def lr_schedule(optim: ml_collections.ConfigDict, steps_per_epoch: int, epochs: int,
                max_steps: int = 0) -> optax.Schedule:
    """Cosine from ``lr`` to ``min_lr`` over ``epochs`` (per epoch, as the official
    ``CosineAnnealingLR``, or per step over the run's steps, ``max_steps`` if it stops earlier),
    optional linear warmup."""
    lr, min_lr = float(optim.lr), float(optim.min_lr)
    total = max(1, epochs)
    if lr == min_lr:
        sched = optax.constant_schedule(lr)
    elif optim.schedule == "cosine_per_epoch":
        def sched(step):
            epoch = jnp.minimum(step // max(1, steps_per_epoch), total)
            return min_lr + (lr - min_lr) * 0.5 * (1.0 + jnp.cos(jnp.pi * epoch / total))
    elif optim.schedule == "cosine_per_step":
        steps = total * steps_per_epoch if not max_steps else min(max_steps, total * steps_per_epoch)
        sched = optax.cosine_decay_schedule(lr, max(1, steps - optim.warmup_steps), alpha=min_lr / lr)
    else:
        raise InputError(f"config.optim.schedule must be cosine_per_epoch or cosine_per_step, got {optim.schedule!r}")
    if optim.warmup_steps > 0:
        return optax.join_schedules([optax.linear_schedule(0.0, lr, optim.warmup_steps), sched], [optim.warmup_steps])
    return sched


def trainable_labels(params: Any, freeze_backbone: bool, freeze_image_branch: bool = False) -> Any:
    """``'frozen'`` for the image backbone when it is frozen (stage 1) or for the whole image
    branch (a refiner's own copy is never trained), ``'train'`` elsewhere."""

    def label(path, _):
        names = [getattr(p, "key", str(p)) for p in path]
        image = "image_encoder" in names
        frozen = image and (freeze_image_branch or (freeze_backbone and "backbone" in names))
        return "frozen" if frozen else "train"

    return jax.tree_util.tree_map_with_path(label, params)


def make_optimizer(config: ml_collections.ConfigDict, params: Any, steps_per_epoch: int) -> optax.GradientTransformation:
    o = config.optim
    adamw = optax.flatten(optax.chain(
        optax.clip_by_global_norm(o.grad_clip),
        optax.adamw(lr_schedule(o, steps_per_epoch, config.train.epochs, config.train.max_steps),
                    b1=o.b1, b2=o.b2, eps=o.eps, weight_decay=o.weight_decay),
    ))
    stage2 = config.get("stage", 1) == 2
    labels = trainable_labels(params, not stage2 and bool(config.model.freeze_image_backbone), stage2)
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, labels)


# --------------------------------------------------------------------------- model and state


def create_state(model, config, key, steps_per_epoch) -> tuple[TrainState, optax.GradientTransformation]:
    variables, train_key = initial_variables(model, config, key)
    tx = make_optimizer(config, variables["params"], steps_per_epoch)
    state = TrainState(jnp.int32(0), variables["params"], variables["batch_stats"], tx.init(variables["params"]), train_key)
    return state, tx


# --------------------------------------------------------------------------- update


def stage1_loss(model: Stage1Model, params, batch_stats, batch: dict, key: jax.Array,
                config: ml_collections.ConfigDict, train: bool,
                draws: tuple[jax.Array, jax.Array] | None = None) -> tuple[jax.Array, tuple[dict, Any]]:
    """The official objective on one batch: 8 noised copies per image, eps-MSE with theta weight;
    plus, with ``model.depth_head`` (ours), ``train.depth_loss_weight`` x L1 on depth40. The
    steps and noise are drawn from ``key`` unless ``draws = (t [B, P], noise [B, P, 4])`` gives
    them (the official code's own, in the training-step parity test)."""
    d = config.diffusion
    noise_key, dropout_key = jax.random.split(key)
    schedule = diffusion.cosine_schedule(d.train_steps, d.cosine_s)
    x0 = geometry.pose_to_state(batch["pose"], batch["wh"])
    if draws is None:
        x_t, t, noise = diffusion.training_targets(noise_key, x0, d.train_particles, d.train_steps, schedule)
    else:
        t, noise = draws
        x_t = diffusion.q_sample(schedule, jnp.broadcast_to(x0[:, None], noise.shape), t, noise)
    variables = {"params": params, "batch_stats": batch_stats}
    # A batch from the feature cache carries the frozen image path's output instead of the photo.
    args = (batch.get("image"), batch["floorplan"], x_t, t, batch["wh"], batch["resolution"])
    grid = batch.get(CACHE_FIELDS[1])
    if train:
        eps, updates = model.apply(variables, *args, train=True, image_grid=grid, rngs={"dropout": dropout_key},
                                   mutable=["batch_stats", "intermediates"])
        new_stats = updates["batch_stats"]
    else:
        eps, updates = model.apply(variables, *args, train=False, image_grid=grid, mutable=["intermediates"])
        new_stats = batch_stats
    terms = diffusion.diffusion_loss_terms(eps, noise)
    loss = terms["xy_noise_loss"] + d.theta_loss_weight * terms["theta_noise_loss"]
    if model.config.depth_head:
        (depth,) = updates["intermediates"]["depth"]
        terms["depth_l1"] = jnp.mean(jnp.abs(depth - batch["depth"]))
        loss = loss + config.train.depth_loss_weight * terms["depth_l1"]
    return loss, ({"loss": loss, **terms}, new_stats)


def stage2_loss(model: DenseRefiner, stage1: Stage1Model, params, batch_stats, batch: dict, key: jax.Array,
                frozen: Any, config: ml_collections.ConfigDict, train: bool) -> tuple[jax.Array, tuple[dict, Any]]:
    """The official refiner objective: SmoothL1(dxy) + (1 - cos dtheta) + CE(heatmap) + BCE(score),
    weighted by ``config.loss``, on the frozen stage-1 image tokens (``frozen`` = stage-1 variables)."""
    variables = {"params": params, "batch_stats": batch_stats}
    if CACHE_FIELDS[2] in batch:  # from the feature cache: the frozen stage-1 image tokens
        tokens = batch[CACHE_FIELDS[2]]
    elif model.config.own_image_branch:
        tokens = model.apply(variables, batch["image"], method=DenseRefiner.encode_image)
    else:
        tokens = jax.lax.stop_gradient(stage1.apply(frozen, batch["image"], method=Stage1Model.encode_image))
    args = (batch["local_map"], batch["candidate"], batch["wh"], tokens)
    if train:
        out, updates = model.apply(variables, *args, train=True, rngs={"dropout": key}, mutable=["batch_stats"])
        new_stats = updates["batch_stats"]
    else:
        out, new_stats = model.apply(variables, *args, train=False), batch_stats
    w = config.loss
    terms = refiner.refiner_loss_terms(out, batch, model.config.crop_size_m, w.heatmap_sigma_m)
    loss = (w.xy_weight * terms["xy_loss"] + w.theta_weight * terms["theta_loss"]
            + w.score_weight * terms["score_loss"] + w.heatmap_weight * terms["heatmap_loss"])
    return loss, ({"loss": loss, **terms}, new_stats)


LossFn = Callable[[Any, Any, dict, jax.Array, Any], tuple[jax.Array, tuple[dict, Any]]]


def _all_finite(tree: Any) -> jax.Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(True)


def train_step(state: TrainState, batch: dict, frozen: Any, *, loss_fn: LossFn, tx: optax.GradientTransformation,
               lr_fn: Callable) -> tuple[TrainState, dict]:
    """One optimizer step (pure): returns the new state and scalar metrics. ``loss_fn(params,
    batch_stats, batch, key, frozen)``; ``frozen`` holds inputs that are not trained (stage 2:
    the stage-1 variables). A step with a non-finite loss or gradient changes nothing but the
    step counter (the batch is consumed) and says so in ``logs[NONFINITE_KEYS]``."""
    key = jax.random.fold_in(state.key, state.step)
    grad_fn = jax.value_and_grad(loss_fn, argnums=0, has_aux=True)
    (loss, (logs, new_stats)), grads = grad_fn(state.params, state.batch_stats, batch, key, frozen)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    loss_ok, grads_ok = jnp.isfinite(loss), _all_finite(grads)
    ok = loss_ok & grads_ok
    new = jax.tree.map(lambda n, o: jnp.where(ok, n, o), (params, new_stats, opt_state),
                       (state.params, state.batch_stats, state.opt_state))
    logs = dict(logs, grad_norm=optax.tree.norm(grads), lr=lr_fn(state.step),
                **dict(zip(NONFINITE_KEYS, (1.0 - loss_ok.astype(jnp.float32), 1.0 - grads_ok.astype(jnp.float32)))))
    return state.replace(step=state.step + 1, params=new[0], batch_stats=new[1], opt_state=new[2]), logs


def jit_update(loss_fn: LossFn, tx, lr_fn, mesh, state: TrainState, frozen: Any = None, frame_ids: bool = False):
    """``step(state, batch) -> (state, logs)``: :func:`train_step` jitted once, the state donated,
    the batch split over the mesh's data axis, state and ``frozen`` replicated; with
    ``frame_ids`` the logs also carry the (global) batch's ``frame_ids``."""
    repl, rows = sharding.replicated(mesh), sharding.batch_sharded(mesh)
    state_sh = jax.tree.map(lambda _: repl, state)
    frozen = sharding.put_replicated({} if frozen is None else frozen, mesh)

    def update(state, batch, frozen):
        new, logs = train_step(state, batch, frozen, loss_fn=loss_fn, tx=tx, lr_fn=lr_fn)
        return new, (dict(logs, frame_ids=batch["frame_id"]) if frame_ids else logs)

    step = jax.jit(
        update,
        in_shardings=(state_sh, rows, jax.tree.map(lambda _: repl, frozen)),
        out_shardings=(state_sh, repl),
        donate_argnums=0,
    )
    return lambda s, batch: step(s, batch, frozen)


def stage1_loss_fn(model: Stage1Model, config: ml_collections.ConfigDict) -> LossFn:
    def loss_fn(params, batch_stats, batch, key, _frozen):
        return stage1_loss(model, params, batch_stats, batch, key, config, True)

    return loss_fn


def jit_train_step(model, tx, config, lr_fn, mesh, state: TrainState):
    """The stage-1 update step (see :func:`jit_update`)."""
    return jit_update(stage1_loss_fn(model, config), tx, lr_fn, mesh, state)


# --------------------------------------------------------------------------- validation


def validate(model, variables, config, dataset, mesh, max_queries: int = 0, frames=None) -> dict:
    """Stage-1 recall (both conventions), errors and oracle recalls on a validation split (each
    process localizes its share of the queries, :func:`distributed.split_queries`)."""
    variables = distributed.local_copy(variables)
    preds = distributed.split_queries(
        lambda share, local, size: evaluate.run_stage1(model, variables, config, dataset, local, size,
                                                       config.eval.seed, progress=False, frames=share),
        evaluate.query_ids(dataset, frames, max_queries), mesh, config.train.val_batch_size)
    xy, th = metrics.pose_errors(preds.pose, preds.true, preds.resolution)
    return {**metrics.summary(xy, th), **metrics.oracle_recalls(preds.particles, preds.true, preds.resolution)}


def validate_refiner(model: DenseRefiner, variables, stage1: Stage1Model, stage1_vars, config, dataset, mesh,
                     max_queries: int = 0, frames=None) -> dict:
    """Refined recall from the validation split's fixed jittered candidates (official model
    selection: val refined 0.5 m recall), beside the candidates' own recall (split as :func:`validate`)."""
    variables, stage1_vars = distributed.local_copy((variables, stage1_vars))
    preds = distributed.split_queries(
        lambda share, local, size: evaluate.run_refiner_on_jitter(model, variables, stage1, stage1_vars, config,
                                                                  dataset, local, size, frames=share),
        evaluate.query_ids(dataset, frames, max_queries), mesh, config.train.val_batch_size)
    out = {}
    for name, (pose, true, res) in preds.items():  # "refined", "candidate"
        summary = metrics.summary(*metrics.pose_errors(pose, true, res))
        out.update({f"{name}_{k}": v for k, v in summary.items()})
        if name == "refined":
            out.update(summary)
    return out


# --------------------------------------------------------------------------- tasks


@dataclasses.dataclass
class Task:
    """What differs between training stage 1 and stage 2."""

    model: Any
    loss_fn: LossFn
    loader: Callable  # (dataset, data config, training) -> BatchLoader
    validate: Callable[[dict, Any, Any, np.ndarray | None], dict]  # (variables, dataset, mesh, frames)
    frozen: Any = None
    meta: dict = dataclasses.field(default_factory=dict)


def make_task(config: ml_collections.ConfigDict, stage1: tuple | None = None) -> Task:
    """The :class:`Task` of ``config.stage`` (``stage1`` from :func:`with_stage1` for stage 2)."""
    model = experiment.build_model(config)
    if config.stage == 1:
        def validate_fn(variables, dataset, mesh, frames):
            return validate(model, variables, config, dataset, mesh, config.train.val_max_queries, frames)

        return Task(model, stage1_loss_fn(model, config), stage1_loader, validate_fn)
    if config.stage != 2 or stage1 is None:
        raise InputError(f"config.stage must be 1 or 2 (with a stage-1 run), got {config.stage}")
    _, s1_model, s1_vars, s1_meta = stage1

    def loss_fn(params, batch_stats, batch, key, frozen):
        return stage2_loss(model, s1_model, params, batch_stats, batch, key, frozen, config, True)

    def validate_fn(variables, dataset, mesh, frames):
        return validate_refiner(model, variables, s1_model, s1_vars, config, dataset, mesh,
                                config.train.val_max_queries, frames)

    return Task(model, loss_fn, stage2_loader, validate_fn, frozen=s1_vars, meta={"stage1_step": s1_meta["step"]})


# --------------------------------------------------------------------------- loop


class MetricsWriter:
    """Appends one JSON object per line to ``DIR/metrics.jsonl`` (only where ``enabled``: the
    primary process of a multi-process run)."""

    def __init__(self, run_dir: str, enabled: bool = True):
        self.path = os.path.join(run_dir, "metrics.jsonl")
        self.enabled = enabled

    def write(self, record: dict) -> None:
        """Append ``record``; a non-finite number is written as ``null`` (strict JSON)."""
        if self.enabled:
            record = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in record.items()}
            with open(self.path, "a") as f:
                f.write(json.dumps(record, sort_keys=True) + "\n")

    def rewind(self, step: int) -> int:
        """Keep the records of steps up to ``step`` (a resumed run recomputes the later ones) and
        drop a line cut short by a crash; atomic. Returns how many records were dropped."""
        if not self.enabled or not os.path.exists(self.path):
            return 0
        with open(self.path) as f:
            lines = f.read().splitlines()
        kept = []
        for line in lines:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict) and record.get("step", 0) <= step:
                kept.append(line)
        if len(kept) < len(lines):
            tmp = self.path + ".tmp"
            with open(tmp, "w") as f:
                f.write("".join(line + "\n" for line in kept))
            os.replace(tmp, self.path)
        return len(lines) - len(kept)


def _scalars(tree: dict) -> dict:
    return {k: float(v) for k, v in jax.device_get(tree).items()}


class NonFiniteMonitor:
    """Reads each step's non-finite flags one step late (the host does not wait for the step it
    has just dispatched), records a non-finite step and stops the run when ``action == "stop"``."""

    def __init__(self, action: str, writer: MetricsWriter, skipped: int = 0):
        if action not in NONFINITE_ACTIONS:
            raise InputError(f"config.train.nonfinite must be one of {', '.join(NONFINITE_ACTIONS)}, got {action!r}")
        self.action, self.writer, self.skipped = action, writer, skipped
        self.pending: tuple[int, dict] | None = None
        self.last_saved = 0

    def push(self, step: int, logs: dict) -> None:
        """Check the previous step, remember this one."""
        self.flush()
        self.pending = (step, logs)

    def flush(self) -> None:
        """Check the remembered step now (before anything is logged or saved)."""
        if self.pending is None:
            return
        step, logs = self.pending
        self.pending = None
        flags = jax.device_get({k: logs[k] for k in (*NONFINITE_KEYS, "loss")})
        what = [k.removeprefix("nonfinite_") for k in NONFINITE_KEYS if flags[k] > 0]
        if not what:
            return
        self.skipped += 1
        self.writer.write({"step": step, "split": "nonfinite", "nonfinite": what, "loss": float(flags["loss"]),
                           "action": self.action, "skipped_total": self.skipped})
        if self.action == "stop":
            raise InputError(f"non-finite {' and '.join(what)} at step {step}: training stopped "
                             f"(train.nonfinite=stop); the checkpoints are those of step {self.last_saved} or earlier")


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, progress: bool = True) -> dict:
    """Train ``config.stage`` in ``workdir`` (resuming from its latest checkpoint); returns the
    last validation metrics (and ``best``, ``step``, ``nonfinite_skipped``)."""
    stage1 = None
    if config.get("stage") == 2:
        config, stage1 = with_stage1(config, workdir)
    elif config.get("stage") != 1:
        raise InputError(f"config.stage must be 1 or 2, got {config.get('stage')}")
    primary = distributed.is_primary()
    os.makedirs(workdir, exist_ok=True)
    saved = os.path.join(workdir, checkpoints.CONFIG_FILE)
    if os.path.exists(saved):
        old = checkpoints.read_config(workdir)
        if experiment.model_section(old) != experiment.model_section(config):
            raise InputError("workdir holds a run with a different model config; use a new --workdir", workdir)
    if primary:
        checkpoints.stage_config(workdir, config)  # a failed resume leaves config.json as it was
        camera_record.write_camera(workdir, camera_record.dataset_camera(config))  # what localize converts photos to

    mesh = sharding.make_mesh(config.train.num_devices or None)
    data_cfg = experiment.data_config(config)
    shard = sharding.process_rows(mesh, data_cfg.batch_size)
    fault = faults.from_env()

    if data_cfg.feature_cache:
        cache.check_cacheable(config)
    task = make_task(config, stage1)
    train_ds = experiment.open_split(config, config.dataset.train_split, progress and primary)
    val_ds = experiment.open_split(config, config.dataset.val_split, progress and primary)
    val_frames = experiment.validation_frames(config, val_ds)
    if config.stage == 2:
        for scene in train_ds.scenes + val_ds.scenes:
            w, h = scene.map_wh
            refiner.check_crop_fits(config.model.crop_size_m, w * scene.resolution, h * scene.resolution, scene.dir)
    loader = task.loader(train_ds, data_cfg, training=True, shard=shard)
    steps_per_epoch = loader.steps_per_epoch
    if steps_per_epoch == 0:
        raise InputError(f"train split has {len(train_ds)} frames, fewer than one batch of {data_cfg.batch_size}")
    total_steps = config.train.epochs * steps_per_epoch
    if config.train.max_steps:
        total_steps = min(total_steps, config.train.max_steps)
    eval_every = config.train.eval_every_steps or steps_per_epoch

    model = task.model
    state, tx = create_state(model, config, jax.random.PRNGKey(config.seed), steps_per_epoch)
    lr_fn = lr_schedule(config.optim, steps_per_epoch, config.train.epochs, config.train.max_steps)
    ckpt = checkpoints.RunCheckpoints(workdir, keep_latest=config.train.keep_checkpoints)
    restored = ckpt.restore_latest({"params": state.params, "batch_stats": state.batch_stats},
                                   {"step": state.step, "opt_state": state.opt_state, "key": state.key})
    best_meta = ckpt.best_meta()
    best = best_meta["value"] if best_meta else -math.inf
    writer = MetricsWriter(workdir, enabled=primary)
    monitor = NonFiniteMonitor(config.train.nonfinite, writer)
    if restored is not None:
        step, model_vars, train_vars, data_state, meta = restored
        state = TrainState(train_vars["step"], model_vars["params"], model_vars["batch_stats"],
                           train_vars["opt_state"], train_vars["key"])
        loader.set_state(data_state)
        monitor.skipped = int(meta.get("nonfinite_skipped", 0))
        monitor.last_saved = step
    if data_cfg.feature_cache:  # refuse a cache of other weights (those the run holds now), images, grid or frames
        variables = {"params": state.params, "batch_stats": state.batch_stats} if config.stage == 1 else None
        cache.require(config, cache.frozen_path(config, stage1, variables), train_ds)
    writer.rewind(int(state.step))  # a crash after the last checkpoint: its records are recomputed
    state = sharding.put_replicated(state, mesh)
    step_fn = jit_update(task.loss_fn, tx, lr_fn, mesh, state, task.frozen, frame_ids=config.train.log_frame_ids)

    def save_latest():
        ckpt.save_latest(int(state.step), {"params": state.params, "batch_stats": state.batch_stats},
                         {"step": state.step, "opt_state": state.opt_state, "key": state.key},
                         loader.get_state(), {"epoch": loader.epoch, "step": int(state.step),
                                              "nonfinite_skipped": monitor.skipped, **task.meta})
        monitor.last_saved = int(state.step)

    def put(batch):
        if shard[1] == 1:
            return sharding.put_batch(batch, mesh)
        return sharding.put_local_batch(batch, mesh, data_cfg.batch_size)

    step = int(state.step)
    last_val: dict = {}
    bar = tqdm(total=total_steps, initial=step, desc="train", unit="step", dynamic_ncols=True,
               disable=not (progress and primary))
    t0, t_steps = time.perf_counter(), 0
    try:
        while step < total_steps:
            batch = fault.poison(next(loader), step + 1)
            with fault.phase("step", step + 1):
                state, logs = step_fn(state, put(batch))
            step += 1
            t_steps += 1
            bar.update(1)
            monitor.push(step, logs)
            do_log = step % config.train.log_every_steps == 0 or step == total_steps
            do_eval = step % eval_every == 0 or step == total_steps
            if do_log or do_eval or step % config.train.checkpoint_every_steps == 0:
                monitor.flush()
            if do_log:
                frame_ids = logs.pop("frame_ids", None)
                rec = _scalars(logs)
                rec.update(step=step, epoch=step / steps_per_epoch, split="train",
                           steps_per_sec=t_steps / (time.perf_counter() - t0))
                if frame_ids is not None:
                    rec["frame_ids"] = np.asarray(jax.device_get(frame_ids)).tolist()
                t0, t_steps = time.perf_counter(), 0
                writer.write(rec)
                bar.set_postfix(loss=f"{rec['loss']:.4f}", lr=f"{rec['lr']:.2e}")
            if do_eval:
                with fault.phase("val", step):
                    last_val = task.validate(state.variables(), val_ds, mesh, val_frames)
                writer.write({"step": step, "epoch": step / steps_per_epoch, "split": "val", **last_val})
                value = last_val.get(config.train.best_metric, -math.inf)
                if primary:
                    bar.write(f"[val] step {step}: " + ", ".join(
                        f"{k}={last_val[k]:.3g}" for k in ("recall_le_1m", "recall_le_0.5m", "recall_le_0.1m",
                                                           "median_xy_m") if k in last_val))
                if value > best:
                    best = value
                    ckpt.save_best(step, {"params": state.params, "batch_stats": state.batch_stats},
                                   {"metric": config.train.best_metric, "value": value, "step": step, "val": last_val,
                                    **task.meta})
            if do_eval or step % config.train.checkpoint_every_steps == 0:
                with fault.phase("save", step):
                    save_latest()
        monitor.flush()
    finally:
        bar.close()
        loader.close()
        ckpt.wait()
        ckpt.close()
    return {**last_val, "best": best, "step": step, "nonfinite_skipped": monitor.skipped}


@cli
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    p = ArgumentParser(prog="cf2loc_jax.train", description="Train CF2Loc stage 1 or the stage-2 refiner.")
    p.add_argument("--config", required=True, help="experiment file, e.g. configs/synthetic.py")
    p.add_argument("--workdir", required=True, help="run directory (resumes if it holds a checkpoint)")
    p.add_argument("--no-progress", action="store_true")
    distributed.add_arguments(p)
    args, rest = p.parse_with_overrides(argv)
    output_dir(args.workdir, "--workdir")
    runtime.configure_cli()
    distributed.initialize(args)  # before the config file runs any JAX code
    config = configlib.load(args.config, rest)
    result = train_and_evaluate(config, args.workdir, progress=not args.no_progress)
    if distributed.is_primary():
        print(json.dumps(result, indent=2, sort_keys=True))
