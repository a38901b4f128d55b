"""Build the feature cache of a config's frozen image path, and check one before training reads it.

Stage 1 (``freeze_image_backbone``, the official setting): the backbone's features resized to the
token grid (``Stage1Model.image_grid``, DA-V2 ViT-S: 6 x 40 x 384), the input of the first trained
layer. Stage 2 (the refiner reads the frozen stage-1 image tokens): ``Stage1Model.encode_image``
(6 x 40 x d). Nothing downstream of that point changes: the rot90 augmentation turns the map and
the pose, never the photo. The fingerprint names everything the features depend on: the frozen
weights (sha256 of their bytes), the image pipeline, the token grid and, per split, the frames
(their relative paths and file sizes). :mod:`cf2loc_jax.data.feature_cache` is the store.

``python -m cf2loc_jax.cache build --config CONFIG --out DIR [--split train,val] [--dtype bfloat16]``,
then train with ``--config.data.feature_cache=DIR``; ``cache check DIR`` verifies the checksums.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from typing import Any, Callable

import grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm import tqdm

from cf2loc_jax.core import configlib, runtime, validate
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli
from cf2loc_jax.data.feature_cache import DTYPES, FeatureStore, SplitFeatures, StoreWriter, frames_sha256
from cf2loc_jax.data.layouts import FrameDataset
from cf2loc_jax.data.transforms import prepare_image
from cf2loc_jax.models import experiment
from cf2loc_jax.models.stage1 import Stage1Model
from cf2loc_jax.training.init import initial_variables, with_stage1

IMAGE_FIELDS = ("image_size", "image_mean", "image_std", "pad_to_multiple")


def check_cacheable(config: ml_collections.ConfigDict) -> None:
    """Refuse a config whose photo path is trained (then its features are not constant)."""
    if config.stage == 1 and not config.model.freeze_image_backbone:
        raise InputError("model.freeze_image_backbone is False: the image backbone is trained, so its features "
                         "change every step and a feature cache cannot serve this config")
    if config.stage == 2 and config.model.get("own_image_branch", False):
        raise InputError("model.own_image_branch is True: the refiner trains its own image branch, so a feature "
                         "cache cannot serve this config")


def tree_sha256(tree: Any) -> str:
    """sha256 over the leaves' paths, shapes, dtypes and bytes."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}:{a.shape}:{a.dtype}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@dataclasses.dataclass
class FrozenPath:
    """The frozen image path of a config: a jitted ``fn(images [B, H, W, 3]) -> [B, *shape]``,
    the per-frame shape and the fingerprint; for a refiner on a frozen stage 1, also ``from_grid``,
    the same tokens from the stage-1 run's cached image grid."""

    fn: Callable[[jax.Array], jax.Array]
    shape: tuple[int, ...]
    fingerprint: dict
    from_grid: Callable[[jax.Array], jax.Array] | None = None


def _stage1_weights(config: ml_collections.ConfigDict):
    model = experiment.build_model(config)
    variables, _ = initial_variables(model, config, jax.random.PRNGKey(config.seed))
    return model, variables


def fingerprint(config: ml_collections.ConfigDict, model: Stage1Model, frozen_params: Any,
                precision: str) -> dict:
    """What the cached features depend on (without the split's frames): the frozen weights, the
    architecture of the frozen path (``model``'s, the stage-1 model for a refiner), the image pipeline."""
    c = model.config
    # not architecture: the precision (said below) and how the attention is chunked (the same rows)
    vit = {k: v for k, v in dataclasses.asdict(c.vit).items() if k not in ("matmul_dtype", "attention_query_chunk")}
    return {"kind": "stage1 image grid" if config.stage == 1 else "stage-1 image tokens",
            "image_backbone": c.image_backbone, "token_grid": list(c.image_token_grid), "vit": vit,
            "image_branch": None if config.stage == 1 else {"feature_dim": c.feature_dim, "num_heads": c.num_heads,
                                                             "image_layers": c.image_layers},
            "precision": precision,
            "weights_sha256": tree_sha256(frozen_params),
            **{f: list(v) if isinstance(v, tuple) else v
               for f, v in dataclasses.asdict(experiment.data_config(config)).items() if f in IMAGE_FIELDS}}


def frozen_path(config: ml_collections.ConfigDict, stage1: tuple | None = None,
                variables: dict | None = None) -> FrozenPath:
    """The frozen path of ``config`` (stage 2: ``stage1`` from :func:`cf2loc_jax.training.init.with_stage1`); ``variables``
    a stage-1 run's initial variables when they are at hand (else they are built as training builds them)."""
    check_cacheable(config)
    if config.stage == 1:
        model, variables = (experiment.build_model(config), variables) if variables else _stage1_weights(config)
        params = {"image_encoder": {"backbone": variables["params"]["image_encoder"]["backbone"]}}
        method = Stage1Model.image_grid
        rows, cols = model.config.image_token_grid
        width = model.config.vit.embed_dim if model.config.image_backbone == "dinov2_vits14" else None
    else:
        s1_config, model, s1_vars, _ = stage1
        params = {"image_encoder": s1_vars["params"]["image_encoder"]}
        method = Stage1Model.encode_image
        rows, cols = model.config.image_token_grid
        width = model.config.feature_dim
    variables = {"params": params, "batch_stats": {}}
    fn = jax.jit(lambda images: model.apply(variables, images, method=method))
    h, w = experiment.data_config(config).image_size
    if width is None:
        width = jax.eval_shape(fn, jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32)).shape[-1]
    shape = (rows, cols, width) if config.stage == 1 else (rows * cols, width)
    precision = (config if config.stage == 1 else stage1[0]).get("precision", "fp32")
    path = FrozenPath(fn, shape, fingerprint(config, model, params, precision))
    if config.stage == 2 and s1_config.model.freeze_image_backbone:
        path.from_grid = jax.jit(lambda grid: model.apply(variables, None, grid, method=method))
    return path


def require(config: ml_collections.ConfigDict, path: FrozenPath, ds: FrameDataset) -> FeatureStore:
    """Open ``config.data.feature_cache`` and refuse it unless it was built for ``path`` and ``ds``."""
    store = FeatureStore.open(config.data.feature_cache)
    store.require(path.fingerprint)
    if tuple(store.shape) != tuple(path.shape):
        raise InputError(f"the cache holds features of shape {store.shape}, this config reads {path.shape}",
                         store.root)
    store.split(ds.split, len(ds), frames_sha256(ds))
    return store


@dataclasses.dataclass(frozen=True)
class _Photo:
    ds: FrameDataset
    cfg: Any

    def __call__(self, index) -> np.ndarray:
        return prepare_image(self.ds.read_image(int(index)), self.cfg)


def _grid_source(path: FrozenPath, stage1: tuple | None, root: str,
                 datasets: dict[str, FrameDataset]) -> dict[str, SplitFeatures]:
    """The stage-1 cache at ``root`` as the input of a refiner's cache (``cache build --from``),
    per split; refused unless it holds the image grid of this refiner's stage-1 run, for these frames."""
    if path.from_grid is None:
        raise InputError("--from builds a refiner's cache from its stage-1 run's cache: this config is not a "
                         "refiner on a stage-1 run with a frozen image backbone", root)
    source = frozen_path(stage1[0], variables=stage1[2])  # the stage-1 run's own frozen path
    store = FeatureStore.open(root)
    store.require(source.fingerprint)
    if tuple(store.shape) != tuple(source.shape):
        raise InputError(f"the cache holds features of shape {store.shape}, the stage-1 run's image grid is "
                         f"{source.shape}", root)
    return {split: store.split(split, len(ds), frames_sha256(ds)) for split, ds in datasets.items()}


def build(config: ml_collections.ConfigDict, out: str, splits: tuple[str, ...], dtype: str = "float32",
          shard_size: int = 1024, batch_size: int = 8, stage1: tuple | None = None, progress: bool = True,
          from_cache: str | None = None) -> dict:
    """Compute and store the frozen features of every frame of ``splits``; resumes a partial build.
    ``from_cache`` (a refiner): read the stage-1 run's cached image grid instead of the photos
    (the same tokens, without running the frozen backbone again). Returns ``{split: frames written now}``."""
    path = frozen_path(config, stage1)
    datasets = {split: experiment.open_split(config, split, progress=False) for split in splits}  # before --out is made
    grids = None if from_cache is None else _grid_source(path, stage1, from_cache, datasets)
    writer = StoreWriter(out, path.fingerprint, path.shape, dtype, shard_size)
    data_cfg = experiment.data_config(config)
    written = {}
    for split, ds in datasets.items():
        pending = writer.begin(split, len(ds), frames_sha256(ds))
        written[split] = 0
        bar = tqdm(total=len(ds), initial=len(ds) - sum(min(shard_size, len(ds) - i * shard_size) for i in pending),
                   desc=f"cache {split}", unit="photo", disable=not progress, dynamic_ncols=True)
        for shard in pending:
            frames = np.arange(shard * shard_size, min((shard + 1) * shard_size, len(ds)))
            source = _Photo(ds, data_cfg) if grids is None else grids[split].__getitem__
            fn = path.fn if grids is None else path.from_grid
            batches = (grain.MapDataset.source(frames).map(source).batch(batch_size)
                       .to_iter_dataset(grain.ReadOptions(num_threads=data_cfg.read_threads)))
            if data_cfg.num_workers > 0 and grids is None:
                batches = batches.mp_prefetch(grain.MultiprocessingOptions(num_workers=data_cfg.num_workers))
            feats = []
            for inputs in batches:
                feats.append(np.asarray(jax.device_get(fn(jnp.asarray(inputs)))))
                bar.update(len(inputs))
            writer.write_shard(split, shard, np.concatenate(feats))
            written[split] += len(frames)
        bar.close()
    return written


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="cf2loc_jax.cache", description="The feature cache of a config's frozen image path.")
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="compute the features of a config's splits (resumes a partial build)")
    b.add_argument("--config", required=True, help="the experiment file the cache will serve, e.g. configs/s3d.py")
    b.add_argument("--out", required=True, help="the cache folder (then train with --config.data.feature_cache=OUT)")
    b.add_argument("--split", default=None, help="comma-separated split names (default: the config's train split)")
    b.add_argument("--dtype", default="float32", choices=sorted(DTYPES), help="storage type (bfloat16: half the disk)")
    b.add_argument("--shard-size", type=int, default=1024, help="frames per shard")
    b.add_argument("--batch-size", type=int, default=8, help="photos per call of the frozen path")
    b.add_argument("--workdir", default=".", help="where a refiner config's relative stage1_run is resolved")
    b.add_argument("--from", dest="from_cache", default=None,
                   help="a refiner config: its stage-1 run's feature cache, read instead of the photos")
    b.add_argument("--no-progress", action="store_true")
    c = sub.add_parser("check", help="verify every shard's size, record count and sha256")
    c.add_argument("cache")
    return p


@cli
def main(argv: list[str] | None = None) -> None:
    args, overrides = build_parser().parse_with_overrides(sys.argv[1:] if argv is None else argv)
    if args.command == "check":
        store = FeatureStore.open(args.cache)
        problems = store.verify()
        if problems:
            raise InputError(f"{len(problems)} corrupt shard(s): " + "; ".join(problems), args.cache)
        print(json.dumps({"cache": args.cache, "ok": True, "dtype": store.dtype, "shape": list(store.shape),
                          "splits": {k: v["num_frames"] for k, v in store.manifest.get("splits", {}).items()}}))
        return
    validate.at_least(args.shard_size, 1, "--shard-size")
    validate.at_least(args.batch_size, 1, "--batch-size")
    if args.split is not None:
        splits = tuple(s.strip() for s in args.split.split(","))
        if not all(splits):
            raise InputError(f"--split: {args.split!r} is not a comma-separated list of split names, e.g. train,val")
    validate.output_dir(args.out, "--out")
    runtime.configure_cli()
    config = configlib.load(args.config, overrides)
    stage1 = None
    if config.stage == 2:
        config, stage1 = with_stage1(config, args.workdir)
    if args.split is None:
        splits = (config.dataset.train_split,)
    splits = tuple(dict.fromkeys(splits))
    t0 = time.perf_counter()
    written = build(config, args.out, splits, args.dtype, args.shard_size, args.batch_size, stage1,
                    not args.no_progress, args.from_cache)
    seconds = time.perf_counter() - t0
    store = FeatureStore.open(args.out)
    print(json.dumps({"cache": args.out, "written": written, "seconds": round(seconds, 1),
                      "photos_per_s": round(sum(written.values()) / seconds, 2) if seconds > 0 else None,
                      "bytes_per_photo": store.bytes_per_frame()}, indent=1))
