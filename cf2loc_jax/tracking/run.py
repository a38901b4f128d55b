"""Run the trackers over sequences: CF2Loc tracking and the two histogram filters, batched over
sequences (one jitted call per frame index for a chunk of sequences of one length), with the
per-frame wall time of each call."""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Callable, Iterator

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from cf2loc_jax.core.errors import InputError
from cf2loc_jax.data.pipeline import stage1_loader
from cf2loc_jax.data.sequences import Sequence, SequenceDataset
from cf2loc_jax.data.transforms import refiner_source
from cf2loc_jax.evaluation import raymatch
from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.localization.inference import LoadedRun, SamplerConfig
from cf2loc_jax.models import experiment
from cf2loc_jax.models.stage1 import Stage1Model
from cf2loc_jax.tracking import histogram, particle

CF2LOC = "cf2loc"
HIST_LEARNED = "histogram_raymatch"
HIST_ORACLE = "histogram_raymatch_oracle"
METHODS = (CF2LOC, HIST_LEARNED, HIST_ORACLE)


@dataclasses.dataclass
class Tracks:
    """One method's per-frame results for ``S`` sequences of ``F`` frames (pixels, internal poses)."""

    names: list[str]
    true: np.ndarray  # [S, F, 3]
    resolution: np.ndarray  # [S]
    pose: np.ndarray  # [S, F, 3]: the estimate (CF2Loc: after the refiner)
    coarse: np.ndarray  # [S, F, 3]: CF2Loc before the refiner (= pose for the filters)
    confidence: np.ndarray  # [S, F]
    num_modes: np.ndarray  # [S, F]
    frame_ms: np.ndarray  # [S, F]: the frame's share of its batched call's wall time
    kidnap: np.ndarray  # [S]: the jump frame, -1 for none
    symmetric: np.ndarray  # [S] bool: the house is a symmetric twin (scene.json symmetry)
    particles: np.ndarray | None = None  # [S, F, N, 3]: CF2Loc's particles after each frame (keep_particles)
    lengths: np.ndarray | None = None  # [S]: each walk's frames (F = the longest; later frames are padding)

    def __post_init__(self):
        if self.lengths is None:
            self.lengths = np.full(len(self.names), self.pose.shape[1], np.int64)

    @property
    def valid(self) -> np.ndarray:
        """``[S, F]``: the frame is one of the walk's (not padding of a shorter walk)."""
        return np.arange(self.pose.shape[1])[None, :] < np.asarray(self.lengths)[:, None]

    @property
    def has_truth(self) -> np.ndarray:
        """``[S]``: every frame of the walk has a true pose (the others are not scored)."""
        return np.all(np.isfinite(self.true).all(-1) | ~self.valid, axis=1)


def free_space(gray: np.ndarray, scene_dir: str, resolution: float) -> np.ndarray:
    """Where a tracked camera may stand ``[H, W]``, without the truth: the rooms of the scene's
    floorplan JSON and the door passages between them (:func:`floorplan.room_free_space`) when
    it has one, else the white pixels not connected to the raster's border (the inside of the
    house). :func:`cf2loc_jax.data.sequences.free_space` checks recorded poses instead, and may
    use them."""
    plan = floorplan.scene_plan_path(scene_dir)
    if plan is not None:
        fp = floorplan.Floorplan.from_json(plan, validate=False)
        fp = fp if math.isclose(fp.resolution, resolution) else fp.with_resolution(resolution)
        if (fp.height_px, fp.width_px) == gray.shape:
            return floorplan.room_free_space(fp, gray)
    flood = (gray == 255).astype(np.uint8)
    h, w = gray.shape
    mask = np.zeros((h + 2, w + 2), np.uint8)
    for r, c in ((0, 0), (0, w - 1), (h - 1, 0), (h - 1, w - 1)):
        if flood[r, c] == 1:
            cv2.floodFill(flood, mask, (c, r), 2)
    return flood == 1


def pad_stack(arrays: list[np.ndarray], fill, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Rasters ``[H_i, W_i, ...]`` stacked ``[n, H, W, ...]``, padded with ``fill``; ``(H, W)`` is
    ``shape`` (at least the largest raster) or the largest raster's."""
    h = max(a.shape[0] for a in arrays)
    w = max(a.shape[1] for a in arrays)
    if shape is not None:
        if shape[0] < h or shape[1] < w:
            raise ValueError(f"pad_stack: shape {shape} is smaller than the largest raster ({h}, {w})")
        h, w = shape
    out = np.full((len(arrays), h, w, *arrays[0].shape[2:]), fill, arrays[0].dtype)
    for i, a in enumerate(arrays):
        out[i, :a.shape[0], :a.shape[1]] = a
    return out


def _chunks(seqs: list[Sequence], batch: int, sizes: list[int]) -> Iterator[list[int]]:
    """Indices of sequences with one length and resolution, at most ``batch`` at a time in chunks
    of even size, in order of ``sizes`` (the maps' areas): the histogram filter's grids are padded to the chunk's largest, and
    its cost grows with their area, so small homes go with small homes."""
    groups: dict[tuple[int, float], list[int]] = {}
    for i, s in enumerate(seqs):
        groups.setdefault((len(s.frame_ids), float(s.resolution)), []).append(i)
    for idx in groups.values():
        idx = sorted(idx, key=lambda i: sizes[i])
        size = -(-len(idx) // -(-len(idx) // batch))  # even chunks (18 walks: 9 + 9, not 16 + 2): fewer compiles
        for start in range(0, len(idx), size):
            yield idx[start:start + size]


RASTER_BUCKET_PX = 256  # CF2Loc's rasters are padded to a multiple of this: one compiled shape per call
GRID_BUCKET_CELLS = 64  # and its lookup tables (the raymatch likelihood) to a multiple of this


def padded_shape(arrays: list[np.ndarray], bucket: int = RASTER_BUCKET_PX) -> tuple[int, int]:
    """The ``(H, W)`` every chunk's CF2Loc inputs share (rasters, lookup tables): the largest of
    ``arrays``, rounded up to a multiple of ``bucket`` (the particle filter's cost does not grow
    with it; each new shape would compile the tracker again, ~10 s on a CPU)."""
    def up(n: int) -> int:
        return -(-n // bucket) * bucket
    return up(max(a.shape[0] for a in arrays)), up(max(a.shape[1] for a in arrays))


@functools.lru_cache(maxsize=8)
def _cf2loc_fn(stage1, refiner, sampler: SamplerConfig, cfg: particle.TrackerConfig, map_resolution: float,
               ray_sign: int):
    return jax.jit(functools.partial(particle.track_frame, stage1, refiner, sampler=sampler, cfg=cfg,
                                     map_resolution=map_resolution, ray_sign=ray_sign))


@functools.lru_cache(maxsize=8)
def _image_grid_fn(stage1):
    return jax.jit(lambda variables, image: stage1.apply(variables, image, method=Stage1Model.image_grid))


@functools.lru_cache(maxsize=8)
def _histogram_fn(cfg: histogram.HistogramConfig):
    return jax.jit(functools.partial(histogram.filter_frame, cfg=cfg))


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, 1e3 * (time.perf_counter() - t0)


PhotoInput = Callable[[str], np.ndarray]  # photo path -> model input (localization.localize.PhotoConverter)


def _photo_path(frames, index: int) -> str:
    s, f = frames.locate(index)
    return frames.scenes[s].image_paths[f]


def _frames(ds: SequenceDataset, run: LoadedRun, chunk: list[int], batch_size: int,
            photo: PhotoInput | None = None) -> Iterator[dict]:
    """The stage-1 batches of frame 0, 1, ... of the chunk's sequences (rows in chunk order); with
    ``photo``, each image is ``photo(path)`` (converted to the model's camera) instead of the resize."""
    seqs = [ds.sequences[i] for i in chunk]
    order = np.stack([s.frame_ids for s in seqs], axis=1).reshape(-1)  # frame-major
    data_cfg = dataclasses.replace(experiment.data_config(run.config), batch_size=len(seqs))
    with stage1_loader(ds.frames, data_cfg, training=False, frames=order) as loader:
        for k, batch in enumerate(loader):
            want = order[k * len(seqs):(k + 1) * len(seqs)]
            if not np.array_equal(np.asarray(batch["frame_id"]), want):
                raise InputError("the frame loader changed the order of a sequence's frames", ds.frames.root)
            if photo is not None:
                batch = dict(batch, image=np.stack([photo(_photo_path(ds.frames, int(i))) for i in want]))
            yield batch
            if k + 1 == len(seqs[0].frame_ids):
                return


def run_sequences(ds: SequenceDataset, run: LoadedRun, methods: tuple[str, ...], cfg: particle.TrackerConfig,
                  hcfg: histogram.HistogramConfig, batch_size: int = 16, seed: int = 0,
                  raymatch_cache: str | None = None, progress: bool = True,
                  keep_particles: bool = False, photo: PhotoInput | None = None) -> dict[str, Tracks]:
    """Track every sequence of ``ds`` with each of ``methods`` (:data:`METHODS`); ``keep_particles``
    also returns CF2Loc's particles after every frame (for pictures); ``photo``: see :func:`_frames`."""
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise InputError(f"unknown tracking method(s) {sorted(unknown)}; expected some of {', '.join(METHODS)}")
    ray_cf2loc = CF2LOC in methods and cfg.likelihood == "raymatch"
    if HIST_LEARNED in methods or ray_cf2loc:
        raymatch.require_depth_head(run.stage1, ds.frames.root)
    seqs = ds.sequences
    n_frames = max(len(s.frame_ids) for s in seqs)
    shape = (len(seqs), n_frames)
    out = {m: {"pose": np.zeros((*shape, 3)), "coarse": np.zeros((*shape, 3)), "confidence": np.zeros(shape),
               "num_modes": np.zeros(shape, np.int32), "frame_ms": np.zeros(shape)} for m in methods}
    if keep_particles and CF2LOC in methods:
        out[CF2LOC]["particles"] = np.zeros((*shape, cfg.num_particles, 3))
    sampler = SamplerConfig.from_config(run.config)
    variables = {"stage1": run.stage1_vars, "refiner": run.refiner_vars}
    representation = run.refiner.config.representation if run.two_stage else "gray"
    # CF2Loc and the depth head read the same photo features: computed once a frame, each method's
    # frame time includes them
    shared = CF2LOC in methods and HIST_LEARNED in methods
    depth = raymatch.depth_fn(run.stage1, from_grid=shared) if HIST_LEARNED in methods else None
    layout_sign = ds.frames.layout.ray_sign
    fill = 255.0 if representation == "gray" else float(floorplan.LABEL_OTHER)
    grays = [ds.frames.maps(s.scene_index, "gray") for s in seqs]
    frees = [free_space(g, ds.frames.scenes[s.scene_index].dir, float(s.resolution)) for g, s in zip(grays, seqs)]
    fulls = [refiner_source(ds.frames, s.scene_index, representation)[..., None].astype(np.float32) for s in seqs]
    tables = None
    if HIST_LEARNED in methods or HIST_ORACLE in methods or ray_cf2loc:
        rcfg = hcfg.raymatch
        tables = []
        for g, s in zip(grays, seqs):
            name = ds.frames.scenes[s.scene_index].name
            grid = raymatch.table_grid(g, float(s.resolution), rcfg, name)
            tables.append(raymatch.cached_table(g, float(s.resolution), rcfg, name, grid, raymatch_cache))
    bar = tqdm(total=sum(len(s.frame_ids) for s in seqs), desc=f"track {ds.frames.split}", unit="frame",
               disable=not progress, dynamic_ncols=True)
    padded = padded_shape(fulls)
    cf_grid_shape = None if tables is None else padded_shape([t.ranges for t in tables], GRID_BUCKET_CELLS)
    for chunk in _chunks(seqs, batch_size, [g.size for g in grays]):  # the filter's tables padded to the chunk's largest
        cs = [seqs[i] for i in chunk]
        res = float(cs[0].resolution)
        full = pad_stack([fulls[i] for i in chunk], fill, padded)
        free = pad_stack([frees[i] for i in chunk], False, padded)
        grids = cf_grids = None
        if HIST_LEARNED in methods or HIST_ORACLE in methods:
            grids = histogram.stack_grids([tables[i] for i in chunk], [frees[i] for i in chunk])
        if ray_cf2loc:  # CF2Loc's lookups do not grow with the grid: one padded shape, one compile
            cf_grids = histogram.stack_grids([tables[i] for i in chunk], [frees[i] for i in chunk], cf_grid_shape)
        fn = _cf2loc_fn(run.stage1, run.refiner if run.two_stage else None, sampler, cfg, res, layout_sign)
        hfn = _histogram_fn(hcfg)
        state, beliefs = None, {m: None for m in (HIST_LEARNED, HIST_ORACLE)}
        res_b = jnp.full((len(cs),), res, jnp.float32)
        for k, batch in enumerate(_frames(ds, run, chunk, batch_size, photo)):
            odo_m = None if k == 0 else jnp.asarray(np.stack([s.odometry[k - 1] for s in cs]), jnp.float32)
            image = jnp.asarray(batch["image"])
            grid, grid_ms = _timed(_image_grid_fn(run.stage1), run.stage1_vars, image) if shared else (None, 0.0)
            if CF2LOC in methods:
                inputs = particle.FrameInputs(image, jnp.asarray(batch["floorplan"]),
                                              jnp.asarray(batch["wh"]), jnp.asarray(batch["resolution"]),
                                              jnp.asarray(full), jnp.asarray(free), cf_grids, grid)
                odo_px = None if odo_m is None else odo_m.at[:, :2].divide(res)
                key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), k), chunk[0])
                (state, fo), ms = _timed(fn, variables, state, odo_px, inputs, key)
                ms += grid_ms
                rec = out[CF2LOC]
                rec["pose"][chunk, k], rec["coarse"][chunk, k] = np.asarray(fo.pose), np.asarray(fo.coarse)
                rec["confidence"][chunk, k] = np.asarray(fo.confidence)
                rec["num_modes"][chunk, k] = np.asarray(fo.num_modes)
                rec["frame_ms"][chunk, k] = ms / len(cs)
                if "particles" in rec:
                    rec["particles"][chunk, k] = np.asarray(state.particles)
            for m in (HIST_LEARNED, HIST_ORACLE):
                if m not in methods:
                    continue
                t0 = time.perf_counter()
                if m == HIST_ORACLE:
                    d = np.asarray(batch["depth"])
                else:
                    d = np.asarray(jax.device_get(depth(run.stage1_vars, image if grid is None else grid)))
                rays = jnp.asarray(raymatch.depth_to_rays(d, hcfg.raymatch, layout_sign), jnp.float32)
                beliefs[m], pose, conf = jax.block_until_ready(hfn(beliefs[m], odo_m, rays, grids, res_b))
                ms = 1e3 * (time.perf_counter() - t0)  # the depth head and the rays count too
                ms += grid_ms if m == HIST_LEARNED else 0.0
                rec = out[m]
                rec["pose"][chunk, k] = rec["coarse"][chunk, k] = np.asarray(pose)
                rec["confidence"][chunk, k] = np.asarray(conf)
                rec["num_modes"][chunk, k] = 1
                rec["frame_ms"][chunk, k] = ms / len(cs)
            bar.update(len(cs))
    bar.close()
    true = np.full((*shape, 3), np.nan)  # walks of different lengths: NaN after a walk's last frame
    for i, s in enumerate(seqs):
        true[i, :len(s.frame_ids)] = s.true_poses
    common = dict(names=[s.name for s in seqs], true=true, resolution=np.array([s.resolution for s in seqs]),
                  kidnap=np.array([-1 if s.kidnap_frame is None else s.kidnap_frame for s in seqs]),
                  symmetric=np.array([s.symmetric for s in seqs], bool),
                  lengths=np.array([len(s.frame_ids) for s in seqs], np.int64))
    return {m: Tracks(**common, **out[m]) for m in methods}
