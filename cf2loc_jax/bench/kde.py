"""Latency of mode selection on one query's particles: the official top-k pick and mean-shift.

``run(quick)`` jits both :func:`cf2loc_jax.models.kde.select_modes` methods at the paper's size
(64 particles, bandwidths 0.75 m / 20°) and reports the median wall time of a call, plus the
first call's compile time. ``python -m cf2loc_jax.bench.kde [--quick]`` prints the JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from cf2loc_jax.models import kde

NUM_PARTICLES = 64
RESOLUTION = 0.02  # m/px (S3D)


# Rows of the summary table in RESULTS.md: (what, path in this area's results, unit, target).
HEADLINE = (
    ("top-k pick, 64 particles", "results/top_k_batch1_median_ms", "ms", ""),
    ("mean-shift + NMS, 64 particles", "results/mean_shift_batch1_median_ms", "ms", ""),
)


def _particles(batch: int, seed: int = 0) -> np.ndarray:
    """Three clusters plus uniform outliers on a 10 m x 10 m map: a typical stage-1 output."""
    rng = np.random.default_rng(seed)
    centres = np.array([[120.0, 200.0, 0.1], [380.0, 120.0, 2.0], [250.0, 400.0, 4.5]])
    which = rng.integers(0, len(centres), (batch, NUM_PARTICLES))
    poses = centres[which] + rng.normal(0.0, 1.0, (batch, NUM_PARTICLES, 3)) * [10.0, 10.0, 0.1]
    outliers = rng.random((batch, NUM_PARTICLES)) < 0.15
    poses[outliers] = rng.uniform(0.0, 1.0, (outliers.sum(), 3)) * [500.0, 500.0, 2 * np.pi]
    poses[..., 2] = np.mod(poses[..., 2], 2 * np.pi)
    return poses.astype(np.float32)


def _time(fn, arg, repeats: int) -> tuple[float, float]:
    """(first-call seconds including compilation, median milliseconds of later calls)."""
    start = time.perf_counter()
    jax.block_until_ready(fn(arg))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(arg))
        times.append(time.perf_counter() - start)
    return compile_s, float(np.median(times)) * 1e3


def run(quick: bool = False) -> dict:
    """Median latency (ms) and compile time (s) of both mode-selection methods."""
    repeats = 30 if quick else 300
    results: dict[str, float] = {}
    for batch in (1, 8):
        poses = jax.device_put(_particles(batch))
        for method in kde.MODE_METHODS:
            fn = jax.jit(lambda p, m=method: kde.select_modes(p, RESOLUTION, method=m, k=kde.NUM_MODES))
            compile_s, median_ms = _time(fn, poses, repeats)
            results[f"{method}_batch{batch}_median_ms"] = round(median_ms, 4)
            results[f"{method}_batch{batch}_first_call_s"] = round(compile_s, 3)
    return {
        "area": "kde",
        "results": results,
        "context": {
            "particles": NUM_PARTICLES,
            "k": kde.NUM_MODES,
            "mean_shift_iters": kde.MEAN_SHIFT_ITERS,
            "sigma_m": kde.SIGMA_M,
            "sigma_deg": kde.SIGMA_DEG,
            "repeats": repeats,
            "backend": jax.default_backend(),
            "device": str(jax.devices()[0].device_kind),
            "jax": jax.__version__,
            "dtype": "float32",
        },
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    print(json.dumps(run(parser.parse_args().quick), indent=2))
