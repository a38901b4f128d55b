"""The official CF2Loc coarse-to-fine query (PyTorch, CPU) at the official size, for ``bench.stage2``.

Extends :class:`cf2loc_jax.bench.official_stage1.Official` (same stand-ins, same seeded stage
1) with the official S3D dense refiner (``configs/PoseLocalRefiner_S3D_Dense.yaml``): a
``PoseLocalRefinerLightning`` built on a ``torch.save`` of the randomised stage 1 (so its
frozen image-branch copy holds stage 1's weights, as after the official training), its other
weights randomised with the fixture script's seeded :func:`randomize_state`.

Timed pieces (batch 1, ``torch.inference_mode``), the body of the query loop of
``eval/eval_pose_local_refiner.py`` (its own functions, imported from the checkout):

- ``stage1``: ``condition_encoder`` + ``sample_from_context`` + ``select_pose_mode`` +
  ``topk(density, K)`` -> the candidates;
- ``encode_image``: ``refiner.refiner.encode_image(obs_img)``, the second image encoding;
- ``crop``: ``build_local_maps`` (host OpenCV crops of the full-resolution map, one per
  candidate, ``crop_to_refiner_tensor``);
- ``refiner``: the refiner forward on the crops and image tokens + ``apply_local_delta_to_pose``;
- ``end_to_end``: all of the above and the ``argmax`` over the scores (``refine_candidates``).

:meth:`OfficialTwoStage.batched_query` is the same query for a batch of B queries (for
``bench.throughput``): the official eval loop runs one query at a time, so it batches what its
functions take batched (stage 1, the image encoding, the refiner forward) and crops on the host
query by query.

Not timed on either side: reading the map from disk (``load_refiner_map_np``).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Callable

import numpy as np

from cf2loc_jax.bench.official_stage1 import Official

REFINER_CONFIG = "PoseLocalRefiner_S3D_Dense.yaml"
EVAL_SCRIPT = Path("eval") / "eval_pose_local_refiner.py"
IMAGE_BRANCH = ("image_encoder.", "image_norm.", "image_mixer.")


class OfficialTwoStage(Official):
    """The official stage 1 and dense refiner with seeded random weights (a context manager)."""

    def __init__(self, threads: int, top_k: int = 1):
        super().__init__(threads)
        self.top_k = top_k

    def __enter__(self) -> "OfficialTwoStage":
        super().__enter__()
        import sys

        import torch
        import yaml

        source = Path(next(p for p in sys.path if (Path(p) / "DisCo_model").is_dir()))
        fixtures = self._fixtures
        from DisCo_model.pose_local_refiner import PoseLocalRefinerLightning

        tmp = Path(self._tmp)
        baseline = tmp / "stage1.ckpt"
        torch.save({"state_dict": self.model.state_dict()}, baseline)
        cfg = yaml.safe_load((source / "configs" / REFINER_CONFIG).read_text())
        cfg.update(dptv2_ckpt_path=self.config["dptv2_ckpt_path"], baseline_checkpoint_path=str(baseline))
        self.refiner_config = cfg
        self.refiner = PoseLocalRefinerLightning(cfg).eval()
        state, _ = fixtures.randomize_state(self.refiner.refiner, np.random.default_rng(self.seed + 1))
        for k in [k for k in state if k.startswith(IMAGE_BRANCH)]:  # the frozen copy keeps stage 1's weights
            state[k] = self.state["condition_encoder." + k]
        self.refiner.refiner.load_state_dict({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()})
        self.refiner_state = {"refiner." + k: v for k, v in state.items()}
        spec = importlib.util.spec_from_file_location("cf2loc_official_eval_refiner", source / EVAL_SCRIPT)
        self.eval_module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(self.eval_module)
        return self

    def _candidates(self, x: dict):
        """Stage 1 of the eval loop for a batch ``x``: the particles ``[B, P, 3]`` and the
        ``top_k`` densest of them per query ``[B, K, 3]``."""
        t, m = self.torch, self.model
        tokens, coords, glob = m.condition_encoder(x["image"], x["floorplan"])
        poses = m.sample_from_context(tokens, coords, glob, x["wh"])
        _, density = m.select_pose_mode(poses)
        index = t.topk(density, k=self.top_k, dim=1).indices
        return poses, t.take_along_dim(poses, index[..., None], dim=1)

    def _crops(self, raw_map: np.ndarray, cand):
        """``build_local_maps`` (host OpenCV crops of ``raw_map``) for candidates ``[K, 3]``."""
        cfg = self.refiner_config
        return self.eval_module.build_local_maps(
            raw_map, cand, crop_size_meters=float(cfg["refiner_crop_size_meters"]),
            map_res=float(cfg["datasets"]["map_res"]), output_size=int(cfg["refiner_crop_output_size"]),
            representation=cfg["datasets"]["refiner_floorplan_representation"],
            oriented=bool(cfg["datasets"]["refiner_oriented_crop"]),
        )

    def _refine(self, local, cand, wh, tokens):
        """The refiner forward on crops ``[N, C, S, S]`` of candidates ``[N, 3]`` +
        ``apply_local_delta_to_pose``: the refined poses ``[N, 3]`` and their score logits."""
        out = self.refiner(None, local, cand, wh, tokens)
        res = float(self.refiner_config["datasets"]["map_res"])
        refined = self.eval_module.apply_local_delta_to_pose(cand, out["delta_xy_m"], out["delta_theta"],
                                                             map_res=res, wh=wh)
        return refined, out["score_logit"]

    def _timed(self, fn: Callable[[], object]) -> Callable[[], object]:
        def timed():
            with self.torch.inference_mode():
                return fn()
        return timed

    def two_stage_pieces(self, x: dict, raw_map: np.ndarray) -> dict[str, Callable[[], object]]:
        """Zero-argument callables for the timed pieces (module docstring) of one query ``x``
        (:meth:`inputs`) on the full-resolution uint8 map ``raw_map [H, W]``."""
        t, ev = self.torch, self.eval_module
        device = t.device("cpu")

        def candidates():
            return self._candidates(x)[1][0]

        def end_to_end():
            cand = candidates()
            tokens = self.refiner.refiner.encode_image(x["image"])
            refined, scores = ev.refine_candidates(self.refiner, tokens, raw_map, cand, x["wh"],
                                                   self.refiner_config, device)
            return refined[t.argmax(scores)]

        with t.inference_mode():
            cand = candidates()
            tokens = self.refiner.refiner.encode_image(x["image"])
            local = self._crops(raw_map, cand)
        wh = x["wh"].expand(len(cand), -1)
        return {
            "stage1": self._timed(candidates),
            "encode_image": self._timed(lambda: self.refiner.refiner.encode_image(x["image"])),
            "crop": self._timed(lambda: self._crops(raw_map, cand)),
            "refiner": self._timed(lambda: self._refine(local, cand, wh, tokens.expand(len(cand), -1, -1))),
            "end_to_end": self._timed(end_to_end),
        }

    def batched_query(self, x: dict, raw_map: np.ndarray) -> Callable[[], object]:
        """The whole query for a batch ``x`` of B queries, batched as far as the official
        functions allow (its eval loop runs one query at a time): stage 1 and the refiner's
        image encoding over the batch, the host crops query by query (``build_local_maps``), one
        refiner forward over all B x K crops; returns the final poses ``[B, 3]``."""
        t = self.torch

        def query():
            _, cand = self._candidates(x)
            b, k = cand.shape[:2]
            tokens = self.refiner.refiner.encode_image(x["image"])
            local = t.cat([self._crops(raw_map, c) for c in cand])
            flat = cand.reshape(b * k, 3)
            refined, scores = self._refine(local, flat, x["wh"].repeat_interleave(k, 0),
                                           tokens.repeat_interleave(k, 0))
            best = t.argmax(scores.reshape(b, k), dim=1)
            return refined.reshape(b, k, 3)[t.arange(b), best]

        return self._timed(query)

    def two_stage_reference(self, x: dict, raw_map: np.ndarray, noise: np.ndarray) -> dict[str, np.ndarray]:
        """The official candidates, crops and final pose from the initial particles ``noise``."""
        t, m, ev = self.torch, self.model, self.eval_module
        cfg = self.refiner_config
        with t.inference_mode(), self._fixed_randn(noise):
            tokens, coords, glob = m.condition_encoder(x["image"], x["floorplan"])
            poses = m.sample_from_context(tokens, coords, glob, x["wh"])
            _, density = m.select_pose_mode(poses)
            cand = poses[0, t.topk(density[0], k=self.top_k).indices]
            image_tokens = self.refiner.refiner.encode_image(x["image"])
            refined, scores = ev.refine_candidates(self.refiner, image_tokens, raw_map, cand, x["wh"], cfg,
                                                   t.device("cpu"))
        return {"candidates": cand.numpy(), "refined": refined.numpy(), "score": scores.numpy(),
                "pose": refined[t.argmax(scores)].numpy()}
