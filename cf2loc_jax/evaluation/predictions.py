"""What an evaluation keeps per query (:class:`Predictions`) and its ``predictions.jsonl`` records:
one format for CF2Loc and the ray-matching baselines."""

from __future__ import annotations

import dataclasses
from typing import Iterator

import jax
import numpy as np

from cf2loc_jax.data.layouts import FrameDataset
from cf2loc_jax.evaluation import metrics


@jax.tree_util.register_dataclass  # a pytree: processes merge their shares leaf by leaf
@dataclasses.dataclass
class Predictions:
    """Results of a split, in dataset order; the refined fields only for a two-stage run."""

    frame_ids: np.ndarray  # [N]
    pose: np.ndarray  # [N, 3] px: the stage-1 (coarse) pose
    true: np.ndarray  # [N, 3] px
    resolution: np.ndarray  # [N]
    particles: np.ndarray  # [N, P, 3] px
    modes: np.ndarray  # [N, K, 3] px: the refiner's candidates
    mode_density: np.ndarray  # [N, K]
    mode_valid: np.ndarray  # [N, K]
    stage1_ms: np.ndarray  # [N] per-query share of its batch's stage-1 time
    refined: np.ndarray | None = None  # [N, K, 3] px
    score: np.ndarray | None = None  # [N, K] refiner score logits
    final: np.ndarray | None = None  # [N, 3] px: the best-scored refined pose
    stage2_ms: np.ndarray | None = None  # [N] crops + refiner

    @property
    def two_stage(self) -> bool:
        return self.final is not None


def _px(q) -> list[float]:
    return [float(v) for v in q]


def prediction_records(dataset: FrameDataset, p: Predictions) -> Iterator[dict]:
    final = p.final if p.two_stage else p.pose
    xy, th = metrics.pose_errors(final, p.true, p.resolution)
    cxy, cth = metrics.pose_errors(p.pose, p.true, p.resolution)
    for i in range(len(p.frame_ids)):
        s, f = dataset.locate(int(p.frame_ids[i]))
        res = float(p.resolution[i])
        to_m = lambda q: [float(q[0]) * res, float(q[1]) * res, float(q[2])]  # noqa: E731
        rec = {
            "scene": dataset.scenes[s].name, "frame": f, "frame_id": int(p.frame_ids[i]), "resolution": res,
            "pred_px": _px(final[i]), "pred_m": to_m(final[i]),
            "true_px": _px(p.true[i]), "true_m": to_m(p.true[i]),
            "xy_error_m": float(xy[i]), "theta_error_deg": float(th[i]),
            "coarse_px": _px(p.pose[i]), "coarse_xy_error_m": float(cxy[i]), "coarse_theta_error_deg": float(cth[i]),
            "modes_px": [_px(m) for m in p.modes[i]],
            "mode_density": [float(v) for v in p.mode_density[i]],
            "stage1_ms": float(p.stage1_ms[i]),
        }
        if p.two_stage:
            rec.update(refined_px=[_px(m) for m in p.refined[i]], refined_score=[float(v) for v in p.score[i]],
                       stage2_ms=float(p.stage2_ms[i]))
        yield rec
