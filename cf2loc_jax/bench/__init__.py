"""Benchmarks: one module per area, each with ``run(quick: bool) -> dict``.

``python -m cf2loc_jax.bench`` (what ``bin/bench`` runs) executes them and writes
``benchmarks/results.json`` and a readable ``benchmarks/RESULTS.md`` with the machine's
description. Targets live here, never in tests.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from typing import Callable

AREAS = ("synthetic", "data", "kde", "stage1", "stage2", "throughput", "train_step", "compile")


def machine() -> dict:
    """What the numbers were measured on."""
    import jax

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            names = [l.split(":", 1)[1].strip() for l in f if l.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    mem_gib = None
    try:
        mem_gib = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError):
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": mem_gib,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
    }


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> dict:
    """Median/min wall time in ms of ``fn()`` (which must block until its result is ready)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "repeats": repeats}
