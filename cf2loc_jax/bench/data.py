"""Input-pipeline throughput: stage-1 and stage-2 samples/s at the official sizes.

Batch 8, 360x640 images, 256x256 floorplans (stage 1) and 256x256 crops (stage 2), on an S3D
layout dataset written into a temporary folder: PNG photos of 360x640 (smooth colour fields
with noise, so they compress and decode like renders) and 0.02 m/px maps of a 16 m x 8 m
two-room plan (801x401 px, an S3D-sized map). Two worker processes, and the in-process loader
(0 workers) as the baseline of the same run. The first batch (worker start-up) is timed apart;
throughput is samples/s over windows of several batches, median of the windows.
"""

from __future__ import annotations

import math
import os
import statistics
import tempfile
import time

import numpy as np
from PIL import Image

from cf2loc_jax import floorplan as F
from cf2loc_jax import rays
from cf2loc_jax.data import open_dataset
from cf2loc_jax.data.config import DataConfig
from cf2loc_jax.data.pipeline import BatchLoader
from cf2loc_jax.data.writer import write_scene, write_split

BATCH = 8
IMAGE_HW = (360, 640)
MAP_HW = (256, 256)
WORKERS = 2


def _plan() -> F.Floorplan:
    r1 = np.array([[0.51, 0.51], [8.51, 0.51], [8.51, 7.51], [0.51, 7.51]])
    r2 = np.array([[8.63, 0.51], [15.51, 0.51], [15.51, 7.51], [8.63, 7.51]])
    edges = lambda r: [[r[i], r[(i + 1) % 4]] for i in range(4)]  # noqa: E731
    fp = F.Floorplan.fit(edges(r1) + edges(r2), [r1, r2], wall_thickness=0.12,
                         doors=[[[8.57, 3.01], [8.57, 3.91]]], windows=[[[2.01, 0.45], [4.01, 0.45]]])
    return fp.with_door_gaps()


def _photo(rng: np.random.Generator) -> np.ndarray:
    coarse = rng.integers(0, 256, (9, 16, 3), dtype=np.uint8)
    smooth = np.asarray(Image.fromarray(coarse).resize(IMAGE_HW[::-1], Image.Resampling.BICUBIC), dtype=np.int16)
    return np.clip(smooth + rng.integers(-6, 7, smooth.shape), 0, 255).astype(np.uint8)


def write_dataset(root: str, scenes: int, frames: int, seed: int = 0) -> None:
    """An S3D-layout dataset of ``scenes`` x ``frames`` views into ``root`` (train split)."""
    rng = np.random.default_rng(seed)
    fp = _plan()
    gray, semantic = F.render_gray(fp), F.render_semantic(fp)
    free = np.argwhere(F.free_mask(fp))
    names = [f"scene_{i:05d}" for i in range(scenes)]
    for name in names:
        rc = free[rng.choice(len(free), frames, replace=False)]
        poses = np.stack([rc[:, 1] + 0.5, rc[:, 0] + 0.5, rng.uniform(0, 2 * math.pi, frames)], 1)
        write_scene(root, name, "s3d", [_photo(rng) for _ in range(frames)], poses,
                    rays.depth_columns(gray, poses, fp.resolution), gray, semantic=semantic)
    write_split(root, {"train": names, "val": [], "test": []})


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


def run(quick: bool) -> dict:
    scenes, frames, windows, per_window = (2, 24, 3, 4) if quick else (4, 48, 5, 8)
    plan = _plan()
    with tempfile.TemporaryDirectory(prefix="cf2loc-bench-data-") as root:
        t0 = time.perf_counter()
        write_dataset(root, scenes, frames)
        written_s = time.perf_counter() - t0
        ds = open_dataset(root, "s3d", "train")
        results = {
            f"stage1_{WORKERS}_workers": _measure(ds, 1, WORKERS, windows, per_window),
            "stage1_in_process": _measure(ds, 1, 0, windows, per_window),
            f"stage2_{WORKERS}_workers": _measure(ds, 2, WORKERS, windows, per_window),
        }
    return {
        "results": results,
        "units": {"samples_per_s": "samples/s (median over windows)", "first_batch_s": "s (includes worker start-up)"},
        "context": {"batch": BATCH, "image_hw": list(IMAGE_HW), "floorplan_hw": list(MAP_HW),
                    "refiner_crop": "5 m -> 256x256", "workers": WORKERS, "frames": scenes * frames,
                    "map_hw_px": [plan.height_px, plan.width_px],
                    "images": "PNG 360x640", "augmentation": "rot90 p=0.5 (train split)",
                    "dataset_write_s": round(written_s, 1), "cpu_count": os.cpu_count()},
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2))
