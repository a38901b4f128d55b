"""Input-pipeline throughput: stage-1 and stage-2 samples/s at the official sizes.

Batch 8, 360x640 images, 256x256 floorplans (stage 1) and 256x256 crops (stage 2), on a
dataset the synthetic world (:mod:`cf2loc_jax.synthetic`) writes into a temporary folder in
the S3D layout (PNG photos of 360x640, 0.02 m/px maps). Two worker processes, and the
in-process loader (0 workers) as the baseline of the same run. The first batch (worker
start-up) is timed apart; throughput is samples/s over windows of several batches, median of
the windows. ``training_step`` is what the loader must keep up with: samples/s that one
jitted stage-1 update step of ``configs/s3d.py`` (batch 8, random ViT) consumes on this machine
(:func:`cf2loc_jax.bench.train_step.training_step_rate`), measured in a child process after the
loader runs; ``loader_vs_training`` is the ratio. The step against the official one, and what
its frozen ViT costs, are the ``train_step`` area.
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

from cf2loc_jax.core import runtime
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


def _training_step_in_child(steps: int) -> dict:
    """:func:`training_step_rate` in a fresh process: the tuned XLA flags apply only before JAX starts."""
    code = ("import json; from cf2loc_jax.bench import train_step; "
            f"print(json.dumps(train_step.training_step_rate(steps={steps})))")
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
