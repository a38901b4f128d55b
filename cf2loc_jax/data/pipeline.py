"""Stage-1 and stage-2 batch streams on grain, deterministic and resumable.

A stream is a grain ``MapDataset`` of batches, so batch ``b`` is a pure function of the seed
and ``b``:

* training: ``range(N).shuffle(seed).repeat()`` -- grain shuffles each epoch ``e`` (``N``
  consecutive stream positions) with seed ``seed + e``, so orders differ across epochs and
  agree across runs -- then ``random_map`` (augmentation and jitter drawn from a generator
  keyed by the seed and the stream position) and ``batch`` (full batches; a batch may span an
  epoch boundary);
* evaluation: ``range(N)`` in order, one pass, no augmentation; stage-2 candidates are drawn
  with ``refiner_eval_seed`` so every evaluation sees the same ones, from a generator keyed by
  the frame id (not the stream position: a frame gets the same candidate in any subset or
  process's share of a split; for the whole split the two agree).

In a multi-process run each process reads only its rows of every global batch
(``shard=(i, n)``: rows ``[i * B/n, (i + 1) * B/n)`` of batch ``b``, the same stream positions
an unsharded loader puts there), so the global batches are those of one process, whatever ``n``.

The iterator's state is the number of (global) batches it has handed out (plus what identifies the
stream); a loader built with that state slices the stream there and yields exactly the batches
the first one would have yielded next, whatever the number of workers. Worker processes (grain
``mp_prefetch``) run the NumPy/PIL/OpenCV transforms of :mod:`cf2loc_jax.data.transforms`;
they import JAX (grain does) but never run it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Iterator

import chex
import grain
import numpy as np

from cf2loc_jax.data import feature_cache
from cf2loc_jax.data.config import DataConfig
from cf2loc_jax.data.layouts import FrameDataset
from cf2loc_jax.data.transforms import Stage1Transform, Stage2Transform
from cf2loc_jax.core.errors import InputError

STATE_FORMAT = "cf2loc-data-iterator"
STATE_VERSION = 1
NUM_LABELS = 5


def batch_spec(cfg: DataConfig, stage: int, num_rays: int,
               cached: tuple[int, ...] | None = None) -> dict[str, tuple[tuple[int, ...], Any]]:
    """Per-sample shape (without the batch axis) and dtype of every field of a batch; with
    ``cached`` (a feature cache's per-frame shape) the cached field replaces ``image``."""
    h, w = cfg.image_size
    m = max(cfg.pad_to_multiple, 1)
    image = {"image": ((h + -h % m, w + -w % m, 3), np.float32)}
    if cached is not None:
        image = {feature_cache.FIELDS[stage]: (tuple(cached), np.float32)}
    common = {
        **image,
        "pose": ((3,), np.float32),
        "wh": ((2,), np.float32),
        "resolution": ((), np.float32),
        "rot_k": ((), np.int32),
        "frame_id": ((), np.int32),
    }
    if stage == 1:
        c = 1 if cfg.floorplan_representation == "gray" else NUM_LABELS
        return {**common, "floorplan": ((*cfg.floorplan_size, c), np.float32), "depth": ((num_rays,), np.float32)}
    c = 1 if cfg.refiner_representation == "gray" else NUM_LABELS
    s = cfg.refiner_crop_out_size
    return {**common, "local_map": ((s, s, c), np.float32), "candidate": ((3,), np.float32),
            "target_dxy_m": ((2,), np.float32), "target_dtheta": ((), np.float32), "score_target": ((), np.float32),
            "residual_weight": ((), np.float32)}


@dataclasses.dataclass(frozen=True)
class FrameKeyedRandomMap:
    """``transform(frame_id, rng)`` with the generator grain's ``random_map`` gives stream
    position ``frame_id`` (the same draws for the whole split, independent of position otherwise)."""

    transform: Callable[[Any, np.random.Generator], dict]
    seed: int

    def __call__(self, frame_id) -> dict:
        return self.transform(frame_id, grain.experimental.RngPool(self.seed).acquire_rng(int(frame_id)))


class BatchLoader:
    """Iterator over stage-1 or stage-2 batches (dicts of NumPy arrays) of a :class:`FrameDataset`.

    ``training`` defaults to ``dataset.split == "train"`` (the official loaders augment the
    train split only). Use as a context manager, or call :meth:`close`, to stop the workers.
    """

    def __init__(self, dataset: FrameDataset, config: DataConfig, stage: int, training: bool | None = None,
                 state: dict | None = None, frames: np.ndarray | None = None, shard: tuple[int, int] = (0, 1)):
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage}")
        index, count = shard
        if not 0 <= index < count or config.batch_size % count:
            raise ValueError(f"shard {index} of {count} does not split batches of {config.batch_size}")
        self.dataset = dataset
        self.config = config
        self.stage = stage
        self.training = dataset.split == "train" if training is None else bool(training)
        if count > 1 and not (self.training or config.drop_remainder_eval):
            raise ValueError("a sharded loader needs full batches (training or data.drop_remainder_eval)")
        self.shard = (int(index), int(count))
        # The frame ids the stream draws from (all, or a subset such as a validation subset).
        self.frames = np.arange(len(dataset)) if frames is None else np.asarray(frames, np.int64)
        self.num_frames = len(self.frames)
        self._num_rays = int(dataset.scenes[0].depth.shape[1])
        if any(s.depth.shape[1] != self._num_rays for s in dataset.scenes):
            raise InputError("scenes have depth rows of different lengths; cannot batch them", dataset.root)
        self.features = None  # the training stream reads the frozen image path from the cache
        if self.training and config.feature_cache:
            store = feature_cache.FeatureStore.open(config.feature_cache)
            # Every shard's sha256 before the first step: a swapped or altered shard is one line, not
            # wrong features (or a reader's hash error steps later).
            self.features = store.split(dataset.split, len(dataset), feature_cache.frames_sha256(dataset),
                                        verify=True)
        self._spec = batch_spec(config, stage, self._num_rays, None if self.features is None else self.features.shape)
        self._batches = self._build()
        self._next = 0
        self._iter: Iterator | None = None
        if state is not None:
            self.set_state(state)

    # ------------------------------------------------------------------ stream

    def _build(self) -> grain.MapDataset:
        cfg = self.config
        transform_cls = Stage1Transform if self.stage == 1 else Stage2Transform
        transform = transform_cls(self.dataset, cfg, self.training, self.features)
        ds = grain.MapDataset.source(self.frames)
        if self.training:
            ds = ds.shuffle(seed=cfg.seed).repeat().random_map(transform, seed=cfg.seed)
        else:
            ds = ds.map(FrameKeyedRandomMap(transform, cfg.refiner_eval_seed if self.stage == 2 else cfg.seed))
        index, count = self.shard
        if count == 1:
            return ds.batch(cfg.batch_size, drop_remainder=self.training or cfg.drop_remainder_eval)
        # Global batch b = local batches b * count .. b * count + count - 1; this shard takes one.
        return ds.batch(cfg.batch_size // count, drop_remainder=True)[index::count]

    def _start(self) -> Iterator:
        cfg = self.config
        ds = self._batches[self._next:] if self._next else self._batches
        it = ds.to_iter_dataset(grain.ReadOptions(num_threads=cfg.read_threads, prefetch_buffer_size=cfg.worker_buffer_size))
        if cfg.num_workers > 0:
            it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=cfg.num_workers,
                                                             per_worker_buffer_size=cfg.worker_buffer_size))
        return iter(it)

    def __iter__(self) -> "BatchLoader":
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self._iter is None:
            self._iter = self._start()
        batch = next(self._iter)
        # Copies, so grain's shared memory is freed now, not when (or after) the caller drops them.
        out = {k: np.array(v) for k, v in batch.items()}
        del batch
        self._check(out)
        self._next += 1
        return out

    def _check(self, batch: dict[str, np.ndarray]) -> None:
        chex.assert_equal(set(batch), set(self._spec))
        n = batch["pose"].shape[0]
        for key, (shape, dtype) in self._spec.items():
            chex.assert_shape(batch[key], (n, *shape))
            chex.assert_type(batch[key], dtype)

    # ------------------------------------------------------------------ bookkeeping

    @property
    def steps_per_epoch(self) -> int:
        """Batches per epoch: ``N // B`` for training, ``ceil(N / B)`` (or floor) for evaluation."""
        b = self.config.batch_size
        if self.training or self.config.drop_remainder_eval:
            return self.num_frames // b
        return math.ceil(self.num_frames / b)

    @property
    def epoch(self) -> int:
        """Epoch of the next batch's first sample."""
        return self._next * self.config.batch_size // self.num_frames

    def _identity(self) -> dict[str, Any]:
        cfg = self.config
        return {"stage": self.stage, "training": self.training, "split": self.dataset.split,
                "num_frames": self.num_frames, "batch_size": cfg.batch_size, "seed": cfg.seed,
                "refiner_eval_seed": cfg.refiner_eval_seed}

    def get_state(self) -> dict[str, Any]:
        """A small JSON-able dict: save it with the checkpoint, pass it back to resume."""
        return {"format": STATE_FORMAT, "version": STATE_VERSION, **self._identity(),
                "next_batch": self._next, "epoch": self.epoch}

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from ``state`` (from :meth:`get_state` of a loader over the same stream)."""
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT or state.get("version") != STATE_VERSION:
            raise InputError(f"not a {STATE_FORMAT} v{STATE_VERSION} state: {str(state)[:80]}")
        mine = self._identity()
        differ = [f"{k}: saved {state.get(k)!r}, now {v!r}" for k, v in mine.items() if state.get(k) != v]
        if differ:
            raise InputError("iterator state is from a different data stream (" + "; ".join(differ) + ")")
        nxt = state.get("next_batch")
        if not isinstance(nxt, int) or nxt < 0:
            raise InputError(f"iterator state has a bad next_batch: {nxt!r}")
        self.close()
        self._next = nxt

    def close(self) -> None:
        """Stop the worker processes (a later ``next`` starts new ones where this one stopped)."""
        it, self._iter = self._iter, None
        if it is not None and hasattr(it, "close"):
            it.close()

    def __enter__(self) -> "BatchLoader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def stage1_loader(dataset: FrameDataset, config: DataConfig, training: bool | None = None,
                  state: dict | None = None, frames: np.ndarray | None = None,
                  shard: tuple[int, int] = (0, 1)) -> BatchLoader:
    """Stage-1 batches: ``image``, ``floorplan``, ``pose``, ``wh``, ``depth``, ``resolution``,
    ``rot_k``, ``frame_id`` (see :func:`batch_spec`); ``frames`` restricts the stream to those ids;
    ``shard=(i, n)`` yields only this process's rows of each batch."""
    return BatchLoader(dataset, config, 1, training, state, frames, shard)


def stage2_loader(dataset: FrameDataset, config: DataConfig, training: bool | None = None,
                  state: dict | None = None, frames: np.ndarray | None = None,
                  shard: tuple[int, int] = (0, 1)) -> BatchLoader:
    """Stage-2 batches: ``image``, ``local_map``, ``pose``, ``candidate``, ``wh``,
    ``target_dxy_m``, ``target_dtheta``, ``score_target``, ``resolution``, ``rot_k``, ``frame_id``
    (``shard`` as :func:`stage1_loader`)."""
    return BatchLoader(dataset, config, 2, training, state, frames, shard)
