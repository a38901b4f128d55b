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
MAX_BACKWARD_FACTOR = 3.0  # a backward pass costs about 2x its forward in FLOPs (+ the optimizer)

HEADLINE = (
    ("training step, ours (s3d.py, batch 8)", "results/step/ours/median_ms", "ms", ""),
    ("training step, official Lightning", "results/step/official/median_ms", "ms", ""),
    ("official / ours, training step", "results/step/official_vs_ours", "x", ""),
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


def our_step(config, host: dict) -> tuple[Callable[[], Any], float]:
    """Our jitted update step (:func:`cf2loc_jax.training.train.jit_train_step`, state donated) on the
    fixed batch ``host``: a callable that runs one step (keeping the new state) and blocks, and
    the seconds of compile + first step."""
    import jax

    from cf2loc_jax.core import sharding
    from cf2loc_jax.training import train

    model, state, tx, lr_fn = _state(config)
    mesh = sharding.make_mesh(1)
    held = {"state": sharding.put_replicated(state, mesh)}
    step = train.jit_train_step(model, tx, config, lr_fn, mesh, held["state"])
    device_batch = sharding.put_batch(host, mesh)

    def one():
        held["state"], logs = step(held["state"], device_batch)
        return jax.block_until_ready(logs)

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


def official_step(official, host: dict) -> Callable[[], Any]:
    """The official training step on ``host`` (module docstring): a callable running one."""
    t, m = official.torch, official.model
    m.train()  # the official train() keeps a frozen backbone in eval mode
    optimizer = m.configure_optimizers()["optimizer"]
    clip = float(official.config["gradient_clip_val"])
    ox = official.inputs(host["image"], host["floorplan"], host["wh"])
    batch = (ox["image"], t.from_numpy(np.asarray(host["pose"], np.float32)), None, ox["floorplan"], ox["wh"],
             None, None, None)  # (obs_img, pose, ray, floorplan, wh, local_map, neg_local_map, neg_pose)
    trained = [p for p in m.parameters() if p.requires_grad]

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss = m.training_step(batch, 0)
        loss.backward()
        t.nn.utils.clip_grad_norm_(trained, clip)
        optimizer.step()
        return loss

    return step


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
    fns = {"ours": ours}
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
    step = {k: bench1._summary(v) for k, v in times.items()}
    if why_not is None:
        step["official_vs_ours"] = round(bench1._paired_ratio(times["official"], times["ours"]), 3)
        step["samples_per_s"] = {k: round(batch / (step[k]["median_ms"] / 1e3), 2) for k in ("ours", "official")}
    else:
        step["official"] = f"not measured: {why_not}"
    step["others_cpu_share"] = others.share
    results["step"] = step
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
