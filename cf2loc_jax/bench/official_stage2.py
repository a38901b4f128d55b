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

    def two_stage_pieces(self, x: dict, raw_map: np.ndarray) -> dict[str, Callable[[], object]]:
        """Zero-argument callables for the timed pieces (module docstring) of one query ``x``
        (:meth:`inputs`) on the full-resolution uint8 map ``raw_map [H, W]``."""
        t, m, ev = self.torch, self.model, self.eval_module
        cfg = self.refiner_config
        res = float(cfg["datasets"]["map_res"])
        device = t.device("cpu")

        def candidates():
            tokens, coords, glob = m.condition_encoder(x["image"], x["floorplan"])
            poses = m.sample_from_context(tokens, coords, glob, x["wh"])
            _, density = m.select_pose_mode(poses)
            return poses[0, t.topk(density[0], k=self.top_k).indices]

        def crop(cand):
            return ev.build_local_maps(
                raw_map, cand, crop_size_meters=float(cfg["refiner_crop_size_meters"]), map_res=res,
                output_size=int(cfg["refiner_crop_output_size"]),
                representation=cfg["datasets"]["refiner_floorplan_representation"],
                oriented=bool(cfg["datasets"]["refiner_oriented_crop"]),
            )

        def end_to_end():
            cand = candidates()
            tokens = self.refiner.refiner.encode_image(x["image"])
            refined, scores = ev.refine_candidates(self.refiner, tokens, raw_map, cand, x["wh"], cfg, device)
            return refined[t.argmax(scores)]

        with t.inference_mode():
            cand = candidates()
            tokens = self.refiner.refiner.encode_image(x["image"])
            local = crop(cand)
        wh = x["wh"].expand(len(cand), -1)

        def refine():
            out = self.refiner(None, local, cand, wh, tokens.expand(len(cand), -1, -1))
            return ev.apply_local_delta_to_pose(cand, out["delta_xy_m"], out["delta_theta"], map_res=res, wh=wh)

        def run(fn):
            def timed():
                with t.inference_mode():
                    return fn()
            return timed

        return {
            "stage1": run(candidates),
            "encode_image": run(lambda: self.refiner.refiner.encode_image(x["image"])),
            "crop": run(lambda: crop(cand)),
            "refiner": run(refine),
            "end_to_end": run(end_to_end),
        }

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
