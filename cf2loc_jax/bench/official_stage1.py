"""The official CF2Loc stage 1 (PyTorch, CPU) at the official size, for ``bench.stage1``.

Used only when torch is installed and ``$CF2LOC_OFFICIAL`` points at a checkout of
CSU-HERO-Lab/CF2Loc (a work tree, or a git directory whose HEAD is exported to a temporary
folder). The official modules import ``pytorch_lightning`` and ``torchvision``; the stand-ins
and the seeded weight randomisation are those of ``tools/make_parity_fixtures`` (loaded from
that script, not copied). The model is the official S3D config
(``configs/PoseQueryDiffusion_S3D.yaml``) with a random DINOv2 ViT-S; its state dict is
converted with :func:`cf2loc_jax.weights.keys.convert_stage1`, so both sides run the same weights.

Timed pieces (batch 1, ``torch.inference_mode``), named like ours:

- ``backbone``: ``backbone.get_intermediate_layers(padded image, [11])``;
- ``map_encoder``: the map half of ``ImageConditionedMapEncoder.forward`` given the image
  tokens (ResNet trunk, projection, position MLP, map -> image attention, FFN), built from the
  official submodules and checked against the official forward's ``map_tokens``;
- ``sampler``: ``sample_from_context`` (map K/V cache, ``randn`` particles, DDIM, decode);
- ``end_to_end``: ``condition_encoder`` + ``sample_from_context`` + ``select_pose_mode``.
"""

from __future__ import annotations

import contextlib
import importlib.machinery
import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Callable

import numpy as np

ENV = "CF2LOC_OFFICIAL"
OFFICIAL_PACKAGES = ("DisCo_model", "pytorch_lightning", "torchvision")  # the checkout's and the shims'
FIXTURE_SCRIPT = Path(__file__).resolve().parents[2] / "tools" / "make_parity_fixtures"
OFFICIAL_CONFIG = "PoseQueryDiffusion_S3D.yaml"
SEED = 20240607


def available() -> str | None:
    """Why the official side cannot run here (``None`` when it can)."""
    if not os.environ.get(ENV):
        return f"${ENV} is not set"
    if importlib.util.find_spec("torch") is None:
        return "torch is not installed"
    if importlib.util.find_spec("yaml") is None:
        return "PyYAML is not installed"
    if not FIXTURE_SCRIPT.is_file():
        return f"{FIXTURE_SCRIPT} is missing"
    return None


def _fixture_script() -> ModuleType:
    """``tools/make_parity_fixtures`` as a module (its shims, source export and randomisation)."""
    loader = importlib.machinery.SourceFileLoader("cf2loc_make_parity_fixtures", str(FIXTURE_SCRIPT))
    spec = importlib.util.spec_from_loader(loader.name, loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


class Official:
    """The official stage-1 model with seeded random weights, and timed callables over it.

    Use as a context manager: the exported source, stand-ins and the ViT checkpoint live in a
    temporary folder until it closes.
    """

    def __init__(self, threads: int):
        self._stack = contextlib.ExitStack()
        self.threads = threads

    def __enter__(self) -> "Official":
        import torch
        import yaml

        torch.set_num_threads(self.threads)
        torch.manual_seed(SEED)
        fixtures = _fixture_script()
        tmp = Path(self._stack.enter_context(tempfile.TemporaryDirectory(prefix="cf2loc_bench_official_")))
        source = fixtures.official_source(Path(os.environ[ENV]), tmp)
        shims = tmp / "shims"
        shims.mkdir()
        fixtures.write_shims(shims)
        sys.path[:0] = [str(shims), str(source)]
        self._stack.callback(lambda: [sys.path.remove(p) for p in (str(shims), str(source)) if p in sys.path])
        # The official modules live in this temporary copy: forget them on exit, so that a later
        # Official (another copy) imports its own.
        self._stack.callback(lambda: [sys.modules.pop(k) for k in list(sys.modules)
                                      if k.split(".")[0] in OFFICIAL_PACKAGES])

        from DisCo_model.depth_anything_v2.dinov2 import DINOv2
        from DisCo_model.pose_query_diffusion import PoseQueryDiffusionLocalizer

        ckpt = tmp / "dav2_vits.pth"
        torch.save({"pretrained." + k: v for k, v in DINOv2("vits").state_dict().items()}, ckpt)
        cfg = yaml.safe_load((source / "configs" / OFFICIAL_CONFIG).read_text())
        cfg["dptv2_ckpt_path"] = str(ckpt)
        self.config = cfg
        self.model = PoseQueryDiffusionLocalizer(cfg).eval()
        self.state, _ = fixtures.randomize_state(self.model, np.random.default_rng(SEED))
        self._fixed_randn = fixtures.fixed_randn
        self._fixtures, self._tmp, self.seed = fixtures, tmp, SEED  # for subclasses (official_stage2)
        self.torch = torch
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    # ------------------------------------------------------------------ inputs and pieces

    def inputs(self, image: np.ndarray, floorplan: np.ndarray, wh: np.ndarray) -> dict:
        """NHWC NumPy inputs (ours) -> the official NCHW tensors."""
        t = self.torch
        return {
            "image": t.from_numpy(np.ascontiguousarray(image.transpose(0, 3, 1, 2))),
            "floorplan": t.from_numpy(np.ascontiguousarray(floorplan.transpose(0, 3, 1, 2))),
            "wh": t.from_numpy(np.asarray(wh, np.float32)),
        }

    def _padded(self, image):
        enc = self.model.condition_encoder.image_encoder
        h, w = image.shape[-2:]
        p = enc.patch_size
        return self.torch.nn.functional.pad(image, (0, -w % p, 0, -h % p))

    def image_tokens(self, image):
        ce = self.model.condition_encoder
        return ce.image_mixer(ce.image_norm(ce.image_encoder(image)))

    def map_tokens(self, floorplan, image_tokens):
        """The map half of the official condition encoder, from its own submodules."""
        ce = self.model.condition_encoder
        features = ce.map_projection(ce.map_encoder(floorplan))
        _, _, h, w = features.shape
        tokens = features.flatten(2).transpose(1, 2)
        coords = ce.build_map_coordinates(h, w, tokens.device, tokens.dtype, ce.coordinate_convention)
        tokens = ce.map_norm(tokens + ce.map_pos_mlp(coords).unsqueeze(0))
        attended, _ = ce.map_image_attn(query=tokens, key=image_tokens, value=image_tokens, need_weights=False)
        tokens = ce.map_image_norm(tokens + attended)
        return ce.map_ffn_norm(tokens + ce.map_ffn(tokens)), coords

    def pieces(self, x: dict) -> dict[str, Callable[[], object]]:
        """Zero-argument callables (each runs under ``inference_mode``) for the timed pieces."""
        t, m = self.torch, self.model
        ce = m.condition_encoder
        with t.inference_mode():
            map_tokens, coords, image_global = ce(x["image"], x["floorplan"])
            image_tokens = self.image_tokens(x["image"])
        padded = self._padded(x["image"])

        def run(fn):
            def timed():
                with t.inference_mode():
                    return fn()
            return timed

        def end_to_end():
            tokens, c, g = ce(x["image"], x["floorplan"])
            poses = m.sample_from_context(tokens, c, g, x["wh"])
            return m.select_pose_mode(poses)

        return {
            "backbone": run(lambda: ce.image_encoder.backbone.get_intermediate_layers(padded, [11])),
            "map_encoder": run(lambda: self.map_tokens(x["floorplan"], image_tokens)),
            "sampler": run(lambda: m.sample_from_context(map_tokens, coords, image_global, x["wh"])),
            "end_to_end": run(end_to_end),
        }

    def sampler_steps(self, x: dict, steps: int) -> Callable[[], object]:
        m, t = self.model, self.torch
        with t.inference_mode():
            encoded = m.condition_encoder(x["image"], x["floorplan"])

        def timed():
            with t.inference_mode():
                return m.sample_from_context(*encoded, x["wh"], num_steps=steps)

        return timed

    # ------------------------------------------------------------------ reference outputs

    def reference(self, x: dict, noise: np.ndarray) -> dict[str, np.ndarray]:
        """Official outputs for a parity check at full size: backbone tokens, image and map
        tokens, the global descriptor and the DDIM particles (pixels) from ``noise [B, P, 4]``;
        also checks that :meth:`map_tokens` reproduces the official forward."""
        t, m = self.torch, self.model
        ce = m.condition_encoder
        with t.inference_mode():
            map_tokens, coords, image_global = ce(x["image"], x["floorplan"])
            image_tokens = self.image_tokens(x["image"])
            ours, _ = self.map_tokens(x["floorplan"], image_tokens)
            if not t.equal(ours, map_tokens):
                raise AssertionError("bench map_tokens differs from the official condition encoder")
            backbone = ce.image_encoder.backbone.get_intermediate_layers(self._padded(x["image"]), [11])[0]
            with self._fixed_randn(noise):
                poses = m.sample_from_context(map_tokens, coords, image_global, x["wh"])
        return {
            "backbone": backbone.numpy(),
            "image_tokens": image_tokens.numpy(),
            "image_global": image_global.numpy(),
            "map_tokens": map_tokens.numpy(),
            "particles": poses.numpy(),
        }
