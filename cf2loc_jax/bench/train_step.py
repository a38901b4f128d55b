"""One official-size training step, ours against the official Lightning step, and what the frozen ViT costs.

``run(quick)`` measures in a worker process (``python -m cf2loc_jax.bench.train_step
--worker``, the tuned settings of :mod:`cf2loc_jax.bench.stage1`); ``python -m
cf2loc_jax.bench.train_step [--quick]`` prints the same JSON.

- ``step``: ``configs/s3d.py`` at batch 8 (frozen random ViT-S at 364x644, 256x256 gray map,
  8 training particles): our update step (:func:`cf2loc_jax.training.train.train_step`: loss, gradients,
  global-norm clipping, AdamW; the function ``train.jit_train_step`` jits, compiled here once
  for one device without donating the state, so that the timed program is the one whose
  ``costs`` are reported) against the official ``PoseQueryDiffusionLocalizer.training_step`` +
  ``backward`` + ``clip_grad_norm_(gradient_clip_val)`` + ``AdamW.step`` (what Lightning runs per
  step; ``configure_optimizers``'s optimizer, the official S3D config, the module in train mode
  with its frozen backbone in eval mode) on the same batch, calls alternating round by round
  (:func:`cf2loc_jax.bench.stage1.interleaved`, one warm-up call each); ``official_vs_ours`` is
  the median of per-round ratios; ``others_cpu_share``: the CPU time other processes took
  meanwhile (:class:`cf2loc_jax.bench.OthersCPU`). Weights: random on both sides (speed does
  not depend on them).
- ``ours_cached``: the same step reading the feature cache (``cf2loc_jax.cache``: the frozen ViT's
  output on the token grid instead of the photo), in the same rounds; ``official_vs_cached`` and
  ``cached_vs_uncached`` are paired ratios. ``cache``: its build throughput (the frozen path alone),
  bytes per photo and random reads per second from an fp32 and a bf16 store, against the cached
  step's samples/s, the Structured3D train split's size projected from the measured bytes, and
  ``bf16_effect``: the loss and gradient of one step from bf16-rounded features against fp32.
- ``refiner`` (full size only): the refiner's update step (``configs/s3d_refiner.py``, batch 16, on a
  random stage 1), ours uncached (the frozen stage-1 image branch encodes the photos) and from the
  feature cache (its image tokens), against the official ``PoseLocalRefinerLightning`` step (its
  frozen image-branch copy encodes the photos; ``training_step`` + ``backward`` + ``clip_grad_norm_``
  + ``AdamW.step``), interleaved in the same rounds.
- ``costs``: XLA's view of the compiled programs (``memory_analysis``: temporaries = the
  activations kept for the backward pass and other scratch; ``cost_analysis``: FLOPs) of our
  step with the backbone frozen (the default), the same step with
  ``model.freeze_image_backbone=False``, the training-mode loss alone (forward, no gradient) and
  the backbone's forward alone. A frozen backbone costs no backward pass and keeps no
  activations when what the frozen step adds to the loss forward is no more than a backward pass
  of the trained part (about 2x its forward FLOPs: ``added_vs_trained_forward``), while the
  unfrozen step adds about a backward through the backbone on top
  (``unfrozen_minus_frozen_vs_backbone_forward``, about 2) and far more temporaries:
  ``frozen_backbone`` reports these and ``no_backward_pass`` (the rule in ``rule``).

``--quick``: a tiny ViT stage 1 (:data:`QUICK_OVERRIDES`) at batch 2, 2 rounds; the official
side (when available) runs its own architecture (ViT-S) on the same tiny batch.
"""

from __future__ import annotations

import contextlib
import functools
import os
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cf2loc_jax import bench
from cf2loc_jax.core import runtime
from cf2loc_jax.bench import stage1 as bench1

ROOT = Path(__file__).resolve().parents[2]
CONFIG_FILE = "s3d.py"
BATCH = 8
STEPS_PER_EPOCH = 1000  # only shapes the LR schedule
POSE_PX = 100.0  # every pose of the benchmark batch: inside the 256 px map
MAP_PX = 256.0
RESOLUTION = 0.02
ROUNDS, QUICK_ROUNDS = 3, 2
QUICK_BATCH = 2
QUICK_OVERRIDES = (  # a 2-layer ViT of width 32 on 28x42 photos: compiles in seconds
    "--config.model.vit.embed_dim=32", "--config.model.vit.depth=2", "--config.model.vit.num_heads=2",
    "--config.data.image_size=[28, 42]", "--config.data.floorplan_size=[32, 32]",
    "--config.model.feature_dim=32", "--config.model.num_heads=2", "--config.model.map_feature_dim=16",
    "--config.model.image_token_grid=[2, 3]",
)
REFINER_CONFIG_FILE = "s3d_refiner.py"
REFINER_BATCH = 16  # the official refiner's batch size
CACHE_FRAMES = 64  # frames of the benchmark's feature store
S3D_TRAIN_FRAMES = 76_860  # projected: the official test's 6,405 frames / 250 scenes x 3,000 train scenes
MAX_BACKWARD_FACTOR = 3.0  # a backward pass costs about 2x its forward in FLOPs (+ the optimizer)

HEADLINE = (
    ("training step, ours (s3d.py, batch 8)", "results/step/ours/median_ms", "ms", ""),
    ("training step, official Lightning", "results/step/official/median_ms", "ms", ""),
    ("official / ours, training step", "results/step/official_vs_ours", "x", ""),
    ("training step, ours from the feature cache", "results/step/ours_cached/median_ms", "ms", ""),
    ("official / ours cached, training step", "results/step/official_vs_cached", "x", "target >= 10"),
    ("uncached / cached, training step", "results/step/cached_vs_uncached", "x", ""),
    ("refiner step, ours (s3d_refiner.py, batch 16)", "results/refiner/ours/median_ms", "ms", ""),
    ("refiner step, ours from the feature cache", "results/refiner/ours_cached/median_ms", "ms", ""),
    ("refiner step, official Lightning", "results/refiner/official/median_ms", "ms", ""),
    ("official / ours cached, refiner step", "results/refiner/official_vs_cached", "x", "target >= 10"),
    ("cache build (frozen ViT forward)", "results/cache/build_photos_per_s", "photos/s", ""),
    ("cache per photo, fp32 / bf16", "results/cache/float32/bytes_per_photo", "B", ""),
    ("cache reads / cached step, bf16", "results/cache/bfloat16/reads_vs_cached_step", "x", "must be > 1"),
    ("bf16 store: gradient change, relative", "results/cache/bf16_effect/grad_rel_diff", "", ""),
    ("other processes' CPU share, training step", "results/step/others_cpu_share", "", "0 = machine idle"),
    ("step temporaries, frozen ViT", "results/costs/frozen/temp_size_mb", "MB", ""),
    ("step temporaries, ViT trained", "results/costs/unfrozen/temp_size_mb", "MB", ""),
    ("step GFLOP, frozen ViT", "results/costs/frozen/gflops", "GFLOP", ""),
    ("step GFLOP, ViT trained", "results/costs/unfrozen/gflops", "GFLOP", ""),
    ("loss forward alone", "results/costs/loss_forward/gflops", "GFLOP", ""),
)


def load_config(batch: int, overrides: tuple[str, ...] = (), frozen: bool | None = None,
                config_file: str = CONFIG_FILE):
    """``configs/CONFIG_FILE`` at ``batch`` with a random backbone (and ``overrides``)."""
    from cf2loc_jax.core import configlib

    extra = () if frozen is None else (f"--config.model.freeze_image_backbone={str(frozen).lower()}",)
    return configlib.load(ROOT / "configs" / config_file, [
        f"--config.data.batch_size={batch}", "--config.model.dav2_checkpoint=", *overrides, *extra])


def host_batch(config, batch: int) -> dict:
    """A training batch of ``config``'s shapes: zeros, every pose at (100, 100) px of a 256 px map."""
    from cf2loc_jax.models import experiment

    host = experiment.example_batch(config, batch)
    host["wh"][:], host["resolution"][:], host["pose"][:] = MAP_PX, RESOLUTION, POSE_PX
    return host


def _state(config):
    """``(model, state, tx, lr_fn)`` of a fresh stage-1 run of ``config``."""
    import jax

    from cf2loc_jax.models import experiment
    from cf2loc_jax.training import train

    model = experiment.build_model(config)
    state, tx = train.create_state(model, config, jax.random.PRNGKey(0), STEPS_PER_EPOCH)
    lr_fn = train.lr_schedule(config.optim, STEPS_PER_EPOCH, config.train.epochs, config.train.max_steps)
    return model, state, tx, lr_fn


def donated_step(loss_fn, tx, lr_fn, state, host: dict, frozen: Any = None) -> Callable[[], Any]:
    """:func:`cf2loc_jax.training.train.jit_update` on one device, its own copy of ``state``
    donated, on the fixed batch ``host``: a callable that runs one step (keeping the new state) and
    blocks."""
    import jax
    import jax.numpy as jnp

    from cf2loc_jax.core import sharding
    from cf2loc_jax.training import train

    mesh = sharding.make_mesh(1)
    held = {"state": sharding.put_replicated(jax.tree.map(jnp.copy, state), mesh)}
    step = train.jit_update(loss_fn, tx, lr_fn, mesh, held["state"], frozen)
    device_batch = sharding.put_batch(host, mesh)

    def one():
        held["state"], logs = step(held["state"], device_batch)
        return jax.block_until_ready(logs)

    return one


def our_step(config, host: dict) -> tuple[Callable[[], Any], float]:
    """Our jitted update step (:func:`donated_step` of the stage-1 loss, as ``train.jit_train_step`` builds it) on the
    fixed batch ``host``: a callable that runs one step (keeping the new state) and blocks, and
    the seconds of compile + first step."""

    from cf2loc_jax.training import train

    model, state, tx, lr_fn = _state(config)
    one = donated_step(train.stage1_loss_fn(model, config), tx, lr_fn, state, host)
    t0 = time.perf_counter()
    one()
    return one, time.perf_counter() - t0


def training_step_rate(config_file: str = CONFIG_FILE, batch: int = BATCH, steps: int = 3) -> dict:
    """Samples/s of our jitted stage-1 update step of ``configs/CONFIG_FILE`` (steady state)."""
    runtime.tune_allocator()
    config = load_config(batch, config_file=config_file)
    one, first = our_step(config, host_batch(config, batch))
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        one()
        times.append(time.perf_counter() - t)
    return {"config": config_file, "batch": batch, "step_s_median": round(statistics.median(times), 3),
            "samples_per_s": round(batch / statistics.median(times), 2), "compile_and_first_step_s": round(first, 1),
            "steps": steps}


def step_costs(batch: int, overrides: tuple[str, ...] = ()) -> tuple[dict, Callable[[], Any]]:
    """XLA's buffer sizes and FLOPs (module docstring, ``costs``) of the update step with the
    backbone frozen and unfrozen, the loss forward and the backbone forward (compiled, not run);
    and the frozen step as a callable that runs one step on the benchmark batch (keeping the
    new state) and blocks: the program whose costs are reported is the one that is timed."""
    import jax

    from cf2loc_jax.training import train
    from cf2loc_jax.models.stage1 import Stage1Model

    def summary(c: bench1.Compiled) -> dict:
        return dict(c.memory(), gflops=round(c.flops / 1e9, 3), compile_s=round(c.compile_s, 1))

    out: dict[str, Any] = {}
    for name, frozen in (("frozen", True), ("unfrozen", False)):
        config = load_config(batch, overrides, frozen)
        model, state, tx, lr_fn = _state(config)
        host = host_batch(config, batch)
        loss_fn = train.stage1_loss_fn(model, config)
        step = bench1.Compiled(functools.partial(train.train_step, loss_fn=loss_fn, tx=tx, lr_fn=lr_fn),
                               state, host, {})
        out[name] = summary(step)
        if frozen:
            timed, key = step, jax.random.PRNGKey(0)
            out["loss_forward"] = summary(bench1.Compiled(
                lambda s, b: loss_fn(s.params, s.batch_stats, b, key, {})[0], state, host))
            out["backbone_forward"] = summary(bench1.Compiled(
                lambda v, im: model.apply(v, im, method=Stage1Model.backbone_features),
                {"params": state.params}, host["image"]))
    g = {k: out[k]["gflops"] for k in ("frozen", "unfrozen", "loss_forward", "backbone_forward")}
    rest = g["loss_forward"] - g["backbone_forward"]  # the forward of what is trained
    added = g["frozen"] - g["loss_forward"]  # what the frozen step adds to the forward
    out["frozen_backbone"] = {
        "step_minus_forward_gflops": round(added, 3),
        "forward_without_backbone_gflops": round(rest, 3),
        "added_vs_trained_forward": round(added / rest, 3),
        "unfrozen_minus_frozen_gflops": round(g["unfrozen"] - g["frozen"], 3),
        "unfrozen_minus_frozen_vs_backbone_forward": round((g["unfrozen"] - g["frozen"]) / g["backbone_forward"], 3),
        "unfrozen_minus_frozen_temp_mb": round(out["unfrozen"]["temp_size_mb"] - out["frozen"]["temp_size_mb"], 1),
        "no_backward_pass": bool(added <= MAX_BACKWARD_FACTOR * rest),
        "rule": f"frozen step - loss forward <= {MAX_BACKWARD_FACTOR:g} x (loss forward - backbone forward), GFLOP: "
                "the step adds at most a backward pass of the trained part",
    }
    held = {"args": timed.args}

    def one():
        state, logs = jax.block_until_ready(timed.compiled(*held["args"]))
        held["args"] = (state, *held["args"][1:])
        return logs

    return out, one


def bf16_effect(loss_fn, variables: dict, cached: dict) -> dict:
    """What a bf16 store changes in one step: the loss and the gradient from features rounded to
    bfloat16 against float32 (same batch, noise and weights)."""
    import jax
    import ml_dtypes

    from cf2loc_jax.data.feature_cache import FIELDS

    grad = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    key = jax.random.PRNGKey(0)
    rounded = dict(cached, **{FIELDS[1]: cached[FIELDS[1]].astype(ml_dtypes.bfloat16).astype(np.float32)})
    (l32, _), g32 = grad(variables["params"], variables["batch_stats"], cached, key, {})
    (l16, _), g16 = grad(variables["params"], variables["batch_stats"], rounded, key, {})
    flat = lambda g: np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(g)])  # noqa: E731
    a, b = flat(g32), flat(g16)
    return {"loss_rel_diff": float(abs(l16 - l32) / abs(l32)), "grad_rel_diff": float(np.linalg.norm(b - a) / np.linalg.norm(a)),
            "grad_cosine": float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))}


def cache_rows(config, host: dict, batch: int, rounds: int) -> tuple[dict, dict]:
    """The feature cache at ``config``'s size: the cached batch (``host`` with the frozen image path's
    output instead of the photo) and the cache's own rows: build throughput (the frozen path alone,
    photos/s), bytes per photo (fp32, bf16; measured on a written store) and the loader's random
    reads from it (frames/s), with the Structured3D train split projected from the measured size."""
    import tempfile

    import jax

    from cf2loc_jax.data.feature_cache import FIELDS, FeatureStore, StoreWriter
    from cf2loc_jax.training import cache

    from cf2loc_jax.models import experiment
    from cf2loc_jax.training import train
    from cf2loc_jax.training.init import initial_variables

    model = experiment.build_model(config)
    variables, _ = initial_variables(model, config, jax.random.PRNGKey(config.seed))
    path = cache.frozen_path(config, variables=variables)
    # Photos of noise (not the zeros of the timing batch): features with a spread, for the bf16 effect.
    image = jax.device_put(np.random.default_rng(1).normal(size=host["image"].shape).astype(np.float32))
    jax.block_until_ready(path.fn(image))
    times = []
    for _ in range(rounds):
        t = time.perf_counter()
        feats = np.asarray(jax.block_until_ready(path.fn(image)))
        times.append(time.perf_counter() - t)
    cached = {k: v for k, v in host.items() if k != "image"} | {FIELDS[1]: feats}
    rows: dict[str, Any] = {"shape": list(path.shape), "build_photos_per_s": round(batch / statistics.median(times), 2)}
    rows["bf16_effect"] = bf16_effect(train.stage1_loss_fn(model, config), variables, cached)
    rng = np.random.default_rng(0)
    frames = np.tile(feats, (CACHE_FRAMES // batch, *[1] * len(path.shape)))
    for dtype in ("float32", "bfloat16"):
        with tempfile.TemporaryDirectory() as tmp:
            w = StoreWriter(tmp, {"kind": "bench"}, path.shape, dtype, CACHE_FRAMES)
            w.begin("train", CACHE_FRAMES, "bench")
            w.write_shard("train", 0, frames)
            store = FeatureStore.open(tmp)
            reader = store.split("train")
            order = rng.permutation(CACHE_FRAMES)
            t = time.perf_counter()
            for i in order:
                reader[int(i)]
            rate = CACHE_FRAMES / (time.perf_counter() - t)
            per = store.bytes_per_frame()
            rows[dtype] = {"bytes_per_photo": round(per), "reads_per_s": round(rate, 1),
                           "s3d_train_gb": round(per * S3D_TRAIN_FRAMES / 1e9, 1)}
    return cached, rows


def refiner_steps(batch: int) -> dict[str, Any]:
    """Our refiner update step (``configs/REFINER_CONFIG_FILE`` on a random stage 1 of
    ``configs/CONFIG_FILE``, state donated) uncached and from the feature cache (the frozen stage-1
    image tokens), each a callable that runs one step and blocks; and the benchmark batch."""
    import jax
    import jax.numpy as jnp

    from cf2loc_jax.core import configlib
    from cf2loc_jax.data.feature_cache import FIELDS
    from cf2loc_jax.models import experiment
    from cf2loc_jax.training import cache, train
    from cf2loc_jax.training.init import initial_variables

    s1_config = load_config(1)
    s1_model = experiment.build_model(s1_config)
    s1_vars, _ = initial_variables(s1_model, s1_config, jax.random.PRNGKey(0))
    stage1 = (s1_config, s1_model, s1_vars, {"step": 0})
    config = configlib.load(ROOT / "configs" / REFINER_CONFIG_FILE, [f"--config.data.batch_size={batch}"])
    task = train.make_task(config, stage1)
    state, tx = train.create_state(task.model, config, jax.random.PRNGKey(0), STEPS_PER_EPOCH)
    lr_fn = train.lr_schedule(config.optim, STEPS_PER_EPOCH, config.train.epochs, config.train.max_steps)
    host = experiment.example_batch(config, batch)
    host["wh"][:], host["resolution"][:], host["pose"][:], host["candidate"][:] = MAP_PX, RESOLUTION, POSE_PX, POSE_PX
    tokens = np.asarray(cache.frozen_path(config, stage1).fn(jnp.asarray(host["image"])))
    cached = {k: v for k, v in host.items() if k != "image"} | {FIELDS[2]: tokens}
    fns = {name: donated_step(task.loss_fn, tx, lr_fn, state, b, task.frozen)
           for name, b in (("ours", host), ("ours_cached", cached))}
    return {"fns": fns, "host": host}


def official_refiner_step(official, host: dict) -> Callable[[], Any]:
    """The official refiner training step (``PoseLocalRefinerLightning.training_step`` + ``backward``
    + ``clip_grad_norm_`` + ``AdamW.step``, its frozen image-branch copy encoding the photos) on ``host``."""
    t, m = official.torch, official.refiner
    m.train()
    m.log = lambda *a, **k: None  # no Lightning trainer here
    optimizer = m.configure_optimizers()["optimizer"]
    clip = float(official.refiner_config["gradient_clip_val"])
    nchw = lambda x: t.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))  # noqa: E731
    vec = lambda x: t.from_numpy(np.asarray(x, np.float32))  # noqa: E731
    x = {"obs_img": nchw(host["image"]), "local_map": nchw(host["local_map"]), "candidate_pose": vec(host["candidate"]),
         "pose": vec(host["pose"]), "wh": vec(host["wh"]), "target_delta_xy_m": vec(host["target_dxy_m"]),
         "target_delta_theta": vec(host["target_dtheta"]), "score_target": vec(host["score_target"])}
    return lightning_step(t, m, optimizer, x, clip)


def refiner_rows(batch: int, rounds: int, why_not: str | None, threads: int) -> dict:
    """The refiner's step, ours uncached and cached, and the official's, interleaved (``refiner``)."""
    from cf2loc_jax.bench import official_stage2

    ours = refiner_steps(batch)
    fns = dict(ours["fns"])
    with contextlib.ExitStack() as stack:
        if why_not is None:
            official = stack.enter_context(official_stage2.OfficialTwoStage(threads=threads))
            fns["official"] = official_refiner_step(official, ours["host"])
        with bench.OthersCPU() as others:
            times = bench1.interleaved(fns, rounds, "refiner step")
    return dict(step_summary(times, batch, why_not, others.share), config=REFINER_CONFIG_FILE, batch=batch)


def official_step(official, host: dict) -> Callable[[], Any]:
    """The official training step on ``host`` (module docstring): a callable running one."""
    t, m = official.torch, official.model
    m.train()  # the official train() keeps a frozen backbone in eval mode
    optimizer = m.configure_optimizers()["optimizer"]
    clip = float(official.config["gradient_clip_val"])
    ox = official.inputs(host["image"], host["floorplan"], host["wh"])
    batch = (ox["image"], t.from_numpy(np.asarray(host["pose"], np.float32)), None, ox["floorplan"], ox["wh"],
             None, None, None)  # (obs_img, pose, ray, floorplan, wh, local_map, neg_local_map, neg_pose)
    return lightning_step(t, m, optimizer, batch, clip)


def lightning_step(torch, module, optimizer, batch, clip: float) -> Callable[[], Any]:
    """What Lightning runs per step of ``module`` on ``batch``: ``training_step``, ``backward``,
    ``clip_grad_norm_`` of the trained parameters, ``optimizer.step``; a callable running one."""
    trained = [p for p in module.parameters() if p.requires_grad]

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss = module.training_step(batch, 0)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained, clip)
        optimizer.step()
        return loss

    return step


def step_summary(times: dict[str, list[float]], batch: int, why_not: str | None, share: float) -> dict:
    """Per-call medians of interleaved ``ours``, ``ours_cached`` (and ``official``) steps, their
    samples/s and paired ratios."""
    out: dict[str, Any] = {k: bench1._summary(v) for k, v in times.items()}
    out["cached_vs_uncached"] = round(bench1._paired_ratio(times["ours"], times["ours_cached"]), 3)
    out["samples_per_s"] = {k: round(batch / (out[k]["median_ms"] / 1e3), 2) for k in times}
    if why_not is None:
        out["official_vs_ours"] = round(bench1._paired_ratio(times["official"], times["ours"]), 3)
        out["official_vs_cached"] = round(bench1._paired_ratio(times["official"], times["ours_cached"]), 3)
    else:
        out["official"] = f"not measured: {why_not}"
    out["others_cpu_share"] = share
    return out


def worker(quick: bool) -> dict:
    """Timings and costs of :func:`run`, measured in this process."""
    tuned = runtime.tune_allocator()
    import jax

    from cf2loc_jax.bench import official_stage1

    jax.config.update("jax_enable_compilation_cache", False)
    cpus = bench1._cpus()
    batch, overrides, rounds = (QUICK_BATCH, QUICK_OVERRIDES, QUICK_ROUNDS) if quick else (BATCH, (), ROUNDS)
    config = load_config(batch, overrides)
    host = host_batch(config, batch)
    load_start = os.getloadavg()[0]
    costs, ours = step_costs(batch, overrides)
    cached_host, cache_info = cache_rows(config, host, batch, rounds)
    fns = {"ours": ours, "ours_cached": our_step(config, cached_host)[0]}
    why_not = official_stage1.available()
    results: dict[str, Any] = {}
    with contextlib.ExitStack() as stack:
        if why_not is None:
            official = stack.enter_context(official_stage1.Official(threads=len(cpus)))
            fns["official"] = official_step(official, host)
            results["official_trainable_parameters"] = sum(p.numel() for p in official.model.parameters()
                                                           if p.requires_grad)
        with bench.OthersCPU() as others:
            times = bench1.interleaved(fns, rounds, "training step")
    step = step_summary(times, batch, why_not, others.share)
    for dtype in ("float32", "bfloat16"):  # the loader must outrun the cached step
        cache_info[dtype]["reads_vs_cached_step"] = round(cache_info[dtype]["reads_per_s"]
                                                          / step["samples_per_s"]["ours_cached"], 1)
    results["step"] = step
    results["cache"] = cache_info
    if not quick:  # the refiner at the official size (its tiny variant would time nothing of interest)
        results["refiner"] = refiner_rows(REFINER_BATCH, rounds, why_not, len(cpus))
    results["costs"] = costs
    results["settings"] = {"cpus": cpus, "threads": len(cpus), "xla_flags": os.environ.get("XLA_FLAGS", ""),
                           "allocator": "glibc, mmap/trim thresholds 1 GiB" if tuned else "glibc default",
                           "rounds": rounds, "batch": batch, "config": CONFIG_FILE, "overrides": list(overrides),
                           "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]}}
    return results


def run(quick: bool = False) -> dict:
    """The training-step benchmark (module docstring), in a worker process with the tuned settings."""
    import jax

    t0 = time.perf_counter()
    results = bench1._run_worker(["--worker"] + ["--quick"] * quick, "tuned", module="cf2loc_jax.bench.train_step")
    return {
        "area": "train_step",
        "results": results,
        "units": {"median_ms": "ms per step (median of rounds)", "*_mb": "MiB (XLA memory_analysis)",
                  "gflops": "XLA cost_analysis, 1e9 FLOP"},
        "context": {
            "official_size": "configs/s3d.py: frozen random ViT-S 364x644, 256x256 gray map, 8 training "
                             "particles, AdamW + global-norm clip 1.0, batch 8",
            "quick": "tiny ViT stage 1 (QUICK_OVERRIDES), batch 2" if quick else None,
            "dtype": "float32", "backend": jax.default_backend(), "jax": jax.__version__,
            "wall_s": round(time.perf_counter() - t0, 1),
        },
    }


def main(argv: list[str] | None = None) -> None:
    bench1.worker_main(__doc__, "tiny ViT stage 1, batch 2", lambda a: worker(a.quick), run, argv)


if __name__ == "__main__":
    main()
