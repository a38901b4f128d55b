"""Per-frame latency of sequential localization against a cold single-frame query (issue 23).

At the synthetic size (configs/synthetic_cnn.py + configs/synthetic_refiner.py) and at the official
size (configs s3d), one sequence (batch 1), random weights, interleaved rounds:

- ``cold``: the whole coarse-to-fine query (:func:`~cf2loc_jax.localization.inference.localize_two_stage`);
- ``tracking``: one CF2Loc tracking frame after the first (:func:`~cf2loc_jax.tracking.particle.track_frame`:
  predict, warm-started diffusion, the likelihood, resampling, the refiner on the estimate), with
  the default :class:`~cf2loc_jax.tracking.particle.TrackerConfig`;
- ``histogram``: one frame of the F3Loc-style histogram filter on a lookup table of the same map size.

Target: tracking <= 0.5 x cold.
"""

from __future__ import annotations

import functools
import os
import time
from typing import Any

import numpy as np

from cf2loc_jax.bench import stage1 as bench1
from cf2loc_jax.bench import stage2 as bench2

TARGET_TRACKING_VS_COLD = 0.5
ROOM_MARGIN_PX = 10  # the benchmark map: one room, walls this far inside the raster

HEADLINE = tuple(
    row for size in ("synthetic", "official") for row in (
        (f"cold query, {size} size", f"results/{size}/cold/median_ms", "ms", ""),
        (f"tracking frame, {size} size", f"results/{size}/tracking/median_ms", "ms", ""),
        (f"histogram filter frame, {size} size", f"results/{size}/histogram/median_ms", "ms", ""),
        (f"tracking / cold, {size} size", f"results/{size}/tracking_vs_cold", "x", "<= 0.5"),
    ))


def _configs(size: str):
    from cf2loc_jax.core import configlib
    from cf2loc_jax.localization import inference
    from cf2loc_jax.models import experiment

    if size == "official":
        s1, r, sampler = bench2.configs()
        s1.model.depth_head = True  # the tracker's likelihood reads the depth head (ours; a linear layer)
        return s1, r, sampler
    s1 = configlib.load("configs/synthetic_cnn.py")
    r = configlib.load("configs/synthetic_refiner.py")
    return s1, experiment.model_config(r), inference.SamplerConfig.from_config(s1)


def _room(h: int, w: int) -> np.ndarray:
    gray = np.full((h, w), 255, np.uint8)
    m = ROOM_MARGIN_PX
    gray[[m, h - m], m:w - m] = 0
    gray[m:h - m, [m, w - m]] = 0
    return gray


def _pieces(size: str) -> dict[str, bench1.Compiled]:
    import jax
    import jax.numpy as jnp

    from cf2loc_jax.evaluation import raymatch
    from cf2loc_jax.models import experiment
    from cf2loc_jax.models.refiner import DenseRefiner
    from cf2loc_jax.tracking import histogram, particle

    s1_config, r_config, sampler = _configs(size)
    x = bench1.query_inputs(s1_config)
    x["full_map"] = bench2.full_map(x["floorplan"])
    stage1, refiner = experiment.build_model(s1_config), DenseRefiner(r_config)
    v1, vr = bench2._variables(None, s1_config, r_config, x)
    variables = {"stage1": v1, "refiner": vr}
    h, w = x["full_map"].shape[1:3]
    gray = _room(h, w)
    free = np.zeros((1, h, w), bool)
    free[0, ROOM_MARGIN_PX + 1:h - ROOM_MARGIN_PX, ROOM_MARGIN_PX + 1:w - ROOM_MARGIN_PX] = True
    res = float(x["resolution"][0])
    hcfg = histogram.HistogramConfig()
    table = raymatch.build_table(gray, res, hcfg.raymatch)
    grids = histogram.stack_grids([table], [free[0]])
    cfg = particle.TrackerConfig()
    inputs = particle.FrameInputs(x["image"], x["floorplan"], x["wh"], x["resolution"], x["full_map"], free, grids)
    frame = functools.partial(particle.track_frame, stage1, refiner, sampler=sampler, cfg=cfg, map_resolution=res)
    state, _ = jax.jit(frame)(variables, None, None, inputs, jax.random.PRNGKey(0))
    odo = jnp.array([[0.3 / res, 0.0, 0.1]], jnp.float32)
    pieces = {
        "cold": bench2.two_stage(s1_config, r_config, sampler, v1, vr, x),
        "tracking": bench1.Compiled(frame, variables, state, odo, inputs, jax.random.PRNGKey(1), count_flops=False),
    }
    belief = histogram.initial_belief(grids)
    rays = jnp.ones((1, hcfg.raymatch.num_rays), jnp.float32)
    pieces["histogram"] = bench1.Compiled(functools.partial(histogram.filter_frame, cfg=hcfg), belief,
                                          jnp.array([[0.3, 0.0, 0.1]], jnp.float32), rays, grids,
                                          jnp.asarray(x["resolution"]), count_flops=False)
    return pieces


def worker(quick: bool) -> dict:
    """Timings of :func:`run` measured in this process."""
    import jax

    from cf2loc_jax.core import runtime

    runtime.tune_allocator()
    jax.config.update("jax_enable_compilation_cache", False)
    rounds = 3 if quick else 10
    results: dict[str, Any] = {}
    for size in ("synthetic", "official"):
        pieces = _pieces(size)
        times = bench1.interleaved(pieces, rounds, f"tracking {size}")
        out = {k: dict(bench1._summary(v), compile_s=round(pieces[k].compile_s, 2)) for k, v in times.items()}
        ratio = round(bench1._paired_ratio(times["tracking"], times["cold"]), 3)
        out["tracking_vs_cold"] = ratio
        out["target"] = {"value": ratio, "target": TARGET_TRACKING_VS_COLD, "met": ratio <= TARGET_TRACKING_VS_COLD}
        results[size] = out
    results["settings"] = {"rounds": rounds, "load_average_1min_start": os.getloadavg()[0]}
    return results


def run(quick: bool = False) -> dict:
    """The tracking benchmark (module docstring), in a worker process with the tuned settings."""
    import jax

    t0 = time.perf_counter()
    results = bench1._run_worker(["--worker"] + ["--quick"] * quick, "tuned", module="cf2loc_jax.bench.tracking")
    return {"area": "tracking", "results": results,
            "context": {"batch": 1, "dtype": "float32", "weights": "random", "backend": jax.default_backend(),
                        "map": "one room, the stage-1 input's full-resolution size",
                        "tracker": "TrackerConfig() defaults", "wall_s": round(time.perf_counter() - t0, 1)}}


def main(argv: list[str] | None = None) -> None:
    bench1.worker_main(__doc__, "3 rounds instead of 10", lambda a: worker(a.quick), run, argv)


if __name__ == "__main__":
    main()
