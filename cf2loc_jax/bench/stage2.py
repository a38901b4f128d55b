"""The whole coarse-to-fine query at the official size, per piece, against the official two-stage path.

``run(quick)`` measures in a worker process (``python -m cf2loc_jax.bench.stage2 --worker``,
the tuned settings of :mod:`cf2loc_jax.bench.stage1`); ``python -m cf2loc_jax.bench.stage2
[--quick]`` prints the same JSON.

One query (batch 1), fp32, random weights (the official model's, converted, when the official
code is available), the official S3D configs: ViT-S at 364x644, 256x256 gray map, 64
particles, 10 DDIM steps, top-k KDE, K = 1 refined candidate, the oriented 5 m crop at
0.02 m/px (250 px) resized to 256x256, the dense refiner at width 128. The full-resolution map
is 512x512 px (the stage-1 input resized 2x; ``wh`` as in ``bench.stage1``).

Pieces, ours (each one jitted program, median and min of calls that block on the result):

- ``stage1``: :func:`cf2loc_jax.localization.inference.stage1_localize` (particles, modes, image tokens);
- ``crop``: :func:`cf2loc_jax.localization.inference.candidate_crops` (the official crop as a gather + two
  resampling matrices, on the device);
- ``refiner``: :func:`cf2loc_jax.localization.inference.refine` on that crop and the stage-1 image tokens;
- ``end_to_end``: :func:`cf2loc_jax.localization.inference.localize_two_stage` (one program, the image
  encoded once and shared by both stages).

The official pieces (:mod:`cf2loc_jax.bench.official_stage2`) are those of its evaluation
loop: ``stage1``, ``encode_image`` (the refiner's second encoding of the photo), ``crop``
(OpenCV on the host), ``refiner`` and ``end_to_end``. All calls alternate round by round;
``ours_vs_official`` and ``speedup`` are medians of per-round ratios. ``flops``: XLA's count of
our program (the sampler's loop body counted ``steps`` times); ``flop_bound_ms`` = flops at the
1024^3 fp32 matmul rate measured in the same rounds; ``parity``: the official and our final
pose from the same weights and initial particles.

``ours_bf16``: the same query with ``precision = "bf16"`` (the ViT's matmuls in bfloat16 with
fp32 accumulation; off by default), its time, speed-up and ``bf16_vs_fp32_difference`` (max
difference of the particles and the final pose against fp32, same weights and noise).

Targets (issue 9): the official end to end at least 2.5x ours; ours at most 1.2x its FLOP bound.
"""

from __future__ import annotations

import contextlib
import functools
import os
import statistics
import time
from typing import Any

import numpy as np

from cf2loc_jax.core import runtime
from cf2loc_jax.bench import stage1 as bench1

TARGET_SPEEDUP = 2.5
TARGET_END_TO_END_VS_FLOP_BOUND = 1.2
FULL_MAP_SCALE = 2  # full-resolution map px per stage-1 input px (bench1.query_inputs' wh)

HEADLINE = (
    ("stage 1, ours", "results/ours/stage1/median_ms", "ms", ""),
    ("stage 1, official", "results/official/stage1/median_ms", "ms", ""),
    ("second image encoding, official", "results/official/encode_image/median_ms", "ms", ""),
    ("crop K=1, ours (in jit)", "results/ours/crop/median_ms", "ms", ""),
    ("crop K=1, official (cv2 on the host)", "results/official/crop/median_ms", "ms", ""),
    ("refiner, ours", "results/ours/refiner/median_ms", "ms", ""),
    ("refiner, official", "results/official/refiner/median_ms", "ms", ""),
    ("coarse-to-fine end to end, ours", "results/ours/end_to_end/median_ms", "ms", ""),
    ("coarse-to-fine end to end, official", "results/official/end_to_end/median_ms", "ms", ""),
    ("official / ours, end to end", "results/targets/speedup/value", "x", ">= 2.5"),
    ("end to end / FLOP bound", "results/targets/end_to_end_vs_flop_bound/value", "x", "<= 1.2"),
    ("end to end, ours, precision=bf16 (off by default)", "results/ours_bf16/end_to_end/median_ms", "ms", ""),
    ("official / ours bf16, end to end", "results/ours_bf16/speedup_vs_official", "x", ""),
)


def configs():
    """``(stage-1 config, refiner config, sampler)`` at the official size (S3D gray)."""
    from cf2loc_jax.localization import inference
    from cf2loc_jax.models import experiment

    s1 = experiment.stage1_base()
    return s1, experiment.model_config(experiment.refiner_base()), inference.SamplerConfig.from_config(s1)


def full_map(floorplan: np.ndarray, scale: int = FULL_MAP_SCALE) -> np.ndarray:
    """A full-resolution grey-level map ``[B, H, W, 1]`` (0 wall / 255 free) from the stage-1 input."""
    up = np.repeat(np.repeat(floorplan[..., :1], scale, axis=1), scale, axis=2)
    return np.where(up > 0.5, 255.0, 0.0).astype(np.float32)


def our_pieces(s1_config, refiner_config, sampler, v1, vr, x: dict) -> dict[str, bench1.Compiled]:
    """The compiled pieces of the module docstring for the query ``x``."""
    import jax

    from cf2loc_jax.localization import inference
    from cf2loc_jax.models import experiment
    from cf2loc_jax.models.refiner import DenseRefiner
    from cf2loc_jax.models.stage1 import Stage1Model

    stage1 = experiment.build_model(s1_config)
    refiner = DenseRefiner(refiner_config)
    res = float(x["resolution"][0])
    p: dict[str, bench1.Compiled] = {}
    p["stage1"] = bench1.Compiled(functools.partial(inference.stage1_localize, stage1, sampler=sampler),
                                  v1, x["image"], x["floorplan"], x["wh"], x["resolution"], x["keys"],
                                  count_flops=False)
    coarse = p["stage1"]()
    p["crop"] = bench1.Compiled(lambda m, q: inference.candidate_crops(refiner, m, q, res), x["full_map"], coarse.modes)
    local = p["crop"]()
    p["refiner"] = bench1.Compiled(functools.partial(inference.refine, refiner), vr, local, coarse.modes,
                                   coarse.mode_valid, x["wh"], x["resolution"], coarse.image_tokens)

    p["end_to_end"] = two_stage(s1_config, refiner_config, sampler, v1, vr, x)
    # XLA counts a loop body once: add the other sampler steps' denoiser calls.
    def context(v, image, floorplan, wh, r):
        return stage1.apply(v, stage1.apply(v, image, floorplan, method=Stage1Model.encode), wh, r,
                            method=Stage1Model.context)

    ctx = jax.jit(context)(v1, x["image"], x["floorplan"], x["wh"], x["resolution"])
    step = bench1.Compiled(lambda v, s, t, c: stage1.apply(v, s, t, c, method=Stage1Model.denoise),
                           v1, np.zeros((1, sampler.num_particles, 4), np.float32),
                           np.zeros((1, sampler.num_particles), np.int32), ctx)
    p["end_to_end"].flops += step.flops * (sampler.num_steps - 1)
    return p


def two_stage(s1_config, refiner_config, sampler, v1, vr, x: dict) -> bench1.Compiled:
    """:func:`cf2loc_jax.localization.inference.localize_two_stage` compiled for the query ``x`` (the ViT's
    matmul precision is ``s1_config.precision``)."""
    from cf2loc_jax.localization import inference
    from cf2loc_jax.models import experiment
    from cf2loc_jax.models.refiner import DenseRefiner

    stage1, refiner = experiment.build_model(s1_config), DenseRefiner(refiner_config)
    res = float(x["resolution"][0])

    def fn(v, image, floorplan, fmap, wh, keys):
        return inference.localize_two_stage(stage1, refiner, v, image, floorplan, fmap, wh, res, keys, sampler)

    return bench1.Compiled(fn, {"stage1": v1, "refiner": vr}, x["image"], x["floorplan"], x["full_map"], x["wh"],
                           x["keys"])


def _pose_difference(a, b) -> dict:
    """Max |a - b| of two :class:`TwoStageOutput` s: particles and final pose (px, degrees)."""
    import jax


    a, b = jax.device_get((a, b))
    turn = lambda d: np.abs(np.angle(np.exp(1j * d)))  # noqa: E731  |difference| in [0, pi]
    pa, pb = np.asarray(a.coarse.particles), np.asarray(b.coarse.particles)
    fa, fb = np.asarray(a.fine.pose), np.asarray(b.fine.pose)
    return {
        "particles_xy_px": float(np.max(np.abs(pa[..., :2] - pb[..., :2]))),
        "particles_theta_deg": float(np.degrees(np.max(turn(pa[..., 2] - pb[..., 2])))),
        "pose_xy_px": float(np.max(np.abs(fa[..., :2] - fb[..., :2]))),
        "pose_theta_deg": float(np.degrees(np.max(turn(fa[..., 2] - fb[..., 2])))),
    }


def _variables(official, s1_config, refiner_config, x):
    """Our stage-1 and refiner variables: the official model's, converted, or seeded random ones."""
    import jax
    import jax.numpy as jnp

    from cf2loc_jax.models import experiment
    from cf2loc_jax.weights import keys as weights
    from cf2loc_jax.models.refiner import DenseRefiner

    if official is not None:
        v1 = weights.convert_stage1(official.state, experiment.model_config(s1_config)).variables
        return v1, weights.convert_refiner(official.refiner_state, refiner_config).variables
    v1 = bench1.random_variables(experiment.build_model(s1_config), x)
    s = refiner_config.crop_out_size
    shapes = jax.eval_shape(DenseRefiner(refiner_config).init, jax.random.PRNGKey(0),
                            jnp.zeros((1, s, s, refiner_config.map_channels)), jnp.zeros((1, 3)), jnp.ones((1, 2)),
                            jnp.zeros((1, 2, refiner_config.feature_dim)))
    return v1, bench1.random_like(shapes, bench1.SEED + 1)


def _parity(pieces: dict, reference: dict) -> dict:
    """|ours - official| of the candidate and the final pose (px, rad) from the same noise."""
    import jax

    from cf2loc_jax.core import geometry

    out = jax.device_get(pieces["end_to_end"]())
    ours_c, ours_p = np.asarray(out.coarse.modes[0]), np.asarray(out.fine.pose[0])
    ref_c, ref_p = reference["candidates"], reference["pose"]
    return {
        "candidate_xy_px": float(np.max(np.abs(ours_c[:, :2] - ref_c[:, :2]))),
        "candidate_theta_rad": float(np.max(np.abs(geometry.wrap_angle(ours_c[:, 2] - ref_c[:, 2])))),
        "pose_xy_px": float(np.max(np.abs(ours_p[:2] - ref_p[:2]))),
        "pose_theta_rad": float(np.abs(geometry.wrap_angle(ours_p[2] - ref_p[2]))),
    }


def worker(quick: bool) -> dict:
    """Timings of :func:`run` measured in this process (module docstring)."""
    tuned = runtime.tune_allocator()
    import jax

    from cf2loc_jax.localization import inference
    from cf2loc_jax.bench import official_stage1, official_stage2

    jax.config.update("jax_enable_compilation_cache", False)
    cpus = bench1._cpus()
    rounds = 3 if quick else 10
    s1_config, r_config, sampler = configs()
    x = bench1.query_inputs(s1_config)
    x["full_map"] = full_map(x["floorplan"])
    why_not = official_stage1.available()
    results: dict[str, Any] = {}
    with contextlib.ExitStack() as stack:
        official = None if why_not else stack.enter_context(
            official_stage2.OfficialTwoStage(threads=len(cpus), top_k=sampler.num_modes))
        if official is not None:
            r_config = type(r_config).from_official(official.refiner_config)
        v1, vr = _variables(official, s1_config, r_config, x)
        ours = our_pieces(s1_config, r_config, sampler, v1, vr, x)
        bf16_config = s1_config.copy_and_resolve_references()
        bf16_config.precision = "bf16"
        bf16 = two_stage(bf16_config, r_config, sampler, v1, vr, x)
        results["bf16_vs_fp32_difference"] = _pose_difference(bf16(), ours["end_to_end"]())
        fns = {f"ours/{k}": c for k, c in ours.items()}
        fns["ours_bf16/end_to_end"] = bf16
        fns["matmul"] = bench1._matmul_probe()
        if official is not None:
            ox = official.inputs(x["image"], x["floorplan"], x["wh"])
            raw = x["full_map"][0, ..., 0].astype(np.uint8)
            fns.update({f"official/{k}": f for k, f in official.two_stage_pieces(ox, raw).items()})
            noise = np.asarray(inference.initial_noise(x["keys"], sampler.num_particles))
            results["parity"] = _parity(ours, official.two_stage_reference(ox, raw, noise))
        times = bench1.interleaved(fns, rounds, "stage2 coarse-to-fine")

    rate = bench1._rates(times["matmul"])
    flops = ours["end_to_end"].flops
    bound = [flops / (r * 1e9) * 1e3 for r in rate]
    results["ours"] = {k: dict(bench1._summary(times[f"ours/{k}"]), compile_s=round(c.compile_s, 2))
                       for k, c in ours.items()}
    results["ours_bf16"] = {"end_to_end": dict(bench1._summary(times["ours_bf16/end_to_end"]),
                                               compile_s=round(bf16.compile_s, 2)),
                            "vs_fp32": round(bench1._paired_ratio(times["ours_bf16/end_to_end"],
                                                                  times["ours/end_to_end"]), 3)}
    results["flops"] = {"end_to_end": flops, "crop": ours["crop"].flops, "refiner": ours["refiner"].flops}
    results["matmul_gflops"] = round(statistics.median(rate), 1)
    results["flop_bound_ms"] = round(statistics.median(bound), 1)
    e2e = round(bench1._paired_ratio(times["ours/end_to_end"], bound), 3)
    targets: dict[str, Any] = {"end_to_end_vs_flop_bound": {
        "value": e2e, "target": TARGET_END_TO_END_VS_FLOP_BOUND, "met": e2e <= TARGET_END_TO_END_VS_FLOP_BOUND}}
    if official is not None:
        results["official"] = {k.split("/", 1)[1]: bench1._summary(v) for k, v in times.items()
                               if k.startswith("official/")}
        results["ours_vs_official"] = {k: round(bench1._paired_ratio(times[f"ours/{k}"], times[f"official/{k}"]), 3)
                                       for k in ours}
        results["ours_bf16"]["speedup_vs_official"] = round(
            bench1._paired_ratio(times["official/end_to_end"], times["ours_bf16/end_to_end"]), 3)
        speedup = round(bench1._paired_ratio(times["official/end_to_end"], times["ours/end_to_end"]), 3)
        targets["speedup"] = {"value": speedup, "target": TARGET_SPEEDUP, "met": speedup >= TARGET_SPEEDUP}
        results["official_vs_flop_bound"] = round(bench1._paired_ratio(times["official/end_to_end"], bound), 3)
    else:
        results["official"] = targets["speedup"] = f"not measured: {why_not}"
    results["targets"] = targets
    results["settings"] = {"cpus": cpus, "threads": len(cpus), "xla_flags": os.environ.get("XLA_FLAGS", ""),
                           "allocator": "glibc, mmap/trim thresholds 1 GiB" if tuned else "glibc default",
                           "rounds": rounds, "load_average_1min_start": os.getloadavg()[0]}
    return results


def run(quick: bool = False) -> dict:
    """The coarse-to-fine benchmark (module docstring), in a worker process with the tuned settings."""
    import jax

    t0 = time.perf_counter()
    load = os.getloadavg()[0]
    results = bench1._run_worker(["--worker"] + ["--quick"] * quick, "tuned", module="cf2loc_jax.bench.stage2")
    return {
        "area": "stage2",
        "results": results,
        "context": {
            "official_size": "ViT-S 364x644, 256x256 gray map, 64 particles, 10 DDIM steps, top-k KDE, K = 1, "
                             "oriented 5 m crop at 0.02 m/px (250 px) -> 256x256, dense refiner d=128; "
                             "full map 512x512 px",
            "batch": 1, "dtype": "float32", "weights": "random (the official model's, converted, when measured)",
            "backend": jax.default_backend(), "jax": jax.__version__, "wall_s": round(time.perf_counter() - t0, 1),
            "load_average_1min": {"start": load, "end": os.getloadavg()[0]},
        },
    }


def main(argv: list[str] | None = None) -> None:
    bench1.worker_main(__doc__, "3 rounds instead of 10", lambda a: worker(a.quick), run, argv)


if __name__ == "__main__":
    main()
