"""Does stage 1 use the photo? Attention and photo-sensitivity statistics of a stage-1 run.

``python -m cf2loc_jax.diagnose --checkpoint RUN [--split test] [--queries 64] [--t 20,200,600]``
puts 8 noised copies of each query's true pose at diffusion step ``t`` and measures, per ``t``:

- the denoiser's pose -> map attention, per block: normalised entropy (1 = uniform over the map
  tokens, 0 = one token), the mean distance in metres of the tokens the particles attend to (beside
  the same mean under uniform attention), and how far the attention moves when the query's photo is
  replaced by one from another house (total variation, 0 = not at all; the pairing of
  ``evaluate --shuffle-photos``);
- the map encoder's map -> image attention: normalised entropy and the same photo effect;
- the noise prediction's mean squared error with the query's own photo and with the other house's:
  the gap is what the photo tells the denoiser at that noise level.

The recall-level control is ``evaluate --shuffle-photos``; this looks inside. Writes
``OUT/diagnose.md``, ``OUT/summary.json`` and ``OUT/attention.png`` (the first queries' floorplans with
where the particles at the true pose look; default ``RUN/diagnose_SPLIT``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from cf2loc_jax.core import geometry, runtime, validate
from cf2loc_jax.evaluation import viz
from cf2loc_jax.models import diffusion
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli

DEFAULT_T = (20, 200, 600)
PICTURE_QUERIES = 3  # rows of attention.png
COPIES = 8  # noised copies of the true pose per query (the training objective's particle count)


def entropy_ratio(probs: np.ndarray) -> np.ndarray:
    """Entropy of attention rows ``[..., N]`` over ``log N``: 1 for uniform, 0 for one-hot."""
    p = np.asarray(probs, np.float64)
    h = -np.sum(p * np.log(np.clip(p, 1e-30, None)), axis=-1)
    return h / np.log(p.shape[-1])


def total_variation(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``0.5 * sum |p - q|`` over the last axis: 0 identical, 1 disjoint."""
    return 0.5 * np.sum(np.abs(np.asarray(p, np.float64) - np.asarray(q, np.float64)), axis=-1)


def token_distance_m(state: np.ndarray, coords: np.ndarray, wh: np.ndarray, resolution: np.ndarray) -> np.ndarray:
    """Metres from each particle ``state [B, P, 4]`` to each map token ``coords [N, 2]``
    (normalised map coordinates, as the pose state) -> ``[B, P, N]``."""
    half_m = (np.asarray(wh, np.float64) * 0.5 * np.asarray(resolution, np.float64)[:, None])[:, None, None]
    delta = (np.asarray(coords)[None, None] - np.asarray(state)[..., None, :2]) * half_m
    return np.linalg.norm(delta, axis=-1)


def attention_maps(intermediates: Any) -> dict[str, np.ndarray]:
    """The sown ``attention`` arrays ``[B, heads, queries, keys]`` of a Stage1Model apply, by
    module path (``denoiser/blocks_0/cross_attn``, ``map_encoder/image_attn``, ...)."""
    flat = traverse_util.flatten_dict(intermediates, sep="/")
    return {k.rsplit("/attention", 1)[0]: np.asarray(v[0]) for k, v in flat.items() if "/attention" in k}


def probe_fn(model):
    """jit: ``(variables, image, floorplan, state, t, wh, resolution)`` -> ``(eps, map token
    coordinates [N, 2], sown intermediates)`` of the eval-mode forward pass."""

    def forward(m, image, floorplan, state, t, wh, resolution):
        encoding = m.encode(image, floorplan)
        return m.denoise(state, t, m.context(encoding, wh, resolution)), encoding.map_coords

    def probe(variables, image, floorplan, state, t, wh, resolution):
        (eps, coords), inter = model.apply(variables, image, floorplan, state, t, wh, resolution,
                                           method=forward, mutable=["intermediates"])
        return eps, coords, inter["intermediates"]

    return jax.jit(probe)


@dataclasses.dataclass
class _Sums:
    """Running per-query statistics for one diffusion step ``t``."""

    rows: dict[str, list] = dataclasses.field(default_factory=dict)

    def add(self, key: str, values: np.ndarray) -> None:
        self.rows.setdefault(key, []).append(np.asarray(values, np.float64).reshape(len(values), -1).mean(1))

    def means(self) -> dict[str, float]:
        return {k: float(np.concatenate(v).mean()) for k, v in sorted(self.rows.items())}


def batch_statistics(probe, variables, batch: dict, other_image: np.ndarray, t: int, key: jax.Array,
                     schedule: diffusion.Schedule, sums: _Sums) -> dict[str, np.ndarray]:
    """Add one batch's statistics at step ``t`` to ``sums`` (own photo vs ``other_image``); returns
    each denoiser block's attention over the map tokens, averaged over heads and copies
    (``[B, N]``), and the token coordinates (``coords [N, 2]``), for the picture."""
    x0 = np.asarray(geometry.pose_to_state(batch["pose"], batch["wh"]))[:, None].repeat(COPIES, 1)
    noise = jax.random.normal(key, x0.shape)
    steps = jnp.full(x0.shape[:2], t, jnp.int32)
    x_t = diffusion.q_sample(schedule, jnp.asarray(x0), steps, noise)
    args = (batch["floorplan"], x_t, steps, batch["wh"], batch["resolution"])
    eps_own, coords, own = probe(variables, batch["image"], *args)
    eps_other, _, other = probe(variables, other_image, *args)
    own, other = attention_maps(own), attention_maps(other)
    noise = np.asarray(noise)
    sums.add("eps_mse_own", (np.asarray(eps_own) - noise) ** 2)
    sums.add("eps_mse_other_photo", (np.asarray(eps_other) - noise) ** 2)
    sums.add("noise_sigma_m", np.sqrt(1 - float(schedule.alphas_cumprod[t]))
             * np.asarray(batch["wh"], np.float64).mean(1) * 0.5 * np.asarray(batch["resolution"]))
    picture = {"coords": np.asarray(coords)}
    dist = token_distance_m(np.asarray(x_t), picture["coords"], batch["wh"], batch["resolution"])  # [B, P, N]
    for name in sorted(own):
        p, q = own[name], other[name]
        if name.startswith("denoiser/"):
            label = "pose_map/" + name.split("/")[1]
            picture[name.split("/")[1]] = p.mean((1, 2))
            sums.add(label + "/attended_m", np.sum(p * dist[:, None], -1))
            sums.add(label + "/uniform_m", dist.mean(-1))
        elif name == "map_encoder/image_attn":
            label = "map_image"
        else:
            continue
        sums.add(label + "/entropy", entropy_ratio(p))
        sums.add(label + "/photo_tv", total_variation(p, q))
    return picture


def attention_panels(dataset, batch: dict, seen: dict[str, np.ndarray], count: int) -> list[np.ndarray]:
    """One picture row per query (at most ``count``): its floorplan with the true pose (green) and,
    per denoiser block, where the particles at the true pose look (red, darker = more attention;
    one cell per map token, scaled to the largest weight of the row)."""
    coords = seen["coords"]
    cols, rows = len(np.unique(coords[:, 0])), len(np.unique(coords[:, 1]))
    blocks = sorted(k for k in seen if k != "coords")
    out = []
    for i in range(min(count, len(batch["frame_id"]))):
        scene = dataset.locate(int(batch["frame_id"][i]))[0]
        base = viz.draw_localization(dataset.maps(scene, "gray"), dataset.scenes[scene].resolution,
                                     true_pose=np.asarray(batch["pose"][i]), max_side=300)
        row = []
        peak = max(float(seen[b][i].max()) for b in blocks)
        for b in blocks:
            heat = cv2.resize((seen[b][i] / peak).reshape(rows, cols).astype(np.float32),
                              (base.shape[1], base.shape[0]), interpolation=cv2.INTER_NEAREST)[..., None]
            red = np.array(viz.PRED, np.float32)
            panel = (base * (1 - 0.6 * heat) + red * 0.6 * heat).astype(np.uint8)
            viz.caption(panel, f"{b}, query {int(batch['frame_id'][i])}", 4, 14)
            row += [panel, np.full((panel.shape[0], 4, 3), 255, np.uint8)]
        out += [np.concatenate(row[:-1], axis=1), np.full((4, sum(r.shape[1] for r in row[:-1]), 3), 255, np.uint8)]
    return out


def diagnose(run_dir: str, split: str, num_queries: int, steps: Sequence[int], seed: int = 0,
             overrides: tuple[str, ...] = (), progress: bool = True) -> tuple[dict, np.ndarray]:
    """The statistics of :mod:`cf2loc_jax.diagnose` for ``num_queries`` queries spread evenly over
    ``split`` (each paired with a photo of another house), and the picture of the first queries'
    attention (RGB)."""
    from tqdm import tqdm

    from cf2loc_jax.models import experiment
    from cf2loc_jax.data.pipeline import stage1_loader
    from cf2loc_jax.evaluation.evaluate import photos_from_other_scenes
    from cf2loc_jax.localization.inference import load_run

    loaded = load_run(run_dir, overrides, coarse_only=True)  # a refiner run: its stage 1
    config, model, variables, meta = loaded.config, loaded.stage1, loaded.stage1_vars, loaded.stage1_meta
    dataset = experiment.open_split(config, split, progress=False)
    if len(dataset) == 0:
        raise InputError(f"split {split!r} has no photos", config.dataset.root)
    ids = np.unique(np.linspace(0, len(dataset) - 1, min(num_queries, len(dataset))).astype(np.int64))
    others = photos_from_other_scenes(dataset, ids)
    cfg = dataclasses.replace(experiment.data_config(config), batch_size=min(16, len(ids)))
    schedule = diffusion.cosine_schedule(config.diffusion.train_steps, config.diffusion.cosine_s)
    if max(steps) >= schedule.num_steps:
        raise InputError(f"--t {max(steps)} is beyond the model's {schedule.num_steps} diffusion steps", run_dir)
    probe = probe_fn(model)
    sums = {t: _Sums() for t in steps}
    shown_t = steps[len(steps) // 2]  # the middle noise level
    panels: list[np.ndarray] = []
    key = jax.random.key(seed)
    bar = tqdm(total=len(ids), desc=f"diagnose {split}", unit="query", dynamic_ncols=True, disable=not progress)
    with stage1_loader(dataset, cfg, training=False, frames=ids) as own_batches, \
            stage1_loader(dataset, cfg, training=False, frames=others) as other_batches:
        for batch, other in zip(own_batches, other_batches):
            for t in steps:
                key, sub = jax.random.split(key)
                seen = batch_statistics(probe, variables, batch, other["image"], t, sub, schedule, sums[t])
                if t == shown_t and len(panels) < PICTURE_QUERIES:
                    panels += attention_panels(dataset, batch, seen, PICTURE_QUERIES - len(panels))
            bar.update(len(batch["frame_id"]))
    bar.close()
    summary = {"run": run_dir, "split": split, "queries": int(len(ids)), "step": meta.get("step"),
               "t": {str(t): s.means() for t, s in sums.items()}, "picture_t": shown_t}
    return summary, np.concatenate(panels, axis=0)


def results_markdown(summary: dict) -> str:
    """One table row per diffusion step ``t``."""
    blocks = sorted({k.split("/")[1] for s in summary["t"].values() for k in s if k.startswith("pose_map/")})
    head = ["t", "noise σ (m)", "ε MSE own photo", "ε MSE other photo"]
    for b in blocks:
        head += [f"{b}: entropy", f"{b}: attended m (uniform)", f"{b}: photo TV"]
    head += ["map→image: entropy", "map→image: photo TV"]
    lines = [f"# Stage-1 diagnosis: {summary['run']} (step {summary['step']}), {summary['split']} split, "
             f"{summary['queries']} queries x {COPIES} noised copies of the true pose", "",
             "| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    for t, s in summary["t"].items():
        row = [t, f"{s['noise_sigma_m']:.2f}", f"{s['eps_mse_own']:.3f}", f"{s['eps_mse_other_photo']:.3f}"]
        for b in blocks:
            k = f"pose_map/{b}/"
            row += [f"{s[k + 'entropy']:.3f}", f"{s[k + 'attended_m']:.2f} ({s[k + 'uniform_m']:.2f})",
                    f"{s[k + 'photo_tv']:.3f}"]
        row += [f"{s.get('map_image/entropy', float('nan')):.3f}", f"{s.get('map_image/photo_tv', float('nan')):.3f}"]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Entropy over log N: 1 = uniform attention, 0 = one token. Attended m: the mean distance of "
              "what the particles attend to (in brackets the same under uniform attention). Photo TV: total "
              "variation between the attention with the query's photo and with a photo of another house "
              "(0 = the photo changes nothing). ε MSE: the noise prediction's error with either photo; the gap "
              "is what the photo tells the denoiser at that noise level.", "",
              "![Where the particles at the true pose look](attention.png)", "",
              "`attention.png`: the first queries' floorplans with the true pose (green) and, per denoiser "
              "block, the attention of the particles at the true pose over the map tokens at t = "
              f"{summary['picture_t']} (red, mean over heads and copies; uniform attention is an even tint)."]
    return "\n".join(lines) + "\n"


@cli
def main(argv: list[str] | None = None) -> None:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    p = ArgumentParser(prog="cf2loc_jax.diagnose", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="a stage-1 run directory (or a refiner run: its stage 1)")
    p.add_argument("--split", default="test")
    p.add_argument("--queries", type=int, default=64, help="queries, spread evenly over the split")
    p.add_argument("--t", type=validate.int_list("diffusion steps", 0, "20,200,600"), default=DEFAULT_T, help="diffusion steps to probe, e.g. 20,200,600")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="output folder (default: CHECKPOINT/diagnose_SPLIT)")
    p.add_argument("--no-progress", action="store_true")
    args, rest = p.parse_with_overrides(argv)
    runtime.configure_cli()
    validate.at_least(args.queries, 2, "--queries")
    out = validate.output_dir(args.out or os.path.join(args.checkpoint, f"diagnose_{args.split}"), "--out")
    summary, picture = diagnose(args.checkpoint, args.split, args.queries, args.t, args.seed, tuple(rest), not args.no_progress)
    os.makedirs(out, exist_ok=True)
    viz.write_png(os.path.join(out, "attention.png"), picture)
    text = results_markdown(summary)
    with open(os.path.join(out, "diagnose.md"), "w") as f:
        f.write(text)
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(text)
