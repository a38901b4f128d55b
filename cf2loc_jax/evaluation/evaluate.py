"""Evaluate a checkpoint on a split: ``python -m cf2loc_jax.evaluate --checkpoint DIR [--split test]``.

Single-frame protocol (REFERENCE.md §4): every query image is localized on its own floorplan.
A refiner run (``train`` with a ``configs/*_refiner.py``, or ``convert --refiner``) is evaluated
coarse to fine, as the official ``eval_pose_local_refiner.py``: stage 1, the refiner on OpenCV
crops around the ``modes.k`` candidates, the best-scored refined pose; ``--coarse`` stops
after stage 1. Reports coarse and refined recall side by side at 0.1 / 0.5 / 1 m and
1 m + 30 deg under both conventions (``<``: F3Loc, SemRayLoc; ``<=``: official CF2Loc),
mean/median errors, best-of-N oracle recalls and the chance level (a uniformly random pose in
the free space: the rooms of each scene's floorplan JSON, else a flood fill of its raster;
``metrics.chance_level``). Writes ``predictions.jsonl`` (one line per query:
scene, frame, predicted and true pose in pixels and metres, errors, the stage-1 modes, the
refined candidates with their scores, per-stage latency), ``summary.json``, ``results.md`` and
the figures linked from it (:mod:`cf2loc_jax.evaluation.figures`) to ``--out``: ``error_cdf.png``, the
cumulative position and heading errors of each stage, with the curves of other evaluations
(``--compare DIR ...``, e.g. the ray-matching baseline's folder) on the same figure; with
``--steps-sweep 1,2,5,10,20``, recall and latency at each number of DDIM steps (the paper's
Fig. 4) as a table and ``steps_sweep.png``. With ``--multihost`` (flags as ``train``'s) each process localizes its
share of the queries and the results are merged (:func:`cf2loc_jax.core.distributed.split_queries`);
process 0 writes them, in the dataset's order.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import time
from typing import Any, Iterator

import jax
import ml_collections
import numpy as np
from tqdm import tqdm

from cf2loc_jax.core import distributed, files, runtime, sharding, validate
from cf2loc_jax.evaluation import figures, metrics
from cf2loc_jax.models import experiment
from cf2loc_jax.data.config import DataConfig
from cf2loc_jax.data.layouts import FrameDataset
from cf2loc_jax.data.pipeline import stage1_loader, stage2_loader
from cf2loc_jax.data.transforms import refiner_crop, refiner_source
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli
from cf2loc_jax.localization.inference import SamplerConfig, load_run, query_keys, refine, stage1_localize
from cf2loc_jax.models.refiner import DenseRefiner
from cf2loc_jax.models.stage1 import Stage1Model
from cf2loc_jax.evaluation.predictions import Predictions, prediction_records


@functools.lru_cache(maxsize=8)
def localize_fn(model, sampler: SamplerConfig, mesh):
    """The jitted stage-1 localizer (one per model, sampler and mesh: validation reuses it)."""
    return jax.jit(functools.partial(stage1_localize, model, sampler=sampler), out_shardings=sharding.replicated(mesh))


@functools.lru_cache(maxsize=8)
def refine_fn(model: DenseRefiner, mesh):
    """The jitted refiner over given crops (image tokens from stage 1, or its own branch)."""

    def fn(variables, image, local_maps, candidates, valid, wh, resolution, tokens):
        if model.config.own_image_branch:
            tokens = model.apply(variables, image, method=DenseRefiner.encode_image)
        return refine(model, variables, local_maps, candidates, valid, wh, resolution, tokens)

    return jax.jit(fn, out_shardings=sharding.replicated(mesh))


@dataclasses.dataclass
class RefinerStage:
    """The second stage of a two-stage evaluation."""

    model: DenseRefiner
    variables: Any
    data: DataConfig  # the refiner run's data config (its crops)


def _crops(dataset: FrameDataset, frame_ids: np.ndarray, candidates: np.ndarray, cfg: DataConfig) -> np.ndarray:
    """OpenCV crops ``[n, K, S, S, C]`` of each query's scene around its candidates (official)."""
    out = []
    for fid, cands in zip(frame_ids, candidates):
        s = dataset.locate(int(fid))[0]
        src = refiner_source(dataset, s, cfg.refiner_representation)
        out.append(np.stack([refiner_crop(src, c, dataset.scenes[s].resolution, cfg) for c in cands]))
    return np.stack(out)


def query_ids(dataset: FrameDataset, frames: np.ndarray | None = None, max_queries: int = 0) -> np.ndarray:
    """The frame ids a split's evaluation localizes, in order: ``frames`` (default all), at most
    the first ``max_queries``."""
    ids = np.arange(len(dataset)) if frames is None else np.asarray(frames, np.int64)
    return ids[:max_queries] if max_queries else ids


def _query_count(dataset: FrameDataset, frames: np.ndarray | None, max_queries: int) -> int:
    return len(query_ids(dataset, frames, max_queries))


def photos_from_other_scenes(dataset: FrameDataset, ids: np.ndarray) -> np.ndarray:
    """The shuffled-photo control's photo for each query of ``ids``: the query's scenes taken in
    order of first appearance, the ``j``-th query of a scene gets the photo of the ``j``-th query
    (cyclically) of the next scene. Every query sees a photo of another house, with its own
    floorplan and truth; what recall is left measures what the model knows without the photo."""
    ids = np.asarray(ids, np.int64)
    scene_of = np.array([dataset.locate(i)[0] for i in ids], np.int64)
    order = list(dict.fromkeys(scene_of.tolist()))
    if len(order) < 2:
        raise InputError("the shuffled-photo control needs queries from at least two scenes", dataset.root)
    members = {s: ids[scene_of == s] for s in order}
    following = dict(zip(order, order[1:] + order[:1]))
    rank = np.zeros(len(ids), np.int64)
    for s in order:
        rank[scene_of == s] = np.arange(len(members[s]))
    return np.array([members[following[s]][r % len(members[following[s]])] for s, r in zip(scene_of, rank)], np.int64)


def _padded_batches(loader, batch_size: int, total: int) -> Iterator[tuple[dict, dict, int]]:
    """``(batch, batch padded to batch_size, rows to keep)`` until ``total`` queries are done."""
    done = 0
    for batch in loader:
        if done >= total:
            return
        padded, n = sharding.pad_rows(batch, batch_size)
        n = min(n, total - done)
        yield batch, padded, n
        done += n


def run_stage1(model, variables, config: ml_collections.ConfigDict, dataset: FrameDataset, mesh,
               batch_size: int, seed: int, max_queries: int = 0, progress: bool = True,
               frames: np.ndarray | None = None, stage2: RefinerStage | None = None,
               photos: dict[int, int] | None = None) -> Predictions:
    """Localize every frame of ``dataset`` (or of ``frames``; at most the first ``max_queries``):
    stage 1 in one jitted function per batch, then (with ``stage2``) host crops and the jitted
    refiner on the same image tokens. ``photos`` (query id -> frame id) replaces each query's
    photo by another frame's (the shuffled-photo control); floorplan and truth stay the query's."""
    n_dev = mesh.shape[sharding.DATA_AXIS]
    batch_size = int(math.ceil(batch_size / n_dev) * n_dev)
    data_cfg = dataclasses.replace(experiment.data_config(config), batch_size=batch_size)
    fn = localize_fn(model, SamplerConfig.from_config(config), mesh)
    variables = sharding.put_replicated(variables, mesh)
    if stage2 is not None:
        fine_fn = refine_fn(stage2.model, mesh)
        fine_vars = sharding.put_replicated(stage2.variables, mesh)
    keep = [f.name for f in dataclasses.fields(Predictions) if stage2 is not None or f.default is dataclasses.MISSING]
    out: dict[str, list] = {k: [] for k in keep}
    ids = query_ids(dataset, frames, max_queries)
    total = len(ids)
    bar = tqdm(total=total, desc=f"localize {dataset.split}", unit="query", dynamic_ncols=True, disable=not progress)
    photo_ids = None if photos is None else [photos[int(i)] for i in ids]
    with contextlib.ExitStack() as stack:
        loader = stack.enter_context(stage1_loader(dataset, data_cfg, training=False, frames=frames))
        photo_batches = None
        if photo_ids is not None:
            photo_batches = iter(stack.enter_context(stage1_loader(dataset, data_cfg, training=False, frames=photo_ids)))
        for batch, padded, n in _padded_batches(loader, batch_size, total):
            if photo_batches is not None:
                image = sharding.pad_rows({"image": next(photo_batches)["image"]}, batch_size)[0]["image"]
                batch, padded = dict(batch, image=image[:len(batch["image"])]), dict(padded, image=image)
            keys = query_keys(seed, padded["frame_id"])
            dev = sharding.put_batch({**padded, "keys": keys}, mesh)
            t0 = time.perf_counter()
            res = jax.device_get(fn(variables, dev["image"], dev["floorplan"], dev["wh"], dev["resolution"], dev["keys"]))
            t1 = time.perf_counter()
            row = dict(frame_ids=batch["frame_id"], pose=res.pose, true=batch["pose"], resolution=batch["resolution"],
                       particles=res.particles, modes=res.modes, mode_density=res.mode_density,
                       mode_valid=res.mode_valid, stage1_ms=np.full(batch_size, 1e3 * (t1 - t0) / batch_size))
            if stage2 is not None:
                local = _crops(dataset, padded["frame_id"], res.modes, stage2.data)
                fine = jax.device_get(fine_fn(fine_vars, dev["image"], sharding.put_batch(local, mesh), res.modes,
                                              res.mode_valid, dev["wh"], dev["resolution"], res.image_tokens))
                row.update(refined=fine.refined, score=fine.score, final=fine.pose,
                           stage2_ms=np.full(batch_size, 1e3 * (time.perf_counter() - t1) / batch_size))
            for k in keep:
                out[k].append(np.asarray(row[k])[:n])
            bar.update(n)
    bar.close()
    return Predictions(**{k: np.concatenate(v) for k, v in out.items()})


def run_refiner_on_jitter(model: DenseRefiner, variables, stage1: Stage1Model, stage1_vars,
                          config: ml_collections.ConfigDict, dataset: FrameDataset, mesh, batch_size: int,
                          max_queries: int = 0, frames: np.ndarray | None = None) -> dict[str, tuple]:
    """The refiner on the fixed jittered candidates of a split (stage-2 validation, as the
    official ``validation_step``): ``{"refined" | "candidate": (poses, true, resolution)}``."""
    n_dev = mesh.shape[sharding.DATA_AXIS]
    batch_size = int(math.ceil(batch_size / n_dev) * n_dev)
    data_cfg = experiment.data_config(config, batch_size)
    fine_fn = refine_fn(model, mesh)
    tokens_fn = _tokens_fn(stage1, mesh)
    variables, stage1_vars = sharding.put_replicated((variables, stage1_vars), mesh)
    out: dict[str, list] = {"refined": [], "candidate": [], "true": [], "res": []}
    total = _query_count(dataset, frames, max_queries)
    with stage2_loader(dataset, data_cfg, training=False, frames=frames) as loader:
        for batch, padded, n in _padded_batches(loader, batch_size, total):
            dev = sharding.put_batch(padded, mesh)
            tokens = None if model.config.own_image_branch else tokens_fn(stage1_vars, dev["image"])
            fine = jax.device_get(fine_fn(variables, dev["image"], dev["local_map"][:, None], dev["candidate"][:, None],
                                          np.ones((batch_size, 1), bool), dev["wh"], dev["resolution"], tokens))
            out["refined"].append(fine.pose[:n])
            out["candidate"].append(batch["candidate"][:n])
            out["true"].append(batch["pose"][:n])
            out["res"].append(batch["resolution"][:n])
    cat = {k: np.concatenate(v) for k, v in out.items()}
    return {name: (cat[name], cat["true"], cat["res"]) for name in ("refined", "candidate")}


@functools.lru_cache(maxsize=8)
def _tokens_fn(stage1: Stage1Model, mesh):
    return jax.jit(lambda v, image: stage1.apply(v, image, method=Stage1Model.encode_image),
                   out_shardings=sharding.replicated(mesh))


def summarize(dataset: FrameDataset, p: Predictions, seed: int = 0) -> dict[str, Any]:
    xy, th = metrics.pose_errors(p.pose, p.true, p.resolution)
    stage1 = metrics.summary(xy, th)
    stage1.update(metrics.oracle_recalls(p.particles, p.true, p.resolution))
    stage1["latency_ms"] = float(np.median(p.stage1_ms))
    out = {"stage1": stage1, "chance": metrics.chance_level(dataset, p.frame_ids, seed)}
    if p.two_stage:
        refined = metrics.summary(*metrics.pose_errors(p.final, p.true, p.resolution))
        refined["latency_ms"] = float(np.median(p.stage2_ms))
        if p.refined.shape[1] > 1:  # best of the K refined candidates (how much a better score could gain)
            k = p.refined.shape[1]
            oxy, oth = metrics.pose_errors(p.refined, p.true[:, None], p.resolution[:, None])
            oxy = np.where(p.mode_valid, oxy, np.inf)
            refined[f"best_of_{k}_le_1m"] = 100.0 * float(np.mean(np.min(oxy, -1) <= 1.0))
            refined[f"best_of_{k}_le_0.5m"] = 100.0 * float(np.mean(np.min(oxy, -1) <= 0.5))
            refined[f"best_of_{k}_le_1m_30deg"] = 100.0 * float(np.mean(np.any((oxy <= 1.0) & (oth <= 30.0), -1)))
            auc = metrics.score_auc(oxy, oth, p.score, p.mode_valid)
            refined.update({} if auc is None else {"score_auc": auc})
        out["refined"] = refined
    return out


def results_markdown(summary: dict, title: str) -> str:
    s1 = summary["stage1"]
    n = max(int(k.split("_")[2]) for k in s1 if k.startswith("best_of_"))
    rows = {"CF2Loc stage 1 (coarse)": s1}
    if "refined" in summary:
        rows["CF2Loc + refiner (fine)"] = summary["refined"]
    chance = summary["chance"]
    lines = [f"# {title}", "", "Official convention (error <= threshold), %:", "", metrics.table(rows, "le"), "",
             "F3Loc / SemRayLoc convention (error < threshold), %:", "", metrics.table(rows, "lt"), "",
             f"Chance level (uniform random pose in free space): {chance['recall_le_1m']:.1f}% at 1 m, "
             f"{chance['recall_le_1m_30deg']:.1f}% at 1 m + 30° "
             f"(free space: {chance['free_space']}).", ""]
    for name, r in rows.items():
        lines.append(f"{name}: median error {r['median_xy_m']:.2f} m / {r['median_theta_deg']:.1f}°, "
                     f"mean {r['mean_xy_m']:.2f} m / {r['mean_theta_deg']:.1f}°; "
                     f"{r['latency_ms']:.1f} ms per query (median share of a batch).")
    lines += ["", f"Best-of-{n} particle oracle at 1 m: {s1[f'best_of_{n}_le_1m']:.1f}%."]
    refined = summary.get("refined", {})
    lines += [f"Best of the {k.split('_')[2]} refined candidates at {' + '.join(k.split('_')[4:])}: {v:.1f}%."
              for k, v in refined.items() if k.startswith("best_of_")]
    if "score_auc" in refined:
        lines.append(f"Refiner score within a query: a candidate within 1 m + 30° outscores a wrong one with "
                     f"probability {refined['score_auc']:.2f} (0.5: the score does not tell them apart).")
    return "\n".join(lines + [""])


def write_outputs(out_dir: str, dataset: FrameDataset, p: Predictions, summary: dict, title: str) -> None:
    os.makedirs(out_dir, exist_ok=True)
    tmp = os.path.join(out_dir, "predictions.jsonl.tmp")
    with open(tmp, "w") as f:
        for rec in prediction_records(dataset, p):
            f.write(json.dumps(rec) + "\n")
    os.replace(tmp, os.path.join(out_dir, "predictions.jsonl"))
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2, sort_keys=True)
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write(results_markdown(summary, title))


def evaluate(run_dir: str, split: str, out_dir: str | None = None, overrides: tuple[str, ...] = (),
             batch_size: int = 0, max_queries: int = 0, progress: bool = True, coarse: bool = False,
             steps_sweep: tuple[int, ...] = (), shuffle_photos: bool = False) -> dict:
    """Evaluate the best checkpoint of ``run_dir`` (both stages for a refiner run, unless
    ``coarse``) on ``split``; returns the summary. ``steps_sweep`` re-runs the evaluation at
    each of these DDIM step counts (``summary["steps_sweep"]``, :func:`figures.steps_sweep`).
    ``shuffle_photos``: the control of :func:`photos_from_other_scenes`."""
    run = load_run(run_dir, overrides, coarse_only=coarse)
    config = run.config
    mesh = sharding.make_mesh(config.train.num_devices or None)
    dataset = experiment.open_split(config, split, progress)
    stage2 = RefinerStage(run.refiner, run.refiner_vars, experiment.data_config(run.refiner_config)) if run.two_stage else None
    ids = query_ids(dataset, None, max_queries or config.eval.max_queries)
    photos = dict(zip(ids.tolist(), photos_from_other_scenes(dataset, ids).tolist())) if shuffle_photos else None
    preds = distributed.split_queries(
        lambda share, local, size: run_stage1(run.stage1, run.stage1_vars, config, dataset, local, size,
                                              config.eval.seed, progress=progress and distributed.is_primary(),
                                              frames=share, stage2=stage2, photos=photos),
        ids, mesh, batch_size or config.eval.batch_size)
    summary = summarize(dataset, preds, config.eval.seed)
    if shuffle_photos:
        summary["control"] = "shuffled_photos"
    summary.update(split=split, checkpoint_step=run.stage1_meta["step"], sample_steps=config.diffusion.sample_steps,
                   particles=config.diffusion.sample_particles, mode_method=config.modes.method,
                   candidates=config.modes.k)
    if run.two_stage:
        summary["refiner_step"] = run.refiner_meta["step"]
    if steps_sweep:
        bound = functools.partial(run_stage1, run.stage1, run.stage1_vars, dataset=dataset, mesh=mesh,
                                  seed=config.eval.seed, stage2=stage2)
        summary["steps_sweep"] = figures.steps_sweep(bound, config, steps_sweep, batch_size or config.eval.batch_size,
                                                     max_queries or config.eval.max_queries, progress)
    out_dir = out_dir or os.path.join(run_dir, f"eval_{split}")
    steps = f"step {run.stage1_meta['step']}" + (f" + refiner step {run.refiner_meta['step']}" if run.two_stage else "")
    control = ", control: each photo from another house (--shuffle-photos)" if shuffle_photos else ""
    if distributed.is_primary():
        write_outputs(out_dir, dataset, preds, summary, f"{config.dataset.layout} {split} split, {steps}{control}")
    return summary


@cli
def main(argv: list[str] | None = None) -> None:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    p = ArgumentParser(prog="cf2loc_jax.evaluate", description=__doc__.split("\n")[0])
    from cf2loc_jax.evaluation import raymatch

    p.add_argument("--checkpoint", help="run directory (from train or convert); raymatch_oracle needs only the data")
    p.add_argument("--method", default="cf2loc", choices=("cf2loc", *raymatch.METHODS),
                   help="cf2loc, or F3Loc-style ray matching on predicted (raymatch) or true depth40 (raymatch_oracle)")
    p.add_argument("--split", default="test")
    p.add_argument("--root", help="dataset root (default: the one the run was trained on)")
    p.add_argument("--layout", help="dataset layout: s3d, zind, semrayloc, gibson")
    p.add_argument("--out", help="output folder (default: CHECKPOINT/eval_SPLIT)")
    p.add_argument("--batch-size", type=int, default=0)
    p.add_argument("--max-queries", type=int, default=0, help="evaluate only the first N queries")
    p.add_argument("--steps", type=int, help="DDIM steps (default: the config's, 10)")
    p.add_argument("--particles", type=int, help="particles per query (default 64)")
    p.add_argument("--modes", choices=("top_k", "mean_shift"), help="mode selection (the refiner's candidates)")
    p.add_argument("--candidates", type=int, help="candidates per query for the refiner (default 1, official)")
    p.add_argument("--coarse", action="store_true", help="stage 1 only, even for a refiner run")
    p.add_argument("--shuffle-photos", action="store_true",
                   help="control: each query gets the photo of a query in another house (its own floorplan and "
                        "truth); the recall left is what the model gets without the photo")
    p.add_argument("--no-progress", action="store_true")
    raymatch.add_arguments(p)
    figures.add_arguments(p)
    distributed.add_arguments(p)
    args, rest = p.parse_with_overrides(argv)
    runtime.configure_cli()
    validate.at_least(args.batch_size, 0, "--batch-size")
    validate.at_least(args.max_queries, 0, "--max-queries")
    for flag, value in (("--steps", args.steps), ("--particles", args.particles), ("--candidates", args.candidates)):
        if value is not None:
            validate.at_least(value, 1, flag)
    if args.out or args.checkpoint:
        validate.output_dir(args.out or os.path.join(args.checkpoint, f"eval_{args.split}"), "--out")
    if args.steps_sweep and args.method != "cf2loc":
        p.error("--steps-sweep re-runs CF2Loc's DDIM sampler; it applies to --method cf2loc only")
    if args.shuffle_photos and (args.method != "cf2loc" or args.steps_sweep):
        p.error("--shuffle-photos applies to --method cf2loc without --steps-sweep")
    suffix = "" if args.method == "cf2loc" else f"_{args.method}"
    out_dir = args.out or (os.path.join(args.checkpoint, f"eval_{args.split}{suffix}") if args.checkpoint else None)
    figures.check_compare(args.compare, out_dir)
    extra = [f"--config.dataset.root={args.root}"] if args.root else []
    extra += [f"--config.dataset.layout={args.layout}"] if args.layout else []
    extra += [f"--config.diffusion.sample_steps={args.steps}"] if args.steps else []
    extra += [f"--config.diffusion.sample_particles={args.particles}"] if args.particles else []
    extra += [f"--config.modes.method={args.modes}"] if args.modes else []
    extra += [f"--config.modes.k={args.candidates}"] if args.candidates else []
    if args.method != "cf2loc":
        if distributed.requested(args):
            p.error(f"--method {args.method} runs in one process (no --multihost)")
        if not out_dir:
            p.error(f"--method {args.method} without --checkpoint needs --out")
        with files.one_generation(out_dir, figures.OUTPUTS) as stage:  # a stopped run leaves the previous one whole
            report = raymatch.evaluate_cli(args, tuple(extra + rest), p.error, stage)[1]
            report_figures = figures.write_figures(stage, args.compare)
        print(report)
        print(report_figures)
        return
    if not args.checkpoint:
        p.error("--checkpoint is required")
    if args.steps_sweep and distributed.requested(args):
        p.error("--steps-sweep runs in one process (no --multihost)")
    distributed.initialize(args)
    primary = distributed.is_primary()  # the only process that writes
    with (files.one_generation(out_dir, figures.OUTPUTS) if primary else contextlib.nullcontext(out_dir)) as stage:
        summary = evaluate(args.checkpoint, args.split, stage, tuple(extra + rest), args.batch_size, args.max_queries,
                           not args.no_progress, args.coarse, args.steps_sweep or (), args.shuffle_photos)
        report_figures = figures.write_figures(stage, args.compare, summary.get("steps_sweep")) if primary else ""
    if primary:
        print(results_markdown(summary, f"{args.split} split"))
        print(report_figures)
