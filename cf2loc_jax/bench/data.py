"""Input-pipeline throughput: stage-1 and stage-2 samples/s at the official sizes.

Batch 8, 360x640 images, 256x256 floorplans (stage 1) and 256x256 crops (stage 2), on a
dataset the synthetic world (:mod:`cf2loc_jax.synthetic`) writes into a temporary folder in
the S3D layout (PNG photos of 360x640, 0.02 m/px maps). Two worker processes, and the
in-process loader (0 workers) as the baseline of the same run. The first batch (worker
start-up) is timed apart; throughput is samples/s over windows of several batches, median of
the windows. ``training_step`` is what the loader must keep up with: samples/s that one
jitted stage-1 update step of ``configs/s3d.py`` (batch 8, random ViT) consumes on this machine,
measured in a child process after the loader runs; ``loader_vs_training`` is the ratio.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cf2loc_jax import runtime
from cf2loc_jax.data import open_dataset
from cf2loc_jax.data.config import DataConfig
from cf2loc_jax.data.pipeline import BatchLoader
from cf2loc_jax.synthetic.houses import PRESETS
from cf2loc_jax.synthetic.render import Camera
from cf2loc_jax.synthetic.writer import DatasetSpec, write_dataset

BATCH = 8
IMAGE_HW = (360, 640)
MAP_HW = (256, 256)
WORKERS = 2
ROOT = Path(__file__).resolve().parents[2]


# Rows of the summary table in RESULTS.md: (what, path in this area's results, unit, target).
HEADLINE = (
    ("stage-1 loader, batch 8, 360x640, 2 workers", "results/stage1_2_workers/samples_per_s", "samples/s", ""),
    ("official-size training step (s3d.py, batch 8)", "results/training_step/samples_per_s", "samples/s", ""),
    ("loader / training step", "results/loader_vs_training", "x", "well above 1"),
)


def _measure(ds, stage: int, workers: int, windows: int, per_window: int) -> dict:
    """Steady-state throughput: samples/s over ``windows`` runs of ``per_window`` batches after
    the first batch; the median window is quoted (single gaps mislead with prefetching)."""
    cfg = DataConfig(batch_size=BATCH, image_size=IMAGE_HW, floorplan_size=MAP_HW, num_workers=workers)
    rates = []
    with BatchLoader(ds, cfg, stage) as loader:
        t0 = time.perf_counter()
        next(loader)
        first = time.perf_counter() - t0
        for _ in range(windows):
            t = time.perf_counter()
            for _ in range(per_window):
                next(loader)
            rates.append(BATCH * per_window / (time.perf_counter() - t))
    return {"samples_per_s": round(statistics.median(rates), 1), "min_samples_per_s": round(min(rates), 1),
            "max_samples_per_s": round(max(rates), 1), "windows": windows, "batches_per_window": per_window,
            "first_batch_s": round(first, 2)}


def training_step_rate(config_file: str = "s3d.py", batch: int = BATCH, steps: int = 3) -> dict:
    """Samples/s of the jitted stage-1 update step of ``configs/CONFIG_FILE`` (steady state)."""
    import jax

    from cf2loc_jax import configlib, experiment, sharding, train

    runtime.tune_allocator()
    config = configlib.load(ROOT / "configs" / config_file,
                            [f"--config.data.batch_size={batch}", "--config.model.dav2_checkpoint="])
    model, mesh = experiment.build_model(config), sharding.make_mesh(1)
    state, tx = train.create_state(model, config, jax.random.PRNGKey(0), 1000)
    lr_fn = train.lr_schedule(config.optim, 1000, config.train.epochs, config.train.max_steps)
    state = sharding.put_replicated(state, mesh)
    step = train.jit_train_step(model, tx, config, lr_fn, mesh, state)
    host = experiment.example_batch(config, batch)
    host["wh"][:], host["resolution"][:], host["pose"][:] = 256, 0.02, 100  # a pose inside a 256 px map
    device_batch = sharding.put_batch(host, mesh)
    t0 = time.perf_counter()
    state, logs = step(state, device_batch)
    jax.block_until_ready(logs)
    first = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        state, logs = step(state, device_batch)
        jax.block_until_ready(logs)
        times.append(time.perf_counter() - t)
    return {"config": config_file, "batch": batch, "step_s_median": round(statistics.median(times), 3),
            "samples_per_s": round(batch / statistics.median(times), 2), "compile_and_first_step_s": round(first, 1),
            "steps": steps}


def training_step_memory(config_file: str = "s3d.py", batch: int = BATCH) -> dict:
    """XLA's buffer sizes and FLOP count of the stage-1 update step of ``configs/CONFIG_FILE``
    (compiled, not run), with the ViT frozen (the default) and, for comparison, trained.

    A frozen backbone keeps no activations for a backward pass and costs none: its temporaries
    and FLOPs must stay near the forward pass's (``vit_forward``), well below the trained ViT's."""
    import functools

    import jax

    from cf2loc_jax import configlib, experiment, train
    from cf2loc_jax.bench.stage1 import Compiled

    out = {"config": config_file, "batch": batch}
    for name, frozen in (("frozen_vit", True), ("trained_vit", False)):
        config = configlib.load(ROOT / "configs" / config_file, [
            f"--config.data.batch_size={batch}", "--config.model.dav2_checkpoint=",
            f"--config.model.freeze_image_backbone={frozen}"])
        model = experiment.build_model(config)
        state, tx = train.create_state(model, config, jax.random.PRNGKey(0), 1000)
        lr_fn = train.lr_schedule(config.optim, 1000, config.train.epochs, config.train.max_steps)
        host = experiment.example_batch(config, batch)
        step = functools.partial(train.train_step, loss_fn=train.stage1_loss_fn(model, config), tx=tx, lr_fn=lr_fn)
        c = Compiled(step, state, host, {})
        out[name] = dict(c.memory(), gflops=round(c.flops / 1e9, 1), compile_s=round(c.compile_s, 1))
        if frozen:
            vit = Compiled(lambda v, im: model.apply(v, im, method=type(model).backbone_features),
                           {"params": state.params}, host["image"])
            out["vit_forward"] = dict(vit.memory(), gflops=round(vit.flops / 1e9, 1))
    return out


def _training_step_in_child(steps: int) -> dict:
    """:func:`training_step_rate` in a fresh process: the tuned XLA flags apply only before JAX starts."""
    code = f"import json; from cf2loc_jax.bench import data; print(json.dumps(data.training_step_rate(steps={steps})))"
    env = dict(os.environ, XLA_FLAGS=runtime.merge_xla_flags(os.environ.get("XLA_FLAGS", "")))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(quick: bool) -> dict:
    scenes, frames, windows, per_window = (2, 24, 3, 4) if quick else (4, 48, 5, 8)
    with tempfile.TemporaryDirectory(prefix="cf2loc-bench-data-") as tmp:
        root = os.path.join(tmp, "s3d")
        t0 = time.perf_counter()
        spec = DatasetSpec(scenes=scenes, views_per_scene=frames, seed=0, camera=Camera(*IMAGE_HW),
                           house=PRESETS["default"], val_fraction=0.0, test_fraction=0.0)
        write_dataset(root, spec, progress=False)
        written_s = time.perf_counter() - t0
        ds = open_dataset(root, "s3d", "train")
        map_px = [list(ds.maps(i, "gray").shape) for i in range(len(ds.scenes))]
        results = {
            f"stage1_{WORKERS}_workers": _measure(ds, 1, WORKERS, windows, per_window),
            "stage1_in_process": _measure(ds, 1, 0, windows, per_window),
            f"stage2_{WORKERS}_workers": _measure(ds, 2, WORKERS, windows, per_window),
        }
    training = _training_step_in_child(1 if quick else 3)
    results["training_step"] = training
    if not quick:  # two official-size compiles (~2 minutes): the frozen ViT keeps no backward
        results["training_step_memory"] = training_step_memory()
    results["loader_vs_training"] = round(results[f"stage1_{WORKERS}_workers"]["samples_per_s"] / training["samples_per_s"], 1)
    return {
        "results": results,
        "units": {"samples_per_s": "samples/s (median over windows)", "first_batch_s": "s (includes worker start-up)"},
        "context": {"batch": BATCH, "image_hw": list(IMAGE_HW), "floorplan_hw": list(MAP_HW),
                    "refiner_crop": "5 m -> 256x256", "workers": WORKERS, "frames": scenes * frames,
                    "map_hw_px": map_px, "images": "synthetic world, PNG 360x640",
                    "augmentation": "rot90 p=0.5 (train split)", "dataset_write_s": round(written_s, 1),
                    "cpu_count": os.cpu_count()},
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
