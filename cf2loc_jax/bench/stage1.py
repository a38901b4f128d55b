"""Stage-1 latency, compile time, memory and FLOP bound, against the official PyTorch code.

``run(quick)`` measures in worker processes (``python -m cf2loc_jax.bench.stage1 --worker``),
so that peak memory, allocator and XLA flags are their own; workers keep this process's CPU
affinity and use as many threads as it allows (torch: ``set_num_threads``; XLA sizes its
pool from the affinity); ``settings`` records both. ``python -m cf2loc_jax.bench.stage1
[--quick]`` prints the same JSON; for single-core numbers run it under ``taskset -c N``.
``--quick`` takes about 2 minutes on one core, the full run about 8.

What is measured, for one query (batch 1), random weights, fp32, jitted, every time the
median (and min) wall time of calls that block until the result is ready:

- ``official_size``: ViT-S backbone at 364x644 (the 360x640 photo padded by the model),
  256x256 gray map, 64 particles, 10 DDIM steps, top-k KDE (the official S3D model).
  Pieces of :func:`cf2loc_jax.localization.inference.stage1_localize`: ``backbone`` (ViT patch tokens),
  ``image_rest`` (the image encoder after the backbone: resize, projection, mixer),
  ``map_encoder`` (ResNet trunk + map -> image attention), ``context`` (the per-block map
  keys/values), ``sampler`` (10 DDIM steps from the context and ``x_T``, decoded to pixels),
  ``sampler_from_encoding`` (context + initial noise + sampler: the scope of the official
  ``sample_from_context``), ``kde`` (mode pick) and ``end_to_end`` (``stage1_localize``).
  ``compile_s``: lowering + XLA compilation of each piece, cold (no persistent cache).
  ``sampler_steps``: the sampler at 1/5/10/20 steps (20 only without ``--quick``).
- ``synthetic``: the same at ``configs/synthetic_cnn.py`` (CNN backbone, 120x224 photo,
  128x128 map).
- ``official``: when torch and ``$CF2LOC_OFFICIAL`` (a checkout of the official code) are
  available, its ``backbone``, ``map_encoder``, ``sampler`` and ``end_to_end`` at batch 1
  under ``torch.inference_mode`` with the same threads and the same weights
  (:mod:`cf2loc_jax.bench.official_stage1`); calls alternate with ours round by round, so
  both see the same machine load, and ``parity`` reports max |ours - official| at full size.
- ``flops``: XLA's count (``cost_analysis`` of the lowered program) of each piece; the
  sampler counts one denoiser step times the number of steps (XLA counts a loop body once).
  ``matmul_gflops``: a jitted 1024^3 fp32 matmul, timed in the same rounds.
  ``flop_bound_ms = flops / matmul rate``: the time stage 1 would take if all of it ran at
  dense-matmul speed.
- ``memory``: peak resident set (``ru_maxrss``) of a fresh process that only compiles and
  runs ``stage1_localize`` (one per config), and XLA's buffer sizes (``memory_analysis``:
  arguments = the weights, temporaries) of that program.
- ``targets``: ``sampler_vs_official`` = ours ``sampler_from_encoding`` / official
  ``sampler`` (target <= 1/3) and ``end_to_end_vs_flop_bound`` = ours ``end_to_end`` /
  ``flop_bound_ms`` (target <= 1.3). Ratios are medians of per-round ratios (the machine's
  speed drifts between rounds; calls within a round see the same load).
- ``settings``: the workers run with the process-wide settings we recommend for the CLIs
  ("tuned"): :func:`tune_allocator` and :data:`runtime.TUNED_XLA_FLAGS`. The allocator matters most:
  XLA allocates its buffers on every call and glibc returns any buffer over 32 MiB to the
  kernel on ``free``, so each call page-faults its large buffers in again (the ViT attention
  logits are 34 MiB per layer); on the reference machine that doubled the backbone's time,
  for torch as for us (the official code runs in the same process, so it gets the same
  allocator). Without ``--quick`` a last worker measures backbone, sampler and end to end
  with both settings at their defaults (``default_settings``).

Measured and not kept (``jax.jit(...).lower().compile(compiler_options=...)``, interleaved in
one process): ``jax.default_matmul_precision`` (fp32 dots are exact at every setting on the
CPU), ``xla_cpu_use_onednn``, ``xla_cpu_use_xnnpack=false``, turning off the YNNPACK fusions,
``xla_cpu_enable_fast_math`` (also changes results), the legacy fusion emitters (12% slower);
in the ViT: query chunking (``lax.map``, 4-32 chunks: 7-37% slower attention; XLA already
fuses q k^T, softmax and p v into one YNNPACK call), per-head loops, an einsum-built fused
qkv in head-major layout and a pre-transposed key, softmax normalised after ``p v``: all
within the noise. ``xla_cpu_multi_thread_eigen`` and ``--xla_cpu_use_thunk_runtime`` do not
apply to this runtime (dots and their fusions run through YNNPACK on XLA's own thread pool).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cf2loc_jax.core import runtime

ROOT = Path(__file__).resolve().parents[2]
TARGET_SAMPLER_VS_OFFICIAL = 1.0 / 3.0
TARGET_END_TO_END_VS_FLOP_BOUND = 1.3
MATMUL_N = 1024
SEED = 0
SETTINGS = ("tuned", "default")  # tuned: runtime.tune_allocator() + runtime.TUNED_XLA_FLAGS; default: neither


# Rows of the summary table in RESULTS.md: (what, path in this area's results, unit, target).
HEADLINE = (
    ("backbone, ours (official-size)", "results/official_size/pieces/backbone/median_ms", "ms", ""),
    ("backbone, official PyTorch", "results/official_size/official/backbone/median_ms", "ms", ""),
    ("map encoder, ours", "results/official_size/pieces/map_encoder/median_ms", "ms", ""),
    ("map encoder, official PyTorch", "results/official_size/official/map_encoder/median_ms", "ms", ""),
    ("10-step sampler, ours", "results/official_size/pieces/sampler/median_ms", "ms", ""),
    ("10-step sampler, official PyTorch", "results/official_size/official/sampler/median_ms", "ms", ""),
    ("sampler ours / official", "results/targets/sampler_vs_official/value", "x", "<= 0.333"),
    ("end to end, ours", "results/official_size/pieces/end_to_end/median_ms", "ms", ""),
    ("end to end, official PyTorch", "results/official_size/official/end_to_end/median_ms", "ms", ""),
    ("FLOP bound (84 GFLOP at the measured matmul rate)", "results/official_size/flop_bound_ms", "ms", ""),
    ("end to end / FLOP bound", "results/targets/end_to_end_vs_flop_bound/value", "x", "<= 1.3"),
    ("end to end, synthetic config", "results/synthetic/pieces/end_to_end/median_ms", "ms", ""),
)


def _peak_rss_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def _cpus() -> list[int]:
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))


# ------------------------------------------------------------------------------ timing


def _summary(times_ms: list[float]) -> dict:
    return {"median_ms": round(statistics.median(times_ms), 3), "min_ms": round(min(times_ms), 3), "repeats": len(times_ms)}


def _paired_ratio(a: list[float], b: list[float]) -> float:
    return float(np.median(np.asarray(a) / np.asarray(b)))


def interleaved(fns: dict[str, Callable[[], Any]], rounds: int, desc: str) -> dict[str, list[float]]:
    """Call every function once per round, in order, for ``rounds`` rounds (after one warm-up
    call each); milliseconds per call. Each function must block until its result is ready."""
    from tqdm import tqdm

    for f in fns.values():
        f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in tqdm(range(rounds), desc=desc, file=sys.stderr, leave=False):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return times


# ------------------------------------------------------------------------------ our side


class Compiled:
    """One jitted piece: compiled once (timed), called with fixed arguments."""

    def __init__(self, fn: Callable, *args, count_flops: bool = True):
        import jax

        t0 = time.perf_counter()
        lowered = jax.jit(fn).lower(*args)
        t1 = time.perf_counter()
        self.compiled = lowered.compile()
        t2 = time.perf_counter()
        self.lower_s, self.compile_s = t1 - t0, t2 - t1
        self.flops = float(lowered.cost_analysis().get("flops", 0.0)) if count_flops else 0.0
        self.args = args

    def __call__(self):
        import jax

        return jax.block_until_ready(self.compiled(*self.args))

    def memory(self) -> dict:
        m = self.compiled.memory_analysis()
        fields = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "generated_code_size_in_bytes")
        return {f.replace("_in_bytes", "_mb"): round(getattr(m, f, 0) / 2**20, 2) for f in fields} if m else {}


def random_variables(model, batch: dict, seed: int = SEED) -> Any:
    """Seeded stage-1 variables without compiling ``init`` (:func:`random_like`)."""
    import jax
    import jax.numpy as jnp

    shapes = jax.eval_shape(
        functools.partial(model.init, train=False), jax.random.PRNGKey(0), batch["image"], batch["floorplan"],
        jnp.zeros((1, 1, 4)), jnp.zeros((1, 1), jnp.int32), batch["wh"], batch["resolution"],
    )
    return random_like(shapes, seed)


def random_like(shapes: Any, seed: int = SEED) -> Any:
    """Seeded arrays for a tree of shapes: normal / sqrt(fan_in), BN variances in [0.5, 1.5]."""
    import jax

    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        if jax.tree_util.keystr(path).endswith("['var']"):
            return rng.uniform(0.5, 1.5, leaf.shape).astype(np.float32)
        fan_in = leaf.shape[-2] if len(leaf.shape) >= 2 else 1
        return (rng.standard_normal(leaf.shape) / math.sqrt(fan_in)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(fill, shapes)


def query_inputs(config, seed: int = SEED) -> dict:
    """One query shaped like ``config``'s data: photo (normalised-like noise), map, size, key."""
    from cf2loc_jax.localization import inference
    from cf2loc_jax.models import experiment

    batch = experiment.example_batch(config, 1)
    rng = np.random.default_rng(seed)
    batch["image"] = rng.standard_normal(batch["image"].shape).astype(np.float32)
    batch["floorplan"] = (rng.uniform(0, 1, batch["floorplan"].shape) > 0.1).astype(np.float32)
    h, w = batch["floorplan"].shape[1:3]
    batch["wh"] = np.array([[w * 2.0, h * 2.0]], np.float32)  # full-resolution map px
    batch["resolution"] = np.array([0.02], np.float32)
    batch["keys"] = inference.query_keys(seed, np.arange(1))
    return batch


def our_pieces(config, variables=None, steps: tuple[int, ...] = (), only_end_to_end: bool = False) -> dict:
    """Compile every piece of stage 1 at ``config`` (or only ``end_to_end``) -> a dict with the
    compiled ``pieces``, the sampler at other ``steps``, inputs, variables and FLOP counts."""
    import flax.linen as nn
    import jax

    from cf2loc_jax.core import geometry
    from cf2loc_jax.localization import inference
    from cf2loc_jax.models import experiment
    from cf2loc_jax.models.stage1 import Stage1Model

    model = experiment.build_model(config)
    x = query_inputs(config)
    v = variables if variables is not None else random_variables(model, x)
    sampler = inference.SamplerConfig.from_config(config)

    def apply(method):
        return functools.partial(model.apply, method=method)

    def image_rest(v, image, features):
        def intercept(next_fun, args, kwargs, context):
            if context.module.name == "backbone" and context.method_name == "__call__":
                return features
            return next_fun(*args, **kwargs)

        with nn.intercept_methods(intercept):
            return model.apply(v, image, method=lambda m, im: m.image_encoder(im))

    def sample(v, ctx, x_T, wh, cfg=sampler):
        return geometry.state_to_pose(inference.sample_particles(model, v, ctx, x_T, cfg), wh[:, None, :])

    def from_encoding(v, enc, wh, res, keys):
        ctx = model.apply(v, enc, wh, res, method=Stage1Model.context)
        return sample(v, ctx, inference.initial_noise(keys, sampler.num_particles), wh)

    def denoise_step(v, state, t, ctx):
        return model.apply(v, state, t, ctx, method=Stage1Model.denoise)

    def end_to_end() -> Compiled:
        return Compiled(
            functools.partial(inference.stage1_localize, model, sampler=sampler),
            v, x["image"], x["floorplan"], x["wh"], x["resolution"], x["keys"], count_flops=False,
        )

    if only_end_to_end:
        return {"pieces": {"end_to_end": end_to_end()}}
    p: dict[str, Compiled] = {}
    p["backbone"] = Compiled(apply(Stage1Model.backbone_features), v, x["image"])
    features = p["backbone"]()
    p["image_rest"] = Compiled(image_rest, v, x["image"], features)
    encoding = jax.jit(apply(Stage1Model.encode))(v, x["image"], x["floorplan"])
    p["map_encoder"] = Compiled(apply(lambda m, fp, t: m.map_encoder(fp, t)), v, x["floorplan"], encoding.image_tokens)
    p["context"] = Compiled(apply(Stage1Model.context), v, encoding, x["wh"], x["resolution"])
    ctx = p["context"]()
    x_T = inference.initial_noise(x["keys"], sampler.num_particles)
    p["sampler"] = Compiled(sample, v, ctx, x_T, x["wh"], count_flops=False)
    p["sampler_from_encoding"] = Compiled(from_encoding, v, encoding, x["wh"], x["resolution"], x["keys"], count_flops=False)
    particles = p["sampler"]()
    p["kde"] = Compiled(functools.partial(inference.pick_modes, sampler=sampler), particles, x["resolution"])
    p["end_to_end"] = end_to_end()
    t = np.zeros((1, sampler.num_particles), np.int32)
    step = Compiled(denoise_step, v, x_T, t, ctx)
    p["sampler"].flops = step.flops * sampler.num_steps
    by_steps = {
        s: Compiled(functools.partial(sample, cfg=inference.SamplerConfig.from_config(config, num_steps=s)),
                    v, ctx, x_T, x["wh"], count_flops=False)
        for s in steps if s != sampler.num_steps
    }
    if sampler.num_steps in steps:
        by_steps[sampler.num_steps] = p["sampler"]
    flops = {k: p[k].flops for k in ("backbone", "image_rest", "map_encoder", "context", "sampler", "kde")}
    flops["stage1"] = sum(flops.values())
    return {"pieces": p, "steps": by_steps, "x": x, "x_T": x_T, "variables": v, "model": model,
            "flops": flops, "denoise_step_flops": step.flops, "encoding": encoding, "sampler_config": sampler}


def _matmul_probe() -> "Compiled":
    """The reference rate: a jitted 1024^3 fp32 matmul."""
    import jax.numpy as jnp

    a = jnp.asarray(np.random.default_rng(1).standard_normal((MATMUL_N, MATMUL_N)).astype(np.float32))
    return Compiled(jnp.matmul, a, a)


def _pieces_report(ours: dict, times: dict[str, list[float]]) -> dict:
    out = {}
    for k, c in ours["pieces"].items():
        if k in times:
            out[k] = dict(_summary(times[k]), compile_s=round(c.compile_s, 2), lower_s=round(c.lower_s, 2))
    return out


def _rates(times_ms: list[float]) -> list[float]:
    return [2.0 * MATMUL_N**3 / (t * 1e-3) / 1e9 for t in times_ms]


# ------------------------------------------------------------------------------ worker


def _official_variables(official, config):
    """Our variables from the official model's (randomised) state dict."""
    from cf2loc_jax.models import experiment
    from cf2loc_jax.weights import keys as weights

    return weights.convert_stage1(official.state, experiment.model_config(config)).variables


def _parity(ours: dict, reference: dict) -> dict:
    """Max |ours - official| at full size for the same weights and initial noise."""
    import jax

    from cf2loc_jax.core import geometry
    from cf2loc_jax.localization import inference

    model, v, x, enc = ours["model"], ours["variables"], ours["x"], ours["encoding"]
    backbone = ours["pieces"]["backbone"]()
    ctx = ours["pieces"]["context"]()
    states = jax.jit(lambda v, c, n: inference.sample_particles(model, v, c, n, ours["sampler_config"]))(v, ctx, ours["x_T"])
    particles = geometry.state_to_pose(states, x["wh"][:, None, :])
    diff = {
        "backbone": (backbone.reshape(reference["backbone"].shape), reference["backbone"]),
        "image_tokens": (enc.image_tokens, reference["image_tokens"]),
        "image_global": (enc.image_global, reference["image_global"]),
        "map_tokens": (enc.map_tokens, reference["map_tokens"]),
        "particles_px": (particles, reference["particles"]),
    }
    return {k: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for k, (a, b) in diff.items()}


def worker(quick: bool, settings: str = "tuned", only_main: bool = False) -> dict:
    """Timings of :func:`run` measured in this process (see the module docstring). The XLA
    flags of ``settings`` must already be in ``$XLA_FLAGS`` (:func:`_run_worker` does that)."""
    tuned = runtime.tune_allocator() if settings == "tuned" else False
    import jax

    from cf2loc_jax.core import configlib
    from cf2loc_jax.models import experiment
    from cf2loc_jax.bench import official_stage1

    jax.config.update("jax_enable_compilation_cache", False)
    cpus = _cpus()
    rounds_big, rounds_small = (3, 10) if quick else (10, 30)
    steps = (1, 5, 10) if quick else (1, 5, 10, 20)
    results: dict[str, Any] = {}
    probe = _matmul_probe()

    # ---- synthetic config (ours only: the official code has no CPU-sized model)
    if not only_main:
        syn = our_pieces(configlib.load(ROOT / "configs" / "synthetic_cnn.py"), steps=steps)
        fns = dict(syn["pieces"])
        fns.update({f"steps_{k}": c for k, c in syn["steps"].items()})
        times = interleaved(fns, rounds_small, "stage1 synthetic")
        results["synthetic"] = {
            "pieces": _pieces_report(syn, times),
            "sampler_steps": {str(k): _summary(times[f"steps_{k}"]) for k in syn["steps"]},
            "flops": syn["flops"],
        }
        del syn, fns

    # ---- official size, against the official code when it is available
    config = experiment.stage1_base()
    why_not = official_stage1.available()
    with contextlib.ExitStack() as stack:
        official = None if why_not else stack.enter_context(official_stage1.Official(threads=len(cpus)))
        ours = our_pieces(config, _official_variables(official, config) if official else None,
                          steps=() if only_main else steps)
        big = {"ours/end_to_end": ours["pieces"]["end_to_end"], "ours/backbone": ours["pieces"]["backbone"], "matmul": probe}
        small = {f"ours/{k}": c for k, c in ours["pieces"].items() if k not in ("end_to_end", "backbone")}
        small.update({f"ours/steps_{k}": c for k, c in ours["steps"].items()})
        small["matmul"] = probe
        parity = None
        if official is not None:
            x = ours["x"]
            ox = official.inputs(x["image"], x["floorplan"], x["wh"])
            op = official.pieces(ox)
            big.update({"official/end_to_end": op["end_to_end"], "official/backbone": op["backbone"]})
            small.update({"official/map_encoder": op["map_encoder"], "official/sampler": op["sampler"]})
            if not quick and not only_main:
                small.update({f"official/steps_{k}": official.sampler_steps(ox, k) for k in steps})
            parity = _parity(ours, official.reference(ox, np.asarray(ours["x_T"])))
        t_big = interleaved(big, rounds_big, "stage1 official size (large pieces)")
        t_small = interleaved(small, rounds_small, "stage1 official size (small pieces)")

    times = {k.split("/", 1)[1]: v for k, v in {**t_big, **t_small}.items() if k.startswith("ours/")}
    flops = ours["flops"]
    rate_big = _rates(t_big["matmul"])
    bound_ms = [flops["stage1"] / (r * 1e9) * 1e3 for r in rate_big]
    main: dict[str, Any] = {
        "pieces": _pieces_report(ours, times),
        "sampler_steps": {str(k): _summary(times[f"steps_{k}"]) for k in ours["steps"]},
        "flops": flops,
        "denoise_step_flops": ours["denoise_step_flops"],
        "matmul_gflops": {"median": round(statistics.median(rate_big), 1), "max": round(max(rate_big), 1),
                          "median_small_rounds": round(statistics.median(_rates(t_small["matmul"])), 1)},
        "flop_bound_ms": round(statistics.median(bound_ms), 1),
        "end_to_end_vs_flop_bound": round(_paired_ratio(t_big["ours/end_to_end"], bound_ms), 3),
    }
    e2e = main["end_to_end_vs_flop_bound"]
    targets: dict[str, Any] = {"end_to_end_vs_flop_bound": {
        "value": e2e, "target": TARGET_END_TO_END_VS_FLOP_BOUND, "met": e2e <= TARGET_END_TO_END_VS_FLOP_BOUND}}
    if official is not None:
        main["official"] = {k.split("/", 1)[1]: _summary(v) for k, v in {**t_big, **t_small}.items()
                            if k.startswith("official/")}
        main["ours_vs_official"] = {
            "backbone": round(_paired_ratio(t_big["ours/backbone"], t_big["official/backbone"]), 3),
            "map_encoder": round(_paired_ratio(t_small["ours/map_encoder"], t_small["official/map_encoder"]), 3),
            "sampler": round(_paired_ratio(t_small["ours/sampler_from_encoding"], t_small["official/sampler"]), 3),
            "end_to_end": round(_paired_ratio(t_big["ours/end_to_end"], t_big["official/end_to_end"]), 3),
        }
        main["official_vs_flop_bound"] = round(_paired_ratio(t_big["official/end_to_end"], bound_ms), 3)
        main["parity_max_abs_diff"] = parity
        v = main["ours_vs_official"]["sampler"]
        targets["sampler_vs_official"] = {"value": v, "target": round(TARGET_SAMPLER_VS_OFFICIAL, 4),
                                          "met": v <= TARGET_SAMPLER_VS_OFFICIAL}
    else:
        main["official"] = targets["sampler_vs_official"] = f"not measured: {why_not}"
    results["official_size"] = main
    results["targets"] = targets
    results["settings"] = {
        "name": settings, "cpus": cpus, "threads": len(cpus), "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "allocator": "glibc, mmap/trim thresholds 1 GiB (tune_allocator)" if tuned else "glibc default",
    }
    results["rounds"] = {"large_pieces": rounds_big, "small_pieces": rounds_small}
    return results


def memory_worker(config_name: str) -> dict:
    """Peak resident memory of a process that only compiles and runs ``stage1_localize``."""
    runtime.tune_allocator()
    import jax

    from cf2loc_jax.core import configlib
    from cf2loc_jax.models import experiment

    jax.config.update("jax_enable_compilation_cache", False)
    before = _peak_rss_mb()
    config = experiment.stage1_base() if config_name == "official_size" else configlib.load(ROOT / "configs" / "synthetic_cnn.py")
    ours = our_pieces(config, only_end_to_end=True)
    e2e = ours["pieces"]["end_to_end"]
    for _ in range(2):
        e2e()
    return {"peak_rss_mb": _peak_rss_mb(), "peak_rss_mb_after_imports": before, "end_to_end_xla": e2e.memory()}


def _run_worker(args: list[str], settings: str, module: str = "cf2loc_jax.bench.stage1") -> dict:
    """Run ``python -m module --out FILE --settings S ARGS`` in a fresh process; its JSON result."""
    env = dict(os.environ)
    if settings == "tuned":
        env["XLA_FLAGS"] = runtime.merge_xla_flags(env.get("XLA_FLAGS", ""))
    with tempfile.TemporaryDirectory(prefix="cf2loc_bench_stage1_") as tmp:
        out = os.path.join(tmp, "result.json")
        cmd = [sys.executable, "-m", module, "--out", out, "--settings", settings] + args
        subprocess.run(cmd, cwd=ROOT, env=env, check=True)
        with open(out) as f:
            return json.load(f)


def worker_main(doc: str, quick_help: str, work: Callable[[argparse.Namespace], dict],
                run: Callable[[bool], dict], argv: list[str] | None = None,
                add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
                worker_choices: tuple[str, ...] | None = None,
                is_worker: Callable[[argparse.Namespace], bool] = lambda a: bool(a.worker)) -> None:
    """A benchmark module's ``main``: ``--quick`` prints ``run(quick)``'s JSON; the hidden worker
    flags (what :func:`_run_worker` passes) write ``work(args)``'s JSON to ``--out``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=quick_help)
    if worker_choices is None:
        parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    else:
        parser.add_argument("--worker", choices=worker_choices, help=argparse.SUPPRESS)
    parser.add_argument("--settings", choices=SETTINGS, default="tuned", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    if is_worker(args):
        with open(args.out, "w") as f:
            json.dump(work(args), f)
        return
    print(json.dumps(run(args.quick), indent=2, sort_keys=True))


def run(quick: bool = False) -> dict:
    """Stage-1 benchmark (module docstring): the timing worker and two memory workers with the
    tuned settings, plus (full) a timing worker with the default ones for comparison."""
    import jax

    t0 = time.perf_counter()
    results = _run_worker(["--worker"] + ["--quick"] * quick, "tuned")
    results["memory"] = {name: _run_worker(["--memory", name], "tuned") for name in ("official_size", "synthetic")}
    if not quick:
        default = _run_worker(["--worker", "--only-main"], "default")
        d = default["official_size"]
        results["default_settings"] = {
            "pieces": {k: d["pieces"][k] for k in ("backbone", "sampler_from_encoding", "end_to_end")},
            "official": d["official"], "ours_vs_official": d.get("ours_vs_official"),
            "end_to_end_vs_flop_bound": d["end_to_end_vs_flop_bound"], "settings": default["settings"],
        }
    return {
        "area": "stage1",
        "results": results,
        "context": {
            "official_size": "ViT-S 364x644 (360x640 padded), 256x256 gray map, 64 particles, 10 DDIM steps, top-k KDE",
            "synthetic": "configs/synthetic_cnn.py: CNN backbone, 120x224 photo, 128x128 map",
            "batch": 1, "dtype": "float32", "weights": "random (the official model's, converted, when measured)",
            "backend": jax.default_backend(), "jax": jax.__version__, "wall_s": round(time.perf_counter() - t0, 1),
        },
    }


def main(argv: list[str] | None = None) -> None:
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--memory", choices=("official_size", "synthetic"), help=argparse.SUPPRESS)
        parser.add_argument("--only-main", action="store_true", help=argparse.SUPPRESS)

    worker_main(__doc__, "fewer rounds, no 20-step sampler",
                lambda a: memory_worker(a.memory) if a.memory else worker(a.quick, a.settings, a.only_main),
                run, argv, add_arguments, is_worker=lambda a: bool(a.worker or a.memory))


if __name__ == "__main__":
    main()
