"""F3Loc-style ray matching: a geometric yardstick on the same data (issue 12, REFERENCE.md §6).

F3Loc's monocular observation model (felix-ch/f3loc ``utils/localization_utils.py::localize``
and ``get_ray_from_depth``, ``utils/generate_desdf.py``, ``s3d/process/get_desdf_s3d.py``),
reimplemented in the project's conventions:

1. **Rays from depth40.** ``V = 9`` rays 10 deg apart (+-40 deg), left to right, read off the 40
   z-depth columns by linear interpolation at column ``w = (D - 1) / 2 - tan(a) * D * F_W`` and
   divided by ``cos(a)`` (z-depth -> range). The outermost rays fall half a column outside the
   column centres (``w = -0.5`` and ``39.5``): F3Loc's ``griddata`` would return NaN there (its
   public code runs Gibson, ``F_W = 3/8``, 11 rays inside the image); like SemRayLoc's S3D code
   we clamp ``w`` to ``[0, D - 1]``. Column 0 looks along ``theta + fov/2`` (``Layout.ray_sign``
   flips layouts whose files store the other handedness).
2. **The lookup table ("desdf").** Range in metres to the first obstacle (any pixel != 255) from
   every cell *corner* of a ``grid_step_m`` grid (F3Loc: ``pos = [row, col] * ratio``) along
   ``orientations`` equally spaced headings (orientation ``o`` looks along ``o * 2 pi / O`` in
   the ``(col, row)`` frame), truncated at ``max_range_m``. The grid covers the bounding box of
   the obstacle pixels rounded out to the grid (F3Loc's S3D crop ``l, t``). F3Loc casts one ray
   at a time in Python (its users complain about hours per dataset); here every ray of the table
   goes through :func:`cf2loc_jax.floorplan.rays.cast_rays` at once (vectorised over rays, in chunks of
   ``cast_chunk`` rays to bound memory), so the table equals a brute-force cast of ``rays.py``.
3. **Matching.** F3Loc flips the rays (right to left, mathematically positive), pads the
   orientation axis circularly by ``V // 2`` in front and ``V - V // 2`` behind and scores window
   ``i`` with ``exp(-L1 / 40)``; window ``i`` pairs flipped ray ``k`` with orientation
   ``i + k - V // 2``, i.e. heading ``i`` with the ray at ``theta_i + (k - V // 2) * 10 deg``. We
   compute the same sum as ``sum_k |T[..., (o + off_k) mod O] - ray_k|`` with ``off_k`` the ray's
   angle in orientation bins, which also allows ``O`` a multiple of 36 (finer headings, rays still
   10 deg apart; F3Loc itself only uses ``O = 36``, the default). The pose is the argmax of the
   log-likelihood ``-L1 / 40`` over cells x orientations (max over orientation, then argmax cell;
   the first maximum on ties), returned as ``(x_px, y_px, theta)`` in the full map's pixel frame,
   so :mod:`cf2loc_jax.evaluation.metrics` scores it exactly as CF2Loc. F3Loc does not mask cells outside the
   free space; neither do we.

Two variants, both through ``python -m cf2loc_jax.evaluate``: ``--method raymatch_oracle`` uses the
dataset's true depth40 (F3Loc's "GT rays" row), ``--method raymatch`` the depth40 that a stage-1
run's depth head (``model.depth_head``) predicts from the photo.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import hashlib
import json
import math
import os
import time
import zipfile
from typing import Any, Callable

import chex
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm import tqdm

from cf2loc_jax.core import validate
from cf2loc_jax.evaluation import metrics
from cf2loc_jax.floorplan import rays
from cf2loc_jax.data.layouts import FrameDataset
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.evaluation.predictions import Predictions, prediction_records

METHOD_LEARNED = "raymatch"
METHOD_ORACLE = "raymatch_oracle"
METHODS = (METHOD_LEARNED, METHOD_ORACLE)

F3LOC_NUM_RAYS = 9  # S3D / ZInD (REFERENCE.md §6)
F3LOC_RAY_STEP_DEG = 10.0
F3LOC_GRID_STEP_M = 0.1
F3LOC_ORIENTATIONS = 36
F3LOC_LIKELIHOOD_SCALE = 40.0  # ``lambd`` of F3Loc's localize: exp(-L1 / lambd)
DEFAULT_MEMORY_LIMIT_GIB = 4.0
DEFAULT_QUERY_CHUNK = 16  # queries per jitted matching call
DEFAULT_CAST_CHUNK = 1 << 20  # rays per cast_rays call while building a table
CAST_THREADS = 4  # at most this many threads cast a table's rays
GRID_BUCKET_CELLS = 16  # tables are padded to multiples of this (fewer compiled shapes)
SUGGEST_STEP_QUANTUM_M = 0.05  # a suggested grid step is rounded up to this
FLOAT_BYTES = 4
GIB = float(1 << 30)


@dataclasses.dataclass(frozen=True)
class RayMatchConfig:
    """Settings of the ray-matching baseline (F3Loc's values by default)."""

    num_rays: int = F3LOC_NUM_RAYS
    ray_step_deg: float = F3LOC_RAY_STEP_DEG
    grid_step_m: float = F3LOC_GRID_STEP_M
    orientations: int = F3LOC_ORIENTATIONS
    max_range_m: float = rays.DEFAULT_MAX_DEPTH_M
    likelihood_scale: float = F3LOC_LIKELIHOOD_SCALE
    fov_deg: float = rays.DEFAULT_FOV_DEG
    memory_limit_gib: float = DEFAULT_MEMORY_LIMIT_GIB
    query_chunk: int = DEFAULT_QUERY_CHUNK
    cast_chunk: int = DEFAULT_CAST_CHUNK

    def __post_init__(self):
        if self.num_rays < 1 or self.num_rays % 2 == 0 or self.query_chunk < 1 or self.cast_chunk < 1:
            raise InputError("ray matching: num_rays must be odd (the centre ray is the heading); query_chunk and "
                             "cast_chunk at least 1")
        if not (self.grid_step_m > 0 and self.max_range_m > 0 and self.likelihood_scale > 0
                and self.memory_limit_gib > 0):
            raise InputError("ray matching: grid step, max range, likelihood scale and memory limit must be positive")
        span = (self.num_rays - 1) * self.ray_step_deg
        if span > self.fov_deg + 1e-9:
            raise InputError(f"ray matching: {self.num_rays} rays {self.ray_step_deg:g} deg apart span {span:g} deg, "
                             f"more than the {self.fov_deg:g} deg field of view")
        bins = self.ray_step_deg * self.orientations / 360.0
        if self.orientations < 1 or bins < 1 - 1e-9 or abs(bins - round(bins)) > 1e-9:
            base = int(round(360.0 / self.ray_step_deg))
            raise InputError(f"ray matching: --orientations must be a multiple of {base} (rays are "
                             f"{self.ray_step_deg:g} deg apart), got {self.orientations}")

    @property
    def bins_per_ray_step(self) -> int:
        return int(round(self.ray_step_deg * self.orientations / 360.0))


# --------------------------------------------------------------------------- rays


def ray_angles(cfg: RayMatchConfig) -> np.ndarray:
    """Angle of each ray relative to the heading, radians ``[V]``, left to right (+40 ... -40 deg)."""
    k = np.arange(cfg.num_rays, dtype=np.float64)
    return np.radians((k.mean() - k) * cfg.ray_step_deg)


def depth_to_rays(depth: Any, cfg: RayMatchConfig, ray_sign: int = 1) -> Any:
    """z-depth columns ``[N, D]`` (metres, the layout's column order) -> ranges ``[N, V]`` left to right.
    NumPy in, NumPy out (float64); a JAX array (inside ``jit``) gives a JAX array."""
    xp = jnp if isinstance(depth, jax.Array) else np
    depth = depth if xp is jnp else np.asarray(depth, np.float64)
    chex.assert_rank(depth, 2)
    d = depth.shape[1]
    if d < 2:
        raise InputError(f"depth rows have {d} column(s); ray matching needs at least 2")
    if ray_sign < 0:
        depth = depth[:, ::-1]
    phi = ray_angles(cfg)
    w = np.clip((d - 1) / 2.0 - np.tan(phi) * d * rays.focal_width(cfg.fov_deg), 0.0, d - 1.0)
    lo = np.minimum(np.floor(w).astype(np.int64), d - 2)
    frac = w - lo
    z = depth[:, lo] * (1.0 - frac) + depth[:, lo + 1] * frac
    return z / np.cos(phi)


def ray_offsets(cfg: RayMatchConfig) -> tuple[int, ...]:
    """Each ray's angle (left to right) in orientation bins: ray ``k`` of heading ``o`` reads bin ``o + off_k``."""
    k = np.arange(cfg.num_rays)
    return tuple(int(v) for v in ((cfg.num_rays - 1) // 2 - k) * cfg.bins_per_ray_step)


# --------------------------------------------------------------------------- lookup table


@dataclasses.dataclass(frozen=True)
class Grid:
    """Cell corners of a lookup table: corner ``(row, col)`` sits at pixel ``((c0 + col) * step, (r0 + row) * step)``."""

    c0: int
    r0: int
    rows: int
    cols: int
    step_px: float
    orientations: int

    @property
    def table_bytes(self) -> int:
        return self.rows * self.cols * self.orientations * FLOAT_BYTES

    def corner_px(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x_px, y_px)`` of corners ``(row, col)``."""
        return (self.c0 + np.asarray(col, np.float64)) * self.step_px, (self.r0 + np.asarray(row, np.float64)) * self.step_px


def table_grid(gray: np.ndarray, resolution: float, cfg: RayMatchConfig, name: str = "map") -> Grid:
    """The grid over the obstacles' bounding box, rounded out to whole cells (F3Loc's crop)."""
    rows, cols = np.nonzero(np.asarray(gray) != 255)
    if rows.size == 0:
        raise InputError("map has no wall pixel (nothing != 255); ray matching needs walls", name)
    step = cfg.grid_step_m / float(resolution)
    c0, r0 = int(np.floor(cols.min() / step)), int(np.floor(rows.min() / step))
    c1, r1 = int(np.floor(cols.max() / step)) + 1, int(np.floor(rows.max() / step)) + 1
    return Grid(c0, r0, r1 - r0, c1 - c0, step, cfg.orientations)


def check_memory(grid: Grid, cfg: RayMatchConfig, name: str = "map") -> int:
    """Queries per matching call that fit ``cfg.memory_limit_gib``; an :class:`InputError` (with a
    grid step that would fit) when not even one does. Counted before anything is allocated: the
    table plus one ``[rows, cols, O]`` likelihood volume per query in flight."""
    limit = cfg.memory_limit_gib * GIB
    need = 2 * grid.table_bytes
    if need > limit:
        step = cfg.grid_step_m * math.sqrt(need / limit)
        step = math.ceil(step / SUGGEST_STEP_QUANTUM_M) * SUGGEST_STEP_QUANTUM_M
        raise InputError(
            f"the ray-matching lookup table would need {need / GIB:.1f} GiB ({grid.rows} x {grid.cols} cells x "
            f"{grid.orientations} orientations at {cfg.grid_step_m:g} m, with one query's volume), over the "
            f"{cfg.memory_limit_gib:g} GiB limit (--raymatch-memory-gib): use --grid-step {step:.2f} or fewer "
            f"--orientations", name)
    return int(max(1, min(cfg.query_chunk, limit // grid.table_bytes - 1)))


@dataclasses.dataclass(frozen=True)
class LookupTable:
    """Ranges ``[rows, cols, O]`` (metres, float32) at the corners of ``grid``."""

    ranges: np.ndarray
    grid: Grid
    build_s: float
    from_cache: bool = False


def build_table(gray: np.ndarray, resolution: float, cfg: RayMatchConfig, name: str = "map",
                grid: Grid | None = None) -> LookupTable:
    """Cast every (corner, orientation) ray of the map's table with :func:`rays.cast_rays`."""
    t0 = time.perf_counter()
    grid = grid or table_grid(gray, resolution, cfg, name)
    check_memory(grid, cfg, name)
    occ = np.asarray(gray) != 255
    n_orn = grid.orientations
    total = grid.rows * grid.cols * n_orn
    thetas = np.arange(n_orn, dtype=np.float64) * (2.0 * math.pi / n_orn)
    max_px = cfg.max_range_m / float(resolution)
    out = np.empty(total, np.float32)

    def cast(start: int, stop: int) -> None:
        flat = np.arange(start, stop)
        cell, orn = np.divmod(flat, n_orn)
        x, y = grid.corner_px(*np.divmod(cell, grid.cols))
        ranges = rays.cast_rays(occ, np.stack([x, y], -1), thetas[orn], max_px)
        out[flat] = np.minimum(ranges * resolution, cfg.max_range_m)

    # chunks of rays (bounded memory), at least one per core: numpy's arithmetic releases the GIL
    workers = min(CAST_THREADS, os.cpu_count() or 1)
    chunk = max(1, min(cfg.cast_chunk, -(-total // workers)))
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        list(pool.map(lambda a: cast(a, min(a + chunk, total)), range(0, total, chunk)))
    return LookupTable(out.reshape(grid.rows, grid.cols, n_orn), grid, time.perf_counter() - t0)


def table_key(gray: np.ndarray, resolution: float, cfg: RayMatchConfig, grid: Grid) -> str:
    """What a table depends on: the map's wall pixels, its resolution, the grid and the range cap."""
    occ = np.ascontiguousarray(np.asarray(gray) != 255)
    h = hashlib.sha1(occ.tobytes())
    h.update(repr((occ.shape, float(resolution), dataclasses.astuple(grid), float(cfg.max_range_m))).encode())
    return h.hexdigest()


def cached_table(gray: np.ndarray, resolution: float, cfg: RayMatchConfig, name: str, grid: Grid,
                 cache_dir: str | None) -> LookupTable:
    """:func:`build_table`, or the table a previous evaluation left in ``cache_dir`` for the same
    map and settings (``evaluate --raymatch-cache``: the oracle and the learned ray matching share
    their tables). Written atomically; an unreadable or mismatching file is rebuilt."""
    if not cache_dir:
        return build_table(gray, resolution, cfg, name, grid)
    path = os.path.join(cache_dir, f"{table_key(gray, resolution, cfg, grid)}.npz")
    shape = (grid.rows, grid.cols, grid.orientations)
    try:
        with np.load(path) as f:
            ranges, build_s = f["ranges"], float(f["build_s"])
        if ranges.shape == shape and ranges.dtype == np.float32:
            return LookupTable(ranges, grid, build_s, from_cache=True)
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):  # a damaged file: rebuild it
        pass
    table = build_table(gray, resolution, cfg, name, grid)
    os.makedirs(cache_dir, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp.npz"
    np.savez(tmp, ranges=table.ranges, build_s=np.float64(table.build_s))
    os.replace(tmp, path)
    return table


# --------------------------------------------------------------------------- matching


def loglik_volume(table: jax.Array, query_rays: jax.Array, offsets: tuple[int, ...], scale: float) -> jax.Array:
    """F3Loc's log-likelihood ``-sum_k |T[r, c, (o + off_k) mod O] - ray_k| / scale`` ``[Q, R, C, O]``
    of ``query_rays [Q, V]`` (left to right) over ``table [R, C, O]`` (padding cells hold ``inf``)."""
    chex.assert_rank([table, query_rays], [3, 2])
    chex.assert_axis_dimension(query_rays, 1, len(offsets))
    cost = jnp.zeros((query_rays.shape[0], *table.shape), jnp.float32)
    for k, off in enumerate(offsets):  # V static rays, not poses
        shifted = jnp.roll(table, -off, axis=-1)
        cost = cost + jnp.abs(shifted[None] - query_rays[:, k, None, None, None])
    return -cost / scale


@functools.partial(jax.jit, static_argnames=("offsets", "scale"))
def match_volume(table: jax.Array, query_rays: jax.Array, offsets: tuple[int, ...], scale: float):
    """Best (flat cell x orientation index, log-likelihood) per query of :func:`loglik_volume`."""
    loglik = loglik_volume(table, query_rays, offsets, scale).reshape(query_rays.shape[0], -1)
    best = jnp.argmax(loglik, axis=-1)
    return best, jnp.take_along_axis(loglik, best[:, None], axis=-1)[:, 0]


def _bucket(n: int) -> int:
    return -(-n // GRID_BUCKET_CELLS) * GRID_BUCKET_CELLS


@dataclasses.dataclass
class MatchTiming:
    """Seconds spent compiling and running the matcher, and the queries matched."""

    compile_s: float = 0.0
    match_s: float = 0.0
    queries: int = 0
    _compiled: dict = dataclasses.field(default_factory=dict)


def localize_rays(table: LookupTable, query_rays: np.ndarray, cfg: RayMatchConfig,
                  timing: MatchTiming | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``[Q, 3]`` (x_px, y_px, theta) and their log-likelihood ``[Q]`` for rays ``[Q, V]``."""
    query_rays = np.asarray(query_rays, np.float32)
    chex.assert_shape(query_rays, (None, cfg.num_rays))
    timing = timing if timing is not None else MatchTiming()
    g = table.grid
    chunk = check_memory(g, cfg)
    padded = np.full((_bucket(g.rows), _bucket(g.cols), g.orientations), np.inf, np.float32)
    padded[:g.rows, :g.cols] = table.ranges
    dev_table = jnp.asarray(padded)
    offsets, scale = ray_offsets(cfg), float(cfg.likelihood_scale)
    key = (padded.shape, chunk, offsets, scale)
    if key not in timing._compiled:
        t0 = time.perf_counter()
        spec = (jax.ShapeDtypeStruct(padded.shape, jnp.float32), jax.ShapeDtypeStruct((chunk, cfg.num_rays), jnp.float32))
        timing._compiled[key] = match_volume.lower(*spec, offsets=offsets, scale=scale).compile()
        timing.compile_s += time.perf_counter() - t0
    fn = timing._compiled[key]
    flat, loglik = [], []
    t0 = time.perf_counter()
    n = len(query_rays)
    for start in range(0, n, chunk):
        part = query_rays[start:start + chunk]
        part = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), 0)]) if len(part) < chunk else part
        best, ll = jax.device_get(fn(dev_table, jnp.asarray(part)))
        flat.append(best), loglik.append(ll)
    timing.match_s += time.perf_counter() - t0
    timing.queries += n
    flat_idx, ll = np.concatenate(flat)[:n], np.concatenate(loglik)[:n]
    cell, orn = np.divmod(flat_idx, g.orientations)
    row, col = np.divmod(cell, padded.shape[1])
    x, y = g.corner_px(row, col)
    theta = orn.astype(np.float64) * (2.0 * math.pi / g.orientations)
    return np.stack([x, y, theta], -1), ll.astype(np.float64)


# --------------------------------------------------------------------------- a split


@dataclasses.dataclass
class RayMatchResult:
    """Ray-matching results of a split (frames in dataset order) and what they cost."""

    frame_ids: np.ndarray  # [N]
    pose: np.ndarray  # [N, 3] px
    true: np.ndarray  # [N, 3] px
    resolution: np.ndarray  # [N]
    loglik: np.ndarray  # [N]
    build_s: list[float]  # per map (a cached table: its build time when it was built)
    table_cells: list[int]  # rows * cols per map
    timing: MatchTiming
    from_cache: int = 0  # maps whose table was read from --raymatch-cache


def localize_split(dataset: FrameDataset, frame_ids: np.ndarray, depth: np.ndarray, cfg: RayMatchConfig,
                   progress: bool = True, cache_dir: str | None = None) -> RayMatchResult:
    """Ray-match frames ``frame_ids`` of ``dataset`` given their depth rows ``[N, D]`` (file order):
    one lookup table per scene, built once (or read from ``cache_dir``, :func:`cached_table`);
    every memory check runs before the first build."""
    frame_ids = np.asarray(frame_ids, np.int64)
    chex.assert_shape(depth, (len(frame_ids), None))
    scene_of = np.array([dataset.locate(int(i))[0] for i in frame_ids], np.int64)
    scenes = list(dict.fromkeys(scene_of.tolist()))
    grids = {}
    for s in scenes:
        sc = dataset.scenes[s]
        grids[s] = table_grid(dataset.maps(s, "gray"), sc.resolution, cfg, sc.map_path)
        check_memory(grids[s], cfg, sc.map_path)
    pose = np.zeros((len(frame_ids), 3))
    loglik = np.zeros(len(frame_ids))
    build_s, cells, timing, from_cache = [], [], MatchTiming(), 0
    for s in tqdm(scenes, desc=f"ray matching {dataset.split}", unit="map", disable=not progress, dynamic_ncols=True):
        sc = dataset.scenes[s]
        table = cached_table(dataset.maps(s, "gray"), sc.resolution, cfg, sc.map_path, grids[s], cache_dir)
        build_s.append(table.build_s), cells.append(table.grid.rows * table.grid.cols)
        from_cache += table.from_cache
        sel = np.nonzero(scene_of == s)[0]
        pose[sel], loglik[sel] = localize_rays(table, depth_to_rays(depth[sel], cfg, sc.layout.ray_sign), cfg, timing)
    true = np.stack([dataset.pose(int(i)) for i in frame_ids])
    res = np.array([dataset.scenes[s].resolution for s in scene_of])
    return RayMatchResult(frame_ids, pose, true, res, loglik, build_s, cells, timing, from_cache)


def oracle_depth(dataset: FrameDataset, frame_ids: np.ndarray) -> np.ndarray:
    """The dataset's true depth rows ``[N, D]`` of ``frame_ids``."""
    widths = {s.depth.shape[1] for s in dataset.scenes}
    if len(widths) != 1 or min(widths) < 2:
        raise InputError(f"the oracle needs depth40 rows of one width (at least 2) in every scene; found widths "
                         f"{sorted(widths)} in {dataset.layout.depth_file}", dataset.root)
    rows = []
    for i in frame_ids:
        s, f = dataset.locate(int(i))
        rows.append(dataset.scenes[s].depth[f])
    return np.stack(rows).astype(np.float64)


def require_depth_head(model, run_dir: str) -> None:
    """Refuse (one line) a stage-1 model without ``model.depth_head``: it predicts no depth40."""
    if not model.config.depth_head:
        raise InputError("this run has no depth head (model.depth_head is off); --method raymatch needs one", run_dir)


def _image_depth(module, image: jax.Array | None, image_grid: jax.Array | None = None) -> jax.Array:
    tokens, _ = module.image_encoder(image, False, image_grid)
    return module.predict_depth(tokens)


@functools.lru_cache(maxsize=4)
def depth_fn(model, from_grid: bool = False) -> Callable:
    """The jitted ``(variables, image [B, H, W, 3]) -> depth40 [B, D]`` of a stage-1 model: only the
    image branch and the depth head run (the map branch does not feed them); ``from_grid``: from
    the photo's ``Stage1Model.image_grid`` instead (computed once for several users of the photo)."""
    if from_grid:
        return jax.jit(lambda variables, grid: model.apply(variables, None, grid, method=_image_depth))
    return jax.jit(lambda variables, image: model.apply(variables, image, method=_image_depth))


def predicted_depth(run_dir: str, config: ml_collections.ConfigDict, model, variables, dataset: FrameDataset,
                    frame_ids: np.ndarray, batch_size: int, progress: bool = True) -> tuple[np.ndarray, float]:
    """The depth head's depth40 ``[N, D]`` for ``frame_ids`` and the seconds it took (jitted, batched)."""
    from cf2loc_jax.models import experiment
    from cf2loc_jax.data.pipeline import stage1_loader

    require_depth_head(model, run_dir)
    fn = depth_fn(model)
    data_cfg = dataclasses.replace(experiment.data_config(config), batch_size=batch_size)
    out = np.zeros((len(frame_ids), model.config.depth_columns))
    where = {int(f): i for i, f in enumerate(frame_ids)}
    spent = 0.0
    bar = tqdm(total=len(frame_ids), desc=f"depth head {dataset.split}", unit="query", disable=not progress,
               dynamic_ncols=True)
    with stage1_loader(dataset, data_cfg, training=False, frames=np.asarray(frame_ids)) as loader:
        for batch in loader:
            t0 = time.perf_counter()
            pred = np.asarray(jax.device_get(fn(variables, jnp.asarray(batch["image"]))))
            spent += time.perf_counter() - t0
            for f, row in zip(batch["frame_id"], pred):
                out[where[int(f)]] = row
            bar.update(len(pred))
    bar.close()
    return out, spent


# --------------------------------------------------------------------------- reports


def summarize(dataset: FrameDataset, result: RayMatchResult, cfg: RayMatchConfig, seed: int = 0,
              depth_s: float | None = None) -> dict[str, Any]:
    """Recalls, errors, chance level, settings and timings (what ``summary.json`` holds)."""
    xy, th = metrics.pose_errors(result.pose, result.true, result.resolution)
    t = result.timing
    timing = {"maps": len(result.build_s), "build_s_per_map": float(np.mean(result.build_s)),
              "build_s_max": float(np.max(result.build_s)), "cells_per_map": float(np.mean(result.table_cells)),
              "match_ms_per_query": 1e3 * t.match_s / max(t.queries, 1), "compile_s": t.compile_s,
              "maps_from_cache": result.from_cache}
    if depth_s is not None:
        timing["depth_ms_per_query"] = 1e3 * depth_s / max(len(result.frame_ids), 1)
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("query_chunk", "cast_chunk")}
    return {"raymatch": metrics.summary(xy, th), "chance": metrics.chance_level(dataset, result.frame_ids, seed),
            "timing": timing, "settings": settings}


def results_markdown(summary: dict, title: str, method: str) -> str:
    """``results.md``: both recall conventions, chance, errors, table settings and timings."""
    r, t, s = summary["raymatch"], summary["timing"], summary["settings"]
    row = ("Ray matching, true depth40 (oracle, F3Loc's GT rays)" if method == METHOD_ORACLE
           else "Ray matching, depth40 from the depth head")
    rows = {row: r}
    depth = (f" Depth head: {t['depth_ms_per_query']:.2f} ms per query." if "depth_ms_per_query" in t else "")
    cached = (f" {t['maps_from_cache']} of the {t['maps']} tables were read from the cache (their build times are "
              f"those of the first build)." if t.get("maps_from_cache") else "")
    lines = [f"# {title}", "", "Official convention (error <= threshold), %:", "", metrics.table(rows, "le"), "",
             "F3Loc / SemRayLoc convention (error < threshold), %:", "", metrics.table(rows, "lt"), "",
             f"Chance level (uniform random pose in free space): {summary['chance']['recall_le_1m']:.1f}% at 1 m, "
             f"{summary['chance']['recall_le_1m_30deg']:.1f}% at 1 m + 30° "
             f"(free space: {summary['chance']['free_space']}).", "",
             f"Median error {r['median_xy_m']:.2f} m / {r['median_theta_deg']:.1f}°.", "",
             f"Lookup table: {s['grid_step_m']:g} m cell corners x {s['orientations']} orientations, {s['num_rays']} "
             f"rays {s['ray_step_deg']:g}° apart, ranges truncated at {s['max_range_m']:g} m, likelihood "
             f"exp(-L1 / {s['likelihood_scale']:g}). Built in {t['build_s_per_map']:.2f} s per map on average "
             f"(max {t['build_s_max']:.2f} s, {t['maps']} maps, {t['cells_per_map']:.0f} cells per map); matching "
             f"{t['match_ms_per_query']:.2f} ms per query (compilation {t['compile_s']:.1f} s, not counted).{depth}{cached}", ""]
    return "\n".join(lines)


def write_outputs(out_dir: str, dataset: FrameDataset, result: RayMatchResult, summary: dict, title: str,
                  method: str) -> None:
    """``predictions.jsonl`` (the same records as CF2Loc's evaluate, the single mode being the
    ray-matching pose with F3Loc's likelihood as its density), ``summary.json``, ``results.md``."""
    os.makedirs(out_dir, exist_ok=True)
    pose = result.pose.astype(np.float32)
    n = len(result.frame_ids)
    p = Predictions(result.frame_ids, pose, result.true, result.resolution, pose[:, None], pose[:, None],
                    np.exp(result.loglik)[:, None], np.ones((n, 1), bool),
                    np.full(n, 1e3 * result.timing.match_s / max(result.timing.queries, 1)))
    tmp = os.path.join(out_dir, "predictions.jsonl.tmp")
    with open(tmp, "w") as f:
        for rec, ll in zip(prediction_records(dataset, p), result.loglik):
            f.write(json.dumps({**rec, "method": method, "log_likelihood": float(ll)}) + "\n")
    os.replace(tmp, os.path.join(out_dir, "predictions.jsonl"))
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2, sort_keys=True)
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write(results_markdown(summary, title, method))


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ray-matching flags of ``evaluate``."""
    g = parser.add_argument_group("ray matching (--method raymatch / raymatch_oracle)")
    g.add_argument("--config", help="experiment config file naming the dataset (raymatch_oracle without --checkpoint)")
    g.add_argument("--grid-step", type=float, default=F3LOC_GRID_STEP_M, help="lookup-table cell size in metres (F3Loc 0.1)")
    g.add_argument("--orientations", type=int, default=F3LOC_ORIENTATIONS,
                   help="lookup-table headings, a multiple of 36 (F3Loc 36)")
    g.add_argument("--raymatch-memory-gib", type=float, default=DEFAULT_MEMORY_LIMIT_GIB,
                   help="refuse lookup tables (plus one query's volume) larger than this")
    g.add_argument("--raymatch-cache", metavar="DIR",
                   help="keep the lookup tables in DIR and reuse them (same map and settings)")


def evaluate_cli(args: argparse.Namespace, overrides: tuple[str, ...],
                 error: Callable[[str], None], out_dir: str) -> tuple[dict, str]:
    """``evaluate --method raymatch[_oracle]``, written to ``out_dir``: returns the summary and its Markdown."""
    from cf2loc_jax.core import configlib
    from cf2loc_jax.models import experiment
    from cf2loc_jax.weights import checkpoints
    from cf2loc_jax.localization.inference import load_stage1

    cfg = RayMatchConfig(grid_step_m=args.grid_step, orientations=args.orientations,
                         memory_limit_gib=args.raymatch_memory_gib)
    if args.raymatch_cache:
        validate.output_dir(args.raymatch_cache, "--raymatch-cache")
    model = variables = None
    if args.method == METHOD_LEARNED:
        if not args.checkpoint:
            error("--method raymatch needs --checkpoint (a stage-1 run with a depth head)")
        config, model, variables, _ = load_stage1(args.checkpoint, overrides)
        require_depth_head(model, args.checkpoint)
    elif args.checkpoint:
        config = configlib.apply_overrides(checkpoints.read_config(args.checkpoint), overrides)
    elif args.config:
        config = configlib.load(args.config, overrides)
    else:
        config = configlib.apply_overrides(experiment.stage1_base(), overrides)
    progress = not args.no_progress
    dataset = experiment.open_split(config, args.split, progress)
    limit = args.max_queries or config.eval.max_queries
    frame_ids = np.arange(len(dataset) if not limit else min(limit, len(dataset)))
    depth_s = None
    if args.method == METHOD_ORACLE:
        depth = oracle_depth(dataset, frame_ids)
    else:
        depth, depth_s = predicted_depth(args.checkpoint, config, model, variables, dataset, frame_ids,
                                         args.batch_size or config.eval.batch_size, progress)
    result = localize_split(dataset, frame_ids, depth, cfg, progress, args.raymatch_cache)
    summary = summarize(dataset, result, cfg, config.eval.seed, depth_s)
    summary.update(split=args.split, method=args.method)
    title = f"{config.dataset.layout} {args.split} split, {args.method}"
    write_outputs(out_dir, dataset, result, summary, title, args.method)
    return summary, results_markdown(summary, title, args.method)
