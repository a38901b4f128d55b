"""The ``data`` config section: every number of the input pipeline, with the official values.

Defaults follow ``configs/PoseQueryDiffusion_S3D.yaml`` (stage 1), ``configs/PoseLocalRefiner_
S3D_Dense.yaml`` and ``DisCo_model/pose_local_refiner.py::PoseRefinerDataset`` (stage 2).
Deviations from the official code are switches here and are named in the field comments.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

from cf2loc_jax.core.errors import InputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
REPRESENTATIONS = ("gray", "onehot")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Input pipeline settings (a plain dataclass; build one from a ConfigDict section with
    :meth:`from_mapping`)."""

    # Observation image. The official loader feeds images as stored (S3D/ZInD: 360x640); an
    # image of another size is resized here with PIL bilinear (a deviation, off for 360x640).
    image_size: tuple[int, int] = (360, 640)  # (H, W)
    image_mean: tuple[float, float, float] = IMAGENET_MEAN
    image_std: tuple[float, float, float] = IMAGENET_STD
    # Zero-pad H and W up to a multiple of this after normalisation (14 for the ViT, as the
    # official image encoder does); 0 leaves the image at image_size (the model pads).
    pad_to_multiple: int = 0

    # Full floorplan for stage 1: official ``floorplan_img_size`` and representation ("gray":
    # the RGB-converted map resized with PIL bicubic, ToTensor, channel mean; "onehot": the
    # 5-class labels resized nearest).
    floorplan_size: tuple[int, int] = (256, 256)  # (H, W)
    floorplan_representation: str = "gray"

    # Joint map-pose rot90 augmentation (training only): with probability p, k from ks.
    rot90_p: float = 0.5
    rot90_ks: tuple[int, ...] = (1, 2, 3)

    # Training only (ours): a cf2loc_jax.cache store of the train split's frozen image path; the
    # training stream reads it instead of decoding and encoding the photos (evaluation always reads
    # the photos). "" = off.
    feature_cache: str = ""

    # Order and batching. Training streams are shuffled per epoch from (seed, epoch) and
    # repeated; evaluation streams are one ordered pass.
    batch_size: int = 8
    seed: int = 42
    num_workers: int = 2  # worker processes (0 = in the calling process)
    worker_buffer_size: int = 2  # batches each worker keeps ready
    read_threads: int = 2  # threads per worker reading batches
    drop_remainder_eval: bool = False
    map_cache_size: int = 8  # decoded scene maps kept per process

    # Stage 2: candidate = ground truth jittered by a mixture (official _sample_candidate):
    # Gaussian components (sigma_m, sigma_deg) with the first weights, then a uniform disc of
    # radius refiner_max_delta_m and a uniform angle in +-refiner_max_delta_deg; offsets are
    # clipped to that radius and angle.
    jitter_weights: tuple[float, ...] = (0.5, 0.3, 0.2)
    jitter_sigma_m: tuple[float, ...] = (0.3, 0.8)
    jitter_sigma_deg: tuple[float, ...] = (10.0, 25.0)
    refiner_max_delta_m: float = 1.5
    refiner_max_delta_deg: float = 45.0
    refiner_score_sigma_m: float = 0.5
    refiner_score_sigma_deg: float = 20.0
    refiner_crop_size_m: float = 5.0
    refiner_crop_out_size: int = 256
    refiner_representation: str = "gray"
    refiner_oriented_crop: bool = True  # False: the official axis-aligned ablation
    refiner_eval_seed: int = 42  # official refiner_val_seed: fixed candidates for evaluation
    # Ours, off officially (0): with this probability a training candidate is a hard negative,
    # the kind of wrong hypothesis stage 1 produces -- half near the truth with the heading off
    # by negative_min_deg..180 deg, half anywhere in the map -- so that the score learns to rank
    # K > 1 candidates; its residual losses are masked (only the score is trained on it).
    jitter_negative_p: float = 0.0
    negative_min_deg: float = 60.0

    def __post_init__(self):
        def bad(field: str, why: str):
            raise InputError(f"data.{field} {why} (got {getattr(self, field)!r})")

        for f in ("image_size", "floorplan_size"):
            v = getattr(self, f)
            if len(v) != 2 or min(v) < 1:
                bad(f, "must be two positive integers (H, W)")
        if len(self.image_mean) != 3 or len(self.image_std) != 3 or min(self.image_std) <= 0:
            bad("image_std", "and image_mean must be 3 values, std > 0")
        for f in ("pad_to_multiple", "num_workers", "map_cache_size"):
            if getattr(self, f) < 0:
                bad(f, "must be >= 0")
        for f in ("batch_size", "worker_buffer_size", "read_threads", "refiner_crop_out_size"):
            if getattr(self, f) < 1:
                bad(f, "must be >= 1")
        for f in ("floorplan_representation", "refiner_representation"):
            if getattr(self, f) not in REPRESENTATIONS:
                bad(f, f"must be one of {', '.join(REPRESENTATIONS)}")
        if not 0.0 <= self.rot90_p <= 1.0:
            bad("rot90_p", "must lie in [0, 1]")
        if not self.rot90_ks or any(k not in (0, 1, 2, 3) for k in self.rot90_ks):
            bad("rot90_ks", "must be a non-empty list of 0..3")
        if not 0.0 <= self.jitter_negative_p < 1.0:
            bad("jitter_negative_p", "must lie in [0, 1)")
        if not 0.0 < self.negative_min_deg <= 180.0:
            bad("negative_min_deg", "must lie in (0, 180]")
        for f in ("seed", "refiner_eval_seed"):
            if not 0 <= getattr(self, f) < 2**32:
                bad(f, "must lie in [0, 2**32)")
        n = len(self.jitter_sigma_m)
        if len(self.jitter_sigma_deg) != n or len(self.jitter_weights) != n + 1:
            bad("jitter_weights", "needs one weight per Gaussian (jitter_sigma_m/_deg) plus the uniform one")
        if min(self.jitter_weights) < 0 or not math.isclose(sum(self.jitter_weights), 1.0, abs_tol=1e-6):
            bad("jitter_weights", "must be >= 0 and sum to 1")
        for f in ("refiner_max_delta_m", "refiner_max_delta_deg", "refiner_score_sigma_m",
                  "refiner_score_sigma_deg", "refiner_crop_size_m"):
            if not getattr(self, f) > 0:
                bad(f, "must be > 0")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "DataConfig":
        """From a dict or ``ml_collections.ConfigDict`` section; lists become tuples."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise InputError(f"unknown data config keys: {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in values.items()})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
