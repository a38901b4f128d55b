"""Evaluate a checkpoint on a split: ``python -m cf2loc_jax.evaluate --checkpoint DIR [--split test]``.

Single-frame protocol (REFERENCE.md §4): every query image is localized on its own floorplan.
Reports recall at 0.1 / 0.5 / 1 m and 1 m + 30 deg under both conventions (``<``: F3Loc,
SemRayLoc; ``<=``: official CF2Loc), mean/median errors, best-of-N oracle recalls and the
chance level (a uniformly random pose in the free space around the true poses). Writes
``predictions.jsonl`` (one line per query: scene, frame, predicted and true pose in pixels and
metres, errors, the stage-1 modes), ``summary.json`` and ``results.md`` to ``--out``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from typing import Any, Iterator

import cv2
import jax
import ml_collections
import numpy as np
from tqdm import tqdm

from cf2loc_jax import experiment, metrics, runtime, sharding, validate
from cf2loc_jax.data.layouts import FrameDataset
from cf2loc_jax.data.pipeline import stage1_loader
from cf2loc_jax.errors import ArgumentParser, cli
from cf2loc_jax.inference import SamplerConfig, load_stage1, query_keys, stage1_localize


@dataclasses.dataclass
class Predictions:
    """Stage-1 results of a split, in dataset order."""

    frame_ids: np.ndarray  # [N]
    pose: np.ndarray  # [N, 3] px
    true: np.ndarray  # [N, 3] px
    resolution: np.ndarray  # [N]
    particles: np.ndarray  # [N, P, 3] px
    modes: np.ndarray  # [N, K, 3] px
    mode_density: np.ndarray  # [N, K]


@functools.lru_cache(maxsize=8)
def localize_fn(model, sampler: SamplerConfig, mesh):
    """The jitted stage-1 localizer (one per model, sampler and mesh: validation reuses it)."""
    return jax.jit(functools.partial(stage1_localize, model, sampler=sampler), out_shardings=sharding.replicated(mesh))


def run_stage1(model, variables, config: ml_collections.ConfigDict, dataset: FrameDataset, mesh,
               batch_size: int, seed: int, max_queries: int = 0, progress: bool = True,
               frames: np.ndarray | None = None) -> Predictions:
    """Localize every frame of ``dataset`` (or of ``frames``; at most the first ``max_queries``)
    with one jitted function."""
    n_dev = mesh.shape[sharding.DATA_AXIS]
    batch_size = int(math.ceil(batch_size / n_dev) * n_dev)
    data_cfg = dataclasses.replace(experiment.data_config(config), batch_size=batch_size)
    fn = localize_fn(model, SamplerConfig.from_config(config), mesh)
    variables = sharding.put_replicated(variables, mesh)
    out: dict[str, list] = {f.name: [] for f in dataclasses.fields(Predictions)}
    n_frames = len(dataset) if frames is None else len(frames)
    total = n_frames if not max_queries else min(max_queries, n_frames)
    bar = tqdm(total=total, desc=f"localize {dataset.split}", unit="query", dynamic_ncols=True, disable=not progress)
    done = 0
    with stage1_loader(dataset, data_cfg, training=False, frames=frames) as loader:
        for batch in loader:
            if done >= total:
                break
            padded, n = sharding.pad_rows(batch, batch_size)
            n = min(n, total - done)
            keys = query_keys(seed, padded["frame_id"])
            dev = sharding.put_batch({**padded, "keys": keys}, mesh)
            res = jax.device_get(fn(variables, dev["image"], dev["floorplan"], dev["wh"], dev["resolution"], dev["keys"]))
            out["frame_ids"].append(batch["frame_id"][:n])
            out["pose"].append(res.pose[:n])
            out["true"].append(batch["pose"][:n])
            out["resolution"].append(batch["resolution"][:n])
            out["particles"].append(res.particles[:n])
            out["modes"].append(res.modes[:n])
            out["mode_density"].append(res.mode_density[:n])
            done += n
            bar.update(n)
    bar.close()
    return Predictions(**{k: np.concatenate(v) for k, v in out.items()})


def chance_level(dataset: FrameDataset, frame_ids: np.ndarray, seed: int = 0) -> dict[str, float]:
    """Recall (percent, ``<=``) of uniformly random poses in the free space around the true poses:
    the white connected components of each scene's gray map that contain a true position."""
    hit, hit30 = [], []
    by_scene: dict[int, list[int]] = {}
    for i in frame_ids:
        by_scene.setdefault(dataset.locate(int(i))[0], []).append(int(i))
    for s, ids in by_scene.items():
        gray = dataset.maps(s, "gray")
        poses = np.stack([dataset.pose(i) for i in ids])
        _, comp = cv2.connectedComponents((gray == 255).astype(np.uint8), connectivity=4)
        r = np.clip(poses[:, 1].astype(int), 0, gray.shape[0] - 1)
        c = np.clip(poses[:, 0].astype(int), 0, gray.shape[1] - 1)
        labels = {int(v) for v in comp[r, c] if v > 0}
        free = np.isin(comp, list(labels)) if labels else gray == 255
        h, h30 = metrics.random_pose_hits(free, poses, dataset.scenes[s].resolution, seed=seed + s)
        hit.append(h), hit30.append(h30)
    return {"recall_le_1m": 100.0 * float(np.mean(np.concatenate(hit))),
            "recall_le_1m_30deg": 100.0 * float(np.mean(np.concatenate(hit30)))}


def prediction_records(dataset: FrameDataset, p: Predictions) -> Iterator[dict]:
    xy, th = metrics.pose_errors(p.pose, p.true, p.resolution)
    for i in range(len(p.frame_ids)):
        s, f = dataset.locate(int(p.frame_ids[i]))
        res = float(p.resolution[i])
        to_m = lambda q: [float(q[0]) * res, float(q[1]) * res, float(q[2])]  # noqa: E731
        yield {
            "scene": dataset.scenes[s].name, "frame": f, "frame_id": int(p.frame_ids[i]), "resolution": res,
            "pred_px": [float(v) for v in p.pose[i]], "pred_m": to_m(p.pose[i]),
            "true_px": [float(v) for v in p.true[i]], "true_m": to_m(p.true[i]),
            "xy_error_m": float(xy[i]), "theta_error_deg": float(th[i]),
            "modes_px": [[float(v) for v in m] for m in p.modes[i]],
            "mode_density": [float(v) for v in p.mode_density[i]],
        }


def summarize(dataset: FrameDataset, p: Predictions, seed: int = 0) -> dict[str, Any]:
    xy, th = metrics.pose_errors(p.pose, p.true, p.resolution)
    stage1 = metrics.summary(xy, th)
    stage1.update(metrics.oracle_recalls(p.particles, p.true, p.resolution))
    return {"stage1": stage1, "chance": chance_level(dataset, p.frame_ids, seed)}


def results_markdown(summary: dict, title: str) -> str:
    s1 = summary["stage1"]
    n = max(int(k.split("_")[2]) for k in s1 if k.startswith("best_of_"))
    rows = {"CF2Loc stage 1 (coarse)": s1}
    lines = [f"# {title}", "", "Official convention (error <= threshold), %:", "", metrics.table(rows, "le"), "",
             "F3Loc / SemRayLoc convention (error < threshold), %:", "", metrics.table(rows, "lt"), "",
             f"Chance level (uniform random pose in free space): {summary['chance']['recall_le_1m']:.1f}% at 1 m, "
             f"{summary['chance']['recall_le_1m_30deg']:.1f}% at 1 m + 30°.", "",
             f"Median error {s1['median_xy_m']:.2f} m / {s1['median_theta_deg']:.1f}°; "
             f"best-of-{n} oracle at 1 m: {s1[f'best_of_{n}_le_1m']:.1f}%.", ""]
    return "\n".join(lines)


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
             batch_size: int = 0, max_queries: int = 0, progress: bool = True) -> dict:
    """Evaluate the best checkpoint of ``run_dir`` on ``split``; returns the summary."""
    config, model, variables, meta = load_stage1(run_dir, overrides)
    mesh = sharding.make_mesh(config.train.num_devices or None)
    dataset = experiment.open_split(config, split, progress)
    preds = run_stage1(model, variables, config, dataset, mesh, batch_size or config.eval.batch_size,
                       config.eval.seed, max_queries or config.eval.max_queries, progress)
    summary = summarize(dataset, preds, config.eval.seed)
    summary.update(split=split, checkpoint_step=meta["step"], sample_steps=config.diffusion.sample_steps,
                   particles=config.diffusion.sample_particles, mode_method=config.modes.method)
    out_dir = out_dir or os.path.join(run_dir, f"eval_{split}")
    write_outputs(out_dir, dataset, preds, summary, f"{config.dataset.layout} {split} split, step {meta['step']}")
    return summary


@cli
def main(argv: list[str] | None = None) -> None:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    p = ArgumentParser(prog="cf2loc_jax.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="run directory (from train or convert)")
    p.add_argument("--split", default="test")
    p.add_argument("--root", help="dataset root (default: the one the run was trained on)")
    p.add_argument("--layout", help="dataset layout: s3d, zind, semrayloc, gibson")
    p.add_argument("--out", help="output folder (default: CHECKPOINT/eval_SPLIT)")
    p.add_argument("--batch-size", type=int, default=0)
    p.add_argument("--max-queries", type=int, default=0, help="evaluate only the first N queries")
    p.add_argument("--steps", type=int, help="DDIM steps (default: the config's, 10)")
    p.add_argument("--particles", type=int, help="particles per query (default 64)")
    p.add_argument("--modes", choices=("top_k", "mean_shift"), help="mode selection")
    p.add_argument("--no-progress", action="store_true")
    args, rest = p.parse_known_args(argv)
    runtime.configure_cli()
    bad = [a for a in rest if not a.startswith("--config.")]
    if bad:
        p.error(f"unrecognized arguments: {' '.join(bad)}")
    validate.at_least(args.batch_size, 0, "--batch-size")
    validate.at_least(args.max_queries, 0, "--max-queries")
    for flag, value in (("--steps", args.steps), ("--particles", args.particles)):
        if value is not None:
            validate.at_least(value, 1, flag)
    validate.output_dir(args.out or os.path.join(args.checkpoint, f"eval_{args.split}"), "--out")
    extra = [f"--config.dataset.root={args.root}"] if args.root else []
    extra += [f"--config.dataset.layout={args.layout}"] if args.layout else []
    extra += [f"--config.diffusion.sample_steps={args.steps}"] if args.steps else []
    extra += [f"--config.diffusion.sample_particles={args.particles}"] if args.particles else []
    extra += [f"--config.modes.method={args.modes}"] if args.modes else []
    summary = evaluate(args.checkpoint, args.split, args.out, tuple(extra + rest), args.batch_size,
                       args.max_queries, not args.no_progress)
    print(results_markdown(summary, f"{args.split} split"))


if __name__ == "__main__":
    main()
