"""Which per-frame likelihood can a tracker use? ``python -m cf2loc_jax.studies.likelihoods --checkpoint
RUN --sequences ROOT [--split val] [--every 4]``.

For frames of a split's walks, each candidate likelihood scores the true pose and the frame's own
cold stage-1 samples that are wrong (farther than 1 m or 30 deg from the truth); reported is the
probability that the truth outscores a wrong sample (0.5: the likelihood cannot tell them apart;
below 0.5: it prefers the model's mistakes). These wrong samples are exactly the hypotheses a
tracker has to weigh down. Candidates: the diffusion-ELBO energy at several steps
(:func:`~cf2loc_jax.tracking.particle.elbo_log_likelihood`), the kernel density of the cold samples
(:func:`~cf2loc_jax.tracking.particle.kde_log_likelihood`), the refiner's score, and ray matching
(:func:`~cf2loc_jax.tracking.particle.raymatch_log_likelihood`) of the depth head's and of the true
depth40.
"""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.core.errors import ArgumentParser, cli
from cf2loc_jax.data.pipeline import stage1_loader
from cf2loc_jax.data.sequences import open_sequences
from cf2loc_jax.evaluation import metrics, raymatch
from cf2loc_jax.localization.inference import SamplerConfig, candidate_crops, load_run, refine
from cf2loc_jax.models import experiment
from cf2loc_jax.models.stage1 import Stage1Model
from cf2loc_jax.tracking import histogram, particle
from cf2loc_jax.tracking.run import pad_stack, free_space

ELBO_STEPS = ((20,), (50,), (150,), (400,), (50, 150))
ELBO_DRAWS = 4  # noise draws averaged per step (less variance than the tracker's one)


def _auc(truth: np.ndarray, others: np.ndarray, wrong: np.ndarray) -> list[float]:
    """Per frame, P(truth > a wrong sample) (ties count half); frames without a wrong sample skipped."""
    out = []
    for t, o, w in zip(truth, others, wrong):
        if w.any():
            out.append(float(np.mean(t > o[w]) + 0.5 * np.mean(t == o[w])))
    return out


def measure(checkpoint: str, root: str, split: str = "val", every: int = 4, batch_size: int = 16,
            seed: int = 0, raymatch_cache: str | None = None) -> dict[str, dict[str, float]]:
    run = load_run(checkpoint)
    raymatch.require_depth_head(run.stage1, checkpoint)
    ds = open_sequences(root, split)
    sampler = SamplerConfig.from_config(run.config)
    cfg = particle.TrackerConfig()
    rcfg = raymatch.RayMatchConfig()
    v1, vr = run.stage1_vars, run.refiner_vars
    sign = ds.frames.layout.ray_sign
    ids = np.concatenate([s.frame_ids[::every] for s in ds.sequences])
    data_cfg = dataclasses.replace(experiment.data_config(run.config), batch_size=batch_size)

    @jax.jit
    def cold(image, fp, wh, res, key):
        enc = run.stage1.apply(v1, image, fp, method=Stage1Model.encode)
        ctx = run.stage1.apply(v1, enc, wh, res, method=Stage1Model.context)
        depth = run.stage1.apply(v1, enc.image_tokens, method=Stage1Model.predict_depth)
        return enc.image_tokens, ctx, depth, particle.propose(run.stage1, v1, ctx, None, wh, key, sampler, cfg)

    @functools.partial(jax.jit, static_argnums=(4,))
    def elbo(ctx, poses, wh, key, steps):
        c = dataclasses.replace(cfg, elbo_timesteps=steps, temperature=1.0)
        draws = [particle.elbo_log_likelihood(run.stage1, v1, ctx, poses, wh, jax.random.fold_in(key, d), sampler, c)
                 for d in range(ELBO_DRAWS)]
        return sum(draws) / ELBO_DRAWS

    @jax.jit
    def score(full, poses, wh, res, tokens):
        b, k = poses.shape[:2]
        local = candidate_crops(run.refiner, full, poses, float(ds.sequences[0].resolution))
        return refine(run.refiner, vr, local, poses, jnp.ones((b, k), bool), wh, res, tokens).score

    found: dict[str, list[float]] = {}
    with stage1_loader(ds.frames, data_cfg, training=False, frames=ids) as loader:
        for i, batch in enumerate(loader):
            image, fp, wh, res = (jnp.asarray(batch[k]) for k in ("image", "floorplan", "wh", "resolution"))
            key = jax.random.fold_in(jax.random.PRNGKey(seed), i)
            tokens, ctx, depth, samples = cold(image, fp, wh, res, key)
            true = jnp.asarray(batch["pose"])[:, None]
            poses = jnp.concatenate([true, samples], 1)
            xy, th = metrics.pose_errors(np.asarray(samples), np.asarray(true), np.asarray(res)[:, None])
            wrong = (xy > 1.0) | (th > 30.0)
            scenes = [ds.frames.locate(int(f))[0] for f in batch["frame_id"]]
            grays = [ds.frames.maps(s, "gray") for s in scenes]
            tables = [raymatch.cached_table(g, float(r), rcfg, ds.frames.scenes[s].name,
                                            raymatch.table_grid(g, float(r), rcfg), raymatch_cache)
                      for g, s, r in zip(grays, scenes, np.asarray(res))]
            grids = histogram.stack_grids(tables, [free_space(g, ds.frames.scenes[s].dir, float(r))
                                                   for g, s, r in zip(grays, scenes, np.asarray(res))])
            lls = {f"elbo, t = {list(steps)}": elbo(ctx, poses, wh, key, steps) for steps in ELBO_STEPS}
            lls["kde of the 64 cold samples"] = particle.kde_log_likelihood(poses, samples, res, cfg)
            if run.two_stage:
                full = pad_stack([g[..., None].astype(np.float32) for g in grays], 255.0)
                lls["refiner score"] = score(jnp.asarray(full), poses, wh, res, tokens)
            for name, d in (("ray matching, depth head", depth), ("ray matching, true depth40", batch["depth"])):
                rays = raymatch.depth_to_rays(jnp.asarray(d), rcfg, sign)
                lls[name] = particle.raymatch_log_likelihood(poses, rays, grids, rcfg, 1.0)
            for name, ll in lls.items():
                ll = np.asarray(ll)
                found.setdefault(name, []).extend(_auc(ll[:, 0], ll[:, 1:], wrong))
    return {k: {"p_truth_beats_wrong_sample": float(np.mean(v)), "frames": len(v)} for k, v in found.items()}


@cli
def main(argv: list[str] | None = None) -> None:
    p = ArgumentParser(prog="python -m cf2loc_jax.studies.likelihoods", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a refiner run with a stage-1 depth head")
    p.add_argument("--sequences", required=True, help="a sequence dataset root (docs/sequences.md)")
    p.add_argument("--split", default="val")
    p.add_argument("--every", type=int, default=4, help="every k-th frame of each walk")
    p.add_argument("--raymatch-cache", default=None)
    a = p.parse_args(argv)
    print(json.dumps(measure(a.checkpoint, a.sequences, a.split, a.every, raymatch_cache=a.raymatch_cache), indent=1))


if __name__ == "__main__":
    main()
