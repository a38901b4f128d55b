"""Benchmarks: one module per area, each with ``run(quick: bool) -> dict``.

``python -m cf2loc_jax.bench`` (what ``bin/bench`` runs) executes them and writes
``benchmarks/results.json`` and a readable ``benchmarks/RESULTS.md`` with the machine's
description. Targets live here, never in tests.
"""

from __future__ import annotations

import os
import platform
import resource
import statistics
import time
from typing import Callable

AREAS = ("synthetic", "data", "kde", "stage1", "stage2", "tracking", "throughput", "train_step", "compile")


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


def _machine_busy_s() -> float | None:
    """CPU seconds all cores have been busy since boot (``/proc/stat``; None where there is none)."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s() -> float:
    """CPU seconds of this process and of its waited-for children."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


class OthersCPU:
    """``with OthersCPU() as o: ...`` -> ``o.share``: the CPU time other processes used during
    the block, as a share of all cores' time (0 = the machine was ours, 0.5 on 2 cores = another
    process took a full core). Load averages lag by a minute; this does not. None without ``/proc/stat``."""

    share: float | None = None

    def __enter__(self) -> "OthersCPU":
        self._t, self._busy, self._own = time.perf_counter(), _machine_busy_s(), _own_cpu_s()
        return self

    def __exit__(self, *exc) -> None:
        busy = _machine_busy_s()
        if busy is None or self._busy is None:
            return
        wall = time.perf_counter() - self._t
        others = (busy - self._busy) - (_own_cpu_s() - self._own)
        self.share = round(max(0.0, others) / (wall * (os.cpu_count() or 1)), 3)
