"""Per-sample transforms of the input pipeline (NumPy/PIL/OpenCV only; they run in workers).

Stage 1 (``DisCo_model/disco_dataset.py::__getitem__``): ImageNet-normalised image, the full
floorplan at ``floorplan_size`` (gray or one-hot), the pose and map size ``wh`` after the
joint rot90 augmentation. Stage 2 (``pose_local_refiner.py::PoseRefinerDataset``): a candidate
= ground truth jittered by the official mixture, the oriented crop around it, and the targets
(ground-truth residual in the candidate's frame, score target).

Each transform is a picklable callable ``(frame_index, rng) -> dict`` for grain's
``MapDataset.random_map``: ``rng`` is derived from the seed and the element's stream position,
so every sample is a pure function of (seed, position).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np
from PIL import Image

from cf2loc_jax.core import geometry
from cf2loc_jax.floorplan import plan as floorplan
from cf2loc_jax.data.config import DataConfig
from cf2loc_jax.data.feature_cache import FIELDS, SplitFeatures
from cf2loc_jax.data.layouts import FrameDataset, Scene
from cf2loc_jax.core.errors import InputError

UINT8_MAX = np.float32(255.0)


# --------------------------------------------------------------------------- image


def normalize_image(rgb: np.ndarray, mean, std) -> np.ndarray:
    """uint8 RGB ``[H, W, 3]`` -> float32 ``(x / 255 - mean) / std``: torchvision ``ToTensor`` +
    ``Normalize``, the same float32 operations in the same order."""
    x = rgb.astype(np.float32)
    x /= UINT8_MAX
    x -= np.asarray(mean, np.float32)
    x /= np.asarray(std, np.float32)
    return x


def pad_to_multiple(x: np.ndarray, multiple: int) -> np.ndarray:
    """Zero-pad ``[H, W, C]`` at the bottom and right to multiples of ``multiple`` (0: none)."""
    if multiple <= 1:
        return x
    h, w = x.shape[:2]
    ph, pw = -h % multiple, -w % multiple
    if ph == 0 and pw == 0:
        return x
    return np.pad(x, ((0, ph), (0, pw), (0, 0)))


def prepare_image(rgb: np.ndarray, cfg: DataConfig) -> np.ndarray:
    """The encoder input: resized to ``image_size`` if needed, normalised, optionally padded."""
    h, w = cfg.image_size
    if rgb.shape[:2] != (h, w):
        rgb = np.asarray(Image.fromarray(rgb).resize((w, h), Image.Resampling.BILINEAR))
    return pad_to_multiple(normalize_image(rgb, cfg.image_mean, cfg.image_std), cfg.pad_to_multiple)


# --------------------------------------------------------------------------- floorplans


def floorplan_source(ds: FrameDataset, scene_index: int, representation: str) -> np.ndarray:
    """What the full-map input is made from: the map file (gray) or its 5-class labels."""
    if representation == "gray":
        return ds.maps(scene_index, "file")
    labels = ds.maps(scene_index, "labels")
    if labels is None:
        scene = ds.scenes[scene_index]
        raise InputError("the onehot representation needs a semantic map (floorplan_semantic.png)", scene.dir)
    return labels


def floorplan_input(src: np.ndarray, size: tuple[int, int], representation: str) -> np.ndarray:
    """float32 ``[h, w, C]``: gray -> PIL bicubic resize, /255, channel mean (C = 1);
    onehot -> labels resized nearest, one-hot (C = 5). The official ``_load_floorplan``."""
    h, w = size
    if representation == "gray":
        resized = np.asarray(Image.fromarray(np.ascontiguousarray(src)).resize((w, h), Image.Resampling.BICUBIC))
        x = resized.astype(np.float32) / UINT8_MAX
        return x[..., None] if x.ndim == 2 else x.mean(axis=-1, keepdims=True)
    labels = np.asarray(Image.fromarray(np.ascontiguousarray(src)).resize((w, h), Image.Resampling.NEAREST))
    return floorplan.onehot(labels)


def refiner_source(ds: FrameDataset, scene_index: int, representation: str) -> np.ndarray:
    """The map the refiner crops: the gray map file, or the 5-class labels (official
    ``load_refiner_map_np``; like it, a colour map cannot give gray crops)."""
    if representation == "onehot":
        return floorplan_source(ds, scene_index, "onehot")
    src = ds.maps(scene_index, "file")
    if src.ndim == 3 and not (src[..., :1] == src).all():
        raise InputError("gray refiner crops need a gray map; set data.refiner_representation to onehot",
                         ds.scenes[scene_index].map_path)
    return src if src.ndim == 2 else src[..., 0]


NEGATIVE_NEAR_SIGMA_M = 0.5  # position spread of the near hard negatives


def sample_rot90(rng: np.random.Generator, cfg: DataConfig) -> int:
    """The augmentation's ``k``: 0 with probability ``1 - p``, else one of ``rot90_ks``."""
    if cfg.rot90_p <= 0.0 or rng.random() >= cfg.rot90_p:
        return 0
    return int(cfg.rot90_ks[int(rng.integers(len(cfg.rot90_ks)))])


# --------------------------------------------------------------------------- stage 2


def sample_candidate(pose: np.ndarray, wh: tuple[int, int], resolution: float, rng: np.random.Generator,
                     cfg: DataConfig) -> np.ndarray:
    """Official ``_sample_candidate``: pick a mixture component, offset the position (map axes,
    metres) and heading, clip to the disc / angle limits and to the map."""
    max_m, max_th = cfg.refiner_max_delta_m, math.radians(cfg.refiner_max_delta_deg)
    u = float(rng.random())
    component = int(np.searchsorted(np.cumsum(cfg.jitter_weights), u, side="right"))
    if component < len(cfg.jitter_sigma_m):
        offset = rng.normal(0.0, cfg.jitter_sigma_m[component], size=2)
        dtheta = float(rng.normal(0.0, math.radians(cfg.jitter_sigma_deg[component])))
    else:
        radius = max_m * math.sqrt(float(rng.random()))
        angle = float(rng.uniform(0.0, 2.0 * math.pi))
        offset = np.array([math.cos(angle), math.sin(angle)]) * radius
        dtheta = float(rng.uniform(-max_th, max_th))
    norm = float(np.linalg.norm(offset))
    if norm > max_m:
        offset = offset / norm * max_m
    dtheta = float(np.clip(dtheta, -max_th, max_th))
    cand = np.asarray(pose, dtype=np.float64).copy()
    cand[:2] += offset / resolution
    cand[0] = np.clip(cand[0], 0.0, max(wh[0] - 1.0, 0.0))
    cand[1] = np.clip(cand[1], 0.0, max(wh[1] - 1.0, 0.0))
    cand[2] = geometry.wrap_angle(cand[2] + dtheta)
    return cand


def sample_negative(pose: np.ndarray, wh: tuple[int, int], resolution: float, rng: np.random.Generator,
                    cfg: DataConfig) -> np.ndarray:
    """A hard negative candidate (``data.jitter_negative_p``, ours): half the time near the truth
    (N(0, 0.5 m)) with the heading off by ``negative_min_deg``..180 deg either way, else a uniform
    pose anywhere in the map."""
    cand = np.asarray(pose, dtype=np.float64).copy()
    if rng.random() < 0.5:
        cand[:2] += rng.normal(0.0, NEGATIVE_NEAR_SIGMA_M, size=2) / resolution
        off = math.radians(rng.uniform(cfg.negative_min_deg, 180.0)) * (1.0 if rng.random() < 0.5 else -1.0)
        cand[2] = geometry.wrap_angle(cand[2] + off)
    else:
        cand[:2] = rng.uniform(0.0, 1.0, size=2) * (np.asarray(wh, np.float64) - 1.0)
        cand[2] = rng.uniform(0.0, 2.0 * math.pi)
    cand[0] = np.clip(cand[0], 0.0, max(wh[0] - 1.0, 0.0))
    cand[1] = np.clip(cand[1], 0.0, max(wh[1] - 1.0, 0.0))
    return cand


def refiner_targets(pose: np.ndarray, cand: np.ndarray, resolution: float, cfg: DataConfig) -> dict[str, np.ndarray]:
    """Ground-truth residual in the candidate frame (metres, radians) and the score target
    ``exp(-0.5 (e_xy / sigma_m)^2 - 0.5 (e_theta / sigma_theta)^2)``."""
    dxy = geometry.to_local(cand, pose[None, :2])[0] * resolution
    dtheta = float(geometry.angle_diff(pose[2], cand[2]))
    e_xy = float(np.linalg.norm(pose[:2] - cand[:2])) * resolution
    score = math.exp(-0.5 * (e_xy / cfg.refiner_score_sigma_m) ** 2
                     - 0.5 * (dtheta / math.radians(cfg.refiner_score_sigma_deg)) ** 2)
    return {"target_dxy_m": dxy.astype(np.float32), "target_dtheta": np.float32(dtheta),
            "score_target": np.float32(score)}


def refiner_crop(src: np.ndarray, pose: np.ndarray, resolution: float, cfg: DataConfig) -> np.ndarray:
    """The refiner's input crop around ``pose`` (the official OpenCV crop, then
    :func:`local_map_input`): oriented or axis-aligned, area for gray, nearest for labels."""
    crop_fn = floorplan.crop_oriented if cfg.refiner_oriented_crop else floorplan.crop_axis_aligned
    onehot = cfg.refiner_representation == "onehot"
    crop = crop_fn(src, pose, resolution, cfg.refiner_crop_size_m, cfg.refiner_crop_out_size,
                   nearest=onehot, border_value=floorplan.LABEL_OTHER if onehot else 255)
    return local_map_input(crop, cfg.refiner_representation)


def local_map_input(crop: np.ndarray, representation: str) -> np.ndarray:
    """Refiner crop -> float32 ``[s, s, C]``: gray / 255 (C = 1) or one-hot (C = 5)."""
    if representation == "gray":
        return (crop.astype(np.float32) / UINT8_MAX)[..., None]
    return floorplan.onehot(np.clip(crop, 0, floorplan.NUM_LABELS - 1))


# --------------------------------------------------------------------------- transforms


def _rotated(src: np.ndarray, pose: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    if k == 0:
        return src, pose
    m, p = geometry.rot90_map_pose(src, pose, k)
    return np.ascontiguousarray(m), p


@dataclasses.dataclass(frozen=True)
class FrameTransform:
    """Frame index -> sample: the fields both stages share (image, pose and ``wh`` after the
    rot90 augmentation, resolution, ``rot_k``, ``frame_id``) plus the stage's own."""

    dataset: FrameDataset
    config: DataConfig
    training: bool
    features: SplitFeatures | None = None  # a feature cache's split: its field replaces the photo
    stage: ClassVar[int]

    def source(self, scene_index: int) -> np.ndarray:
        """The map the stage rotates with the pose."""
        raise NotImplementedError

    def fields(self, src: np.ndarray, pose: np.ndarray, scene: Scene, frame: int, rng: np.random.Generator) -> dict:
        """The stage's own fields, from the rotated map and pose."""
        raise NotImplementedError

    def __call__(self, index, rng: np.random.Generator) -> dict[str, np.ndarray]:
        ds = self.dataset
        s, f = ds.locate(int(index))
        scene = ds.scenes[s]
        k = sample_rot90(rng, self.config) if self.training else 0
        src, pose = _rotated(self.source(s), scene.poses[f], k)
        h, w = src.shape[:2]
        if self.features is None:
            image = {"image": prepare_image(ds.read_image(int(index)), self.config)}
        else:
            image = {FIELDS[self.stage]: self.features[int(index)]}
        return {
            **image,
            "pose": pose.astype(np.float32),
            "wh": np.array([w, h], np.float32),
            "resolution": np.float32(scene.resolution),
            "rot_k": np.int32(k),
            "frame_id": np.int32(index),
            **self.fields(src, pose, scene, f, rng),
        }


class Stage1Transform(FrameTransform):
    """Stage 1: the full floorplan at ``floorplan_size`` and the depth rays."""

    stage = 1

    def source(self, scene_index: int) -> np.ndarray:
        return floorplan_source(self.dataset, scene_index, self.config.floorplan_representation)

    def fields(self, src, pose, scene, frame, rng) -> dict:
        cfg = self.config
        return {"floorplan": floorplan_input(src, cfg.floorplan_size, cfg.floorplan_representation),
                "depth": scene.depth[frame]}


class Stage2Transform(FrameTransform):
    """Stage 2: jittered candidate, the refiner crop around it, residual and score targets."""

    stage = 2

    def source(self, scene_index: int) -> np.ndarray:
        return refiner_source(self.dataset, scene_index, self.config.refiner_representation)

    def fields(self, src, pose, scene, frame, rng) -> dict:
        cfg = self.config
        h, w = src.shape[:2]
        negative = self.training and cfg.jitter_negative_p > 0 and rng.random() < cfg.jitter_negative_p
        sample = sample_negative if negative else sample_candidate
        cand = sample(pose, (w, h), scene.resolution, rng, cfg)
        return {"local_map": refiner_crop(src, cand, scene.resolution, cfg),
                "candidate": cand.astype(np.float32),
                "residual_weight": np.float32(0.0 if negative else 1.0),
                **refiner_targets(pose, cand, scene.resolution, cfg)}
