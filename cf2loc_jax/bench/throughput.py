"""Batched throughput of the whole coarse-to-fine query, ours against the official two-stage path.

``run(quick)`` runs one fresh worker process per side and batch size (``python -m
cf2loc_jax.bench.throughput --worker ours|official --batch B``, the tuned settings of
:mod:`cf2loc_jax.bench.stage1`), so that each batch's peak resident memory is its own;
``python -m cf2loc_jax.bench.throughput [--quick]`` prints the same JSON.

The query is that of :mod:`cf2loc_jax.bench.stage2` at the official size (ViT-S 364x644, 256x256
gray map, 64 particles, 10 DDIM steps, top-k KDE, K = 1 refined candidate, 5 m crop -> 256x256,
full map 512x512 px), fp32, random weights, for a batch of B queries (the same photo and map,
one key per query):

- ``ours``: :func:`cf2loc_jax.localization.inference.localize_two_stage` jitted for batch B, at B = 1, 2, 4,
  8, 16, 32; ``peak``: the batch with the most queries/s.
- ``official``: :meth:`cf2loc_jax.bench.official_stage2.OfficialTwoStage.batched_query` (its
  eval loop's functions, batched where they take a batch) at B = 1, 8, 32;
  ``ours_vs_official``: ours / official queries/s at the same B.

Each entry: median (and min) ms per call of B queries after ``warmup`` untimed calls (one, none
at B >= 16 where a call takes 15-40 s, so that the piece stays near 6 minutes), ``queries_per_s``
= B / median, the worker's 1-minute load average at its start, ``others_cpu_share`` (the
CPU time other processes took while it was timed, :class:`cf2loc_jax.bench.OthersCPU`: well
above 0 means the numbers were measured on a shared machine), and memory: ``peak_rss_mb``
(``ru_maxrss`` of the worker at the end: Python, the libraries (JAX's CPU client in both), the
weights and the query),
``peak_rss_mb_before_query`` (the same before the query: ours before compiling it, the
official one before its first call) and their difference ``query_rss_mb`` (ours: including
the compiler's own peak, ``peak_rss_mb_after_compile``); for ours also XLA's buffer sizes of
the compiled program (``memory_analysis``: arguments = weights + inputs, temporaries). PyTorch's CPU allocator keeps
no statistics, so the resident set is what both sides report alike. Workers run one after
another (ours and official alternate by batch size), not interleaved call by call: ratios
are of medians and carry the machine's drift between workers (load averages in each entry).

``--quick``: ``configs/synthetic_cnn.py`` + ``configs/synthetic_refiner.py`` (CNN, 60x112 photo,
64x64 map) at B = 1 and 2; the official side (when available) runs its own architecture on
those inputs.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from cf2loc_jax import bench
from cf2loc_jax.core import runtime
from cf2loc_jax.bench import stage1 as bench1
from cf2loc_jax.bench import stage2 as bench2

ROOT = Path(__file__).resolve().parents[2]
SIZES = ("official", "synthetic")
BATCHES = (1, 2, 4, 8, 16, 32)
OFFICIAL_BATCHES = (1, 8, 32)
QUICK_BATCHES = (1, 2)
REPEATS = {1: 5, 2: 5, 4: 5, 8: 3, 16: 2, 32: 2}  # timed calls
WARMUPS = {16: 0, 32: 0}  # untimed calls before them (default 1): a call at B >= 16 takes 15-40 s
QUICK_REPEATS = 2
SIDES = ("ours", "official")

HEADLINE = (
    ("queries/s, ours, batch 1", "results/ours/1/queries_per_s", "q/s", ""),
    ("queries/s, official, batch 1", "results/official/1/queries_per_s", "q/s", ""),
    ("queries/s, ours, batch 8", "results/ours/8/queries_per_s", "q/s", ""),
    ("queries/s, official, batch 8", "results/official/8/queries_per_s", "q/s", ""),
    ("queries/s, ours, batch 32", "results/ours/32/queries_per_s", "q/s", ""),
    ("queries/s, official, batch 32", "results/official/32/queries_per_s", "q/s", ""),
    ("ours / official queries/s, batch 8", "results/ours_vs_official/8", "x", ""),
    ("ours / official queries/s, batch 32", "results/ours_vs_official/32", "x", ""),
    ("batch of ours' peak queries/s", "results/peak/batch", "", ""),
    ("ours' peak queries/s", "results/peak/queries_per_s", "q/s", ""),
    ("peak RSS, ours, batch 32", "results/ours/32/peak_rss_mb", "MB", ""),
    ("peak RSS, official, batch 32", "results/official/32/peak_rss_mb", "MB", ""),
    ("other processes' CPU share, ours batch 32", "results/ours/32/others_cpu_share", "", "0 = machine idle"),
    ("other processes' CPU share, official batch 32", "results/official/32/others_cpu_share", "", "0 = machine idle"),
)


def config_dicts(size: str):
    """``(stage-1 config, refiner config)`` (ConfigDicts) of ``size``: ``official`` (the S3D
    defaults, random ViT) or ``synthetic`` (``configs/synthetic_cnn.py`` and ``synthetic_refiner.py``)."""
    from cf2loc_jax.core import configlib
    from cf2loc_jax.models import experiment

    if size == "official":
        return experiment.stage1_base(), experiment.refiner_base()
    return (configlib.load(ROOT / "configs" / "synthetic_cnn.py"), configlib.load(ROOT / "configs" / "synthetic_refiner.py"))


def typed_configs(size: str):
    """``(stage-1 config, RefinerConfig, SamplerConfig)`` of ``size`` (:func:`config_dicts`)."""
    from cf2loc_jax.localization import inference
    from cf2loc_jax.models import experiment

    s1, r = config_dicts(size)
    return s1, experiment.model_config(r), inference.SamplerConfig.from_config(s1)


def batch_inputs(config, batch: int) -> dict:
    """``bench.stage1.query_inputs`` repeated ``batch`` times, one key per query, and the full map."""
    from cf2loc_jax.localization import inference

    one = bench1.query_inputs(config)
    x = {k: np.repeat(one[k], batch, axis=0) for k in ("image", "floorplan", "wh", "resolution")}
    x["keys"] = inference.query_keys(bench1.SEED, np.arange(batch))
    x["full_map"] = bench2.full_map(x["floorplan"])
    return x


def _timed(query, batch: int, repeats: int) -> dict:
    """:func:`cf2loc_jax.bench.median_time` of ``query`` and the other processes' CPU share meanwhile."""
    warmup = WARMUPS.get(batch, 1)
    with bench.OthersCPU() as others:
        timing = bench.median_time(query, repeats, warmup)
    return dict(timing, warmup=warmup, others_cpu_share=others.share)


def _entry(batch: int, timing: dict, rss_before: float, load: float) -> dict:
    rss = bench1._peak_rss_mb()
    return {"batch": batch, "median_ms": round(timing["median_ms"], 1), "min_ms": round(timing["min_ms"], 1),
            "repeats": timing["repeats"], "warmup": timing["warmup"],
            "queries_per_s": round(batch / (timing["median_ms"] / 1e3), 3),
            "others_cpu_share": timing["others_cpu_share"],
            "peak_rss_mb": rss, "peak_rss_mb_before_query": rss_before, "query_rss_mb": round(rss - rss_before, 1),
            "load_average_1min_start": round(load, 2)}


def our_worker(size: str, batch: int, repeats: int) -> dict:
    """Ours at ``batch`` in this process (module docstring)."""
    load = os.getloadavg()[0]
    runtime.tune_allocator()
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    s1, r, sampler = typed_configs(size)
    x = batch_inputs(s1, batch)
    v1, vr = bench2._variables(None, s1, r, bench1.query_inputs(s1))
    before = bench1._peak_rss_mb()
    query = bench2.two_stage(s1, r, sampler, v1, vr, x)
    compiled = bench1._peak_rss_mb()
    timing = _timed(query, batch, repeats)
    return dict(_entry(batch, timing, before, load), compile_s=round(query.compile_s, 2), xla=query.memory(),
                peak_rss_mb_after_compile=compiled)


def official_worker(size: str, batch: int, repeats: int) -> dict:
    """The official batched query at ``batch`` in this process (module docstring)."""
    load = os.getloadavg()[0]
    runtime.tune_allocator()  # the allocator ours runs with (bench.stage2 runs both in one process)
    from cf2loc_jax.bench import official_stage2

    s1, _, sampler = typed_configs(size)
    x = batch_inputs(s1, batch)
    with official_stage2.OfficialTwoStage(threads=len(bench1._cpus()), top_k=sampler.num_modes) as official:
        ox = official.inputs(x["image"], x["floorplan"], x["wh"])
        query = official.batched_query(ox, x["full_map"][0, ..., 0].astype(np.uint8))
        before = bench1._peak_rss_mb()
        timing = _timed(query, batch, repeats)
        return _entry(batch, timing, before, load)


def run(quick: bool = False) -> dict:
    """Ours at every batch size, the official path at :data:`OFFICIAL_BATCHES`, each in its own worker."""
    import jax

    from cf2loc_jax.bench import official_stage1

    t0 = time.perf_counter()
    size = "synthetic" if quick else "official"
    batches = QUICK_BATCHES if quick else BATCHES
    official_batches = QUICK_BATCHES if quick else OFFICIAL_BATCHES
    why_not = official_stage1.available()
    out: dict[str, dict] = {"ours": {}, "official": {}}
    for b in batches:
        sides = ("ours", "official") if why_not is None and b in official_batches else ("ours",)
        for side in sides:
            repeats = QUICK_REPEATS if quick else REPEATS[b]
            out[side][str(b)] = bench1._run_worker(
                ["--worker", side, "--size", size, "--batch", str(b), "--repeats", str(repeats)], "tuned",
                module="cf2loc_jax.bench.throughput")
    results: dict[str, Any] = dict(out)
    best = max(out["ours"].values(), key=lambda e: e["queries_per_s"])
    results["peak"] = {"batch": best["batch"], "queries_per_s": best["queries_per_s"]}
    if why_not is None:
        results["ours_vs_official"] = {b: round(e["queries_per_s"] / out["official"][b]["queries_per_s"], 3)
                                       for b, e in out["ours"].items() if b in out["official"]}
    else:
        results["official"] = f"not measured: {why_not}"
    return {
        "area": "throughput",
        "results": results,
        "units": {"median_ms": "ms per call of B queries", "queries_per_s": "B / median", "*_mb": "MiB"},
        "context": {
            "size": "configs/synthetic_cnn.py + synthetic_refiner.py (quick)" if quick else
                    "official: ViT-S 364x644, 256x256 gray map, 64 particles, 10 DDIM steps, top-k KDE, K = 1, "
                    "5 m crop -> 256x256, dense refiner d=128; full map 512x512 px",
            "dtype": "float32", "weights": "random", "backend": jax.default_backend(), "jax": jax.__version__,
            "cpus": bench1._cpus(), "wall_s": round(time.perf_counter() - t0, 1),
            "load_average_1min_end": round(os.getloadavg()[0], 2),
        },
    }


def main(argv: list[str] | None = None) -> None:
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--size", choices=SIZES, default="official", help=argparse.SUPPRESS)
        parser.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
        parser.add_argument("--repeats", type=int, default=QUICK_REPEATS, help=argparse.SUPPRESS)

    def work(a: argparse.Namespace) -> dict:
        return (our_worker if a.worker == "ours" else official_worker)(a.size, a.batch, a.repeats)

    bench1.worker_main(__doc__, "synthetic config, batches 1 and 2", work, run, argv, add_arguments, SIDES)


if __name__ == "__main__":
    main()
