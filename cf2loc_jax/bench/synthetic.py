"""Synthetic-world throughput: images per second written to disk, PNGs included (issue 2 §5).

Measures ``write_dataset`` end to end (houses, poses, rendering, PNG/text/JSON writing) at
360x640 with one worker and with one worker per core, and at the quickstart image size; plus
median per-image costs of the renderer and the PNG encoder. Target: >= 20 images/s at
360x640 on the 2-core reference machine.
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time

import cv2
import numpy as np

from cf2loc_jax.synthetic.poses import sample_poses
from cf2loc_jax.synthetic.render import Camera, SceneGeometry, ViewConfig, render_view
from cf2loc_jax.synthetic.houses import PRESETS, generate_house
from cf2loc_jax.synthetic.writer import PNG_PARAMS, DatasetSpec, write_dataset

TARGET_IMAGES_PER_S = 20.0
FULL_SIZE = (360, 640)
QUICKSTART_SIZE = (180, 320)


# Rows of the summary table in RESULTS.md: (what, path in this area's results, unit, target).
HEADLINE = (
    ("generator at 360x640, all cores", "full_size_all_cores/images_per_s_median", "images/s", ">= 20"),
    ("generator at the quickstart size", "quickstart_size_all_cores/images_per_s_median", "images/s", ""),
)


def _throughput(size, scenes, views, workers, preset, repeats) -> dict:
    spec = DatasetSpec(scenes=scenes, views_per_scene=views, seed=0, camera=Camera(*size), house=PRESETS[preset])
    rates, cpu_ms = [], []
    root = tempfile.mkdtemp(prefix="cf2loc-bench-synthetic-")
    try:
        for r in range(repeats):
            out = os.path.join(root, f"run{r}")
            t0, c0 = time.perf_counter(), time.process_time()
            write_dataset(out, spec, workers=workers, progress=False)
            rates.append(scenes * views / (time.perf_counter() - t0))
            cpu_ms.append((time.process_time() - c0) * 1e3 / (scenes * views))
            shutil.rmtree(out)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    res = {"images_per_s_median": round(statistics.median(rates), 2), "images_per_s_all": [round(v, 2) for v in rates],
           "image_size": list(size), "scenes": scenes, "views_per_scene": views, "workers": workers,
           "preset": preset, "repeats": repeats, "load_average_1min": round(os.getloadavg()[0], 2)}
    if workers == 1:  # CPU time per image, all included: independent of other load on the machine
        res["cpu_ms_per_image_median"] = round(statistics.median(cpu_ms), 2)
    return res


def _per_image_costs(size, views) -> dict:
    """Median CPU milliseconds per image of rendering and of PNG encoding (one core)."""
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    house = generate_house(rng, PRESETS["default"])
    geo = SceneGeometry(house)
    poses = sample_poses(geo, views, rng)
    vc = ViewConfig()
    render_ms, png_ms = [], []
    for p in poses:
        cond = vc.sample(rng)
        t0 = time.process_time()
        view = render_view(geo, p, Camera(*size), cond)
        t1 = time.process_time()
        cv2.imencode(".png", view.rgb[..., ::-1], PNG_PARAMS)
        t2 = time.process_time()
        render_ms.append((t1 - t0) * 1e3)
        png_ms.append((t2 - t1) * 1e3)
    return {"render_cpu_ms_median": round(statistics.median(render_ms), 2),
            "png_cpu_ms_median": round(statistics.median(png_ms), 2), "image_size": list(size), "views": views}


def run(quick: bool) -> dict:
    cores = os.cpu_count() or 1
    scenes, views, repeats = (2, 8, 1) if quick else (8, 12, 3)  # enough scenes to balance workers
    full_1 = _throughput(FULL_SIZE, scenes, views, 1, "default", repeats)
    full_n = _throughput(FULL_SIZE, scenes, views, cores, "default", repeats) if cores > 1 else full_1
    small = _throughput(QUICKSTART_SIZE, scenes, views, cores, "small", repeats)
    best = full_n["images_per_s_median"]
    return {
        "unit": "images/s written (PNG, maps, poses, depth40, scene.json included)",
        "target_images_per_s_360x640": TARGET_IMAGES_PER_S,
        "meets_target": best >= TARGET_IMAGES_PER_S,
        "full_size_1_worker": full_1,
        "full_size_all_cores": full_n,
        "quickstart_size_all_cores": small,
        "ideal_images_per_s_all_cores_from_cpu_time": round(cores * 1e3 / full_1["cpu_ms_per_image_median"], 2),
        "per_image_costs_360x640": _per_image_costs(FULL_SIZE, 8 if quick else 30),
        "cores": cores,
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
