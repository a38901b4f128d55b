"""Time to first result of ``python -m cf2loc_jax.localize``, from a cold and from a warm compilation cache.

For each size a two-stage run directory with random weights is written into a temporary
folder (``config.json`` + ``checkpoints/best/0``, the stage-1 run nested in ``stage1/``, as
``convert`` writes one), with a random photo and a gray floorplan PNG. Then the CLI runs twice
as a subprocess with ``CF2LOC_XLA_CACHE`` pointing at a fresh, empty folder: ``cold`` (nothing
cached: every program compiles, and those over ``runtime.MIN_COMPILE_SECONDS`` are written to
the cache) and ``warm`` (the same command again, reading the cache). Each run reports:

- ``wall_s``: the subprocess end to end (start-up, imports, checkpoint restore, compiles, the
  query, the PNG), timed from outside;
- ``xla_compile_s``, ``lowering_s``, ``tracing_s``: sums over all programs of what JAX logs
  with ``JAX_LOG_COMPILES=1`` ("Finished XLA compilation of ...", "jaxpr to MLIR module
  conversion", "tracing"); on a cache hit "XLA compilation" is the cache read;
  ``programs``, ``cache_hits``, ``largest_compile`` (name and seconds);
- ``pose``: the final pose printed, which must be the same in both runs;
- ``others_cpu_share``: the CPU time other processes took meanwhile (:class:`cf2loc_jax.bench.OthersCPU`).

``import_s``: ``python -c "import cf2loc_jax.localize"`` (the floor under both).

Sizes: ``synthetic`` (``configs/synthetic_cnn.py`` + ``synthetic_refiner.py``: CNN, 60x112 photo,
64x64 map, 96 px crops; what ``bin/quickstart`` trains; the photo file is 120x224) and, without
``--quick``, ``official`` (the S3D defaults: random ViT-S at 364x644, 256x256 map, 256 px
crops; the photo file is 360x640). The floorplan file is 512x512 px at 0.02 m/px (a walled
10.24 m square with an inner wall) for both.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cf2loc_jax import bench
from cf2loc_jax.bench import stage1 as bench1
from cf2loc_jax.bench import stage2 as bench2
from cf2loc_jax.bench import throughput

ROOT = Path(__file__).resolve().parents[2]
MAP_PX = 512
RESOLUTION = 0.02
WALL_PX = 6
PHOTO_HW = {"synthetic": (120, 224), "official": (360, 640)}
QUICK_SIZES = ("synthetic",)
SIZES = ("synthetic", "official")
SEED = 0
LOG = {  # what JAX logs with JAX_LOG_COMPILES=1 -> our field
    "xla_compile_s": re.compile(r"Finished XLA compilation of (\S+) in ([0-9.eE+-]+) sec"),
    "lowering_s": re.compile(r"Finished jaxpr to MLIR module conversion (\S+) in ([0-9.eE+-]+) sec"),
    "tracing_s": re.compile(r"Finished tracing (\S+) for jit in ([0-9.eE+-]+) sec"),
}
CACHE_HIT = "Persistent compilation cache hit"

HEADLINE = (
    ("localize, synthetic size, cold cache", "results/synthetic/cold/wall_s", "s", ""),
    ("localize, synthetic size, warm cache", "results/synthetic/warm/wall_s", "s", ""),
    ("localize, official size, cold cache", "results/official/cold/wall_s", "s", ""),
    ("localize, official size, warm cache", "results/official/warm/wall_s", "s", ""),
    ("of which XLA compilation, official, cold", "results/official/cold/xla_compile_s", "s", ""),
    ("of which XLA compilation, official, warm", "results/official/warm/xla_compile_s", "s", ""),
    ("other processes' CPU share, official, cold", "results/official/cold/others_cpu_share", "", "0 = machine idle"),
)


def floorplan_picture() -> np.ndarray:
    """A gray map ``[MAP_PX, MAP_PX]``: 255 free, 0 wall (the border and a wall across half)."""
    m = np.full((MAP_PX, MAP_PX), 255, np.uint8)
    m[:WALL_PX], m[-WALL_PX:], m[:, :WALL_PX], m[:, -WALL_PX:] = 0, 0, 0, 0
    m[MAP_PX // 2 - WALL_PX // 2: MAP_PX // 2 + WALL_PX // 2, : MAP_PX // 2] = 0
    return m


def write_query(folder: Path, size: str) -> list[str]:
    """Write a random-weight two-stage run, a photo and a floorplan into ``folder``; the
    ``localize`` arguments for them."""
    from cf2loc_jax.evaluation import viz
    from cf2loc_jax.models import experiment
    from cf2loc_jax.weights import convert

    s1, rc = throughput.config_dicts(size)
    rc.stage1_run = convert.STAGE1_SUBDIR
    for f in ("image_size", "image_mean", "image_std", "pad_to_multiple"):  # as convert does
        rc.data[f] = s1.data[f]
    v1, vr = bench2._variables(None, s1, experiment.model_config(rc), bench1.query_inputs(s1))
    meta = {"source": "random weights (cf2loc_jax.bench.compile)"}
    run = folder / "run"
    convert.write_run_dir(str(run), rc, vr, dict(meta, stage=2),
                          nested={convert.STAGE1_SUBDIR: (s1, v1, dict(meta, stage=1))})
    rng = np.random.default_rng(SEED)
    viz.write_png(folder / "photo.png", rng.integers(0, 256, (*PHOTO_HW[size], 3), dtype=np.uint8))
    gray = floorplan_picture()
    viz.write_png(folder / "map.png", np.repeat(gray[..., None], 3, axis=-1))
    return [str(folder / "photo.png"), str(folder / "map.png"), "--checkpoint", str(run),
            "--resolution", str(RESOLUTION), "--out", str(folder / "localized.png")]


def parse_log(stderr: str) -> dict:
    """Sums, counts and the largest compile from JAX's compile log lines (module docstring)."""
    out: dict[str, Any] = {}
    for field, pattern in LOG.items():
        found = [(name, float(s)) for name, s in pattern.findall(stderr)]
        out[field] = round(sum(s for _, s in found), 2)
        if field == "xla_compile_s":
            out["programs"] = len(found)
            name, secs = max(found, key=lambda f: f[1], default=("", 0.0))
            out["largest_compile"] = {"program": name, "s": round(secs, 2)}
    out["cache_hits"] = stderr.count(CACHE_HIT)
    return out


def localize_once(args: list[str], cache: Path) -> dict:
    """One ``python -m cf2loc_jax.localize ARGS`` with the cache folder ``cache``, timed."""
    env = dict(os.environ, CF2LOC_XLA_CACHE=str(cache), JAX_LOG_COMPILES="1")
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    with bench.OthersCPU() as others:
        r = subprocess.run([sys.executable, "-m", "cf2loc_jax.localize", *args], cwd=ROOT, env=env,
                           capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"localize failed ({r.returncode}): {r.stderr[-2000:]}")
    pose = json.loads(r.stdout)["pose"]
    return dict(wall_s=round(wall, 2), **parse_log(r.stderr), pose=[pose["x_px"], pose["y_px"], pose["theta_rad"]],
                cache_files=sum(1 for _ in cache.iterdir()), load_average_1min_start=round(load, 2),
                others_cpu_share=others.share)


def import_seconds() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import cf2loc_jax.localize"], cwd=ROOT, check=True)
    return round(time.perf_counter() - t0, 2)


def run(quick: bool = False) -> dict:
    """Cold and warm ``localize`` at each size (module docstring)."""
    t0 = time.perf_counter()
    results: dict[str, Any] = {"import_s": import_seconds()}
    for size in QUICK_SIZES if quick else SIZES:
        with tempfile.TemporaryDirectory(prefix=f"cf2loc_bench_compile_{size}_") as tmp:
            folder = Path(tmp)
            t = time.perf_counter()
            args = write_query(folder, size)
            written = time.perf_counter() - t
            cache = folder / "xla_cache"
            cache.mkdir()
            cold = localize_once(args, cache)
            warm = localize_once(args, cache)
        results[size] = {"cold": cold, "warm": warm, "same_pose": cold["pose"] == warm["pose"],
                         "warm_vs_cold": round(warm["wall_s"] / cold["wall_s"], 3),
                         "run_written_s": round(written, 1)}
    return {
        "area": "compile",
        "results": results,
        "context": {"synthetic": "configs/synthetic_cnn.py + synthetic_refiner.py, photo file 120x224",
                    "official": "S3D defaults, random ViT-S, photo file 360x640" if not quick else None,
                    "floorplan": f"{MAP_PX}x{MAP_PX} px at {RESOLUTION} m/px", "cpus": bench1._cpus(),
                    "wall_s": round(time.perf_counter() - t0, 1)},
    }


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv[1:]), indent=2, sort_keys=True))
