"""Localization errors and recalls (REFERENCE.md §4).

Position error in metres, angle error wrapped to [0, 180] deg. Recall at 0.1 / 0.5 / 1 m and at
(1 m and 30 deg). F3Loc and SemRayLoc count ``error < threshold``, the official CF2Loc code
``error <= threshold``: both are reported (``recall_lt_*`` and ``recall_le_*``). Best-of-N
oracle recalls over the first N particles follow the official evaluation.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from cf2loc_jax.core import geometry
from cf2loc_jax.floorplan import plan as floorplan

DISTANCE_THRESHOLDS_M = (0.1, 0.5, 1.0)
JOINT_THRESHOLD = (1.0, 30.0)  # metres, degrees
ORACLE_COUNTS = (8, 32, 64)
CHANCE_SAMPLES = 512  # random poses per query for the chance level


def pose_errors(pred_px: np.ndarray, true_px: np.ndarray, resolution) -> tuple[np.ndarray, np.ndarray]:
    """``(position error [m], angle error [deg])`` for poses ``[..., 3]`` in pixels."""
    pred_px, true_px = np.asarray(pred_px, np.float64), np.asarray(true_px, np.float64)
    res = np.asarray(resolution, np.float64)
    xy = np.linalg.norm(pred_px[..., :2] - true_px[..., :2], axis=-1) * res
    th = np.degrees(geometry.angle_error(pred_px[..., 2], true_px[..., 2]))
    return xy, th


def _name(t: float) -> str:
    return f"{t:g}m"


def recalls(xy_err: np.ndarray, th_err: np.ndarray) -> dict[str, float]:
    """Both recall conventions at the protocol's thresholds, in percent."""
    xy_err, th_err = np.asarray(xy_err), np.asarray(th_err)
    out: dict[str, float] = {}
    if xy_err.size == 0:
        return out
    d, a = JOINT_THRESHOLD
    for op, cmp in (("lt", np.less), ("le", np.less_equal)):
        for t in DISTANCE_THRESHOLDS_M:
            out[f"recall_{op}_{_name(t)}"] = 100.0 * float(np.mean(cmp(xy_err, t)))
        out[f"recall_{op}_{_name(d)}_{a:g}deg"] = 100.0 * float(np.mean(cmp(xy_err, d) & cmp(th_err, a)))
    return out


def oracle_recalls(particles_px: np.ndarray, true_px: np.ndarray, resolution) -> dict[str, float]:
    """Best-of-N (first N particles) recall at 1 m and at 1 m + 30 deg, ``<=`` as the official.

    N runs over ``ORACLE_COUNTS`` up to the particle count, plus the particle count itself."""
    res = np.asarray(resolution, np.float64)
    xy, th = pose_errors(particles_px, np.asarray(true_px)[..., None, :], res[..., None] if res.ndim else res)
    d, a = JOINT_THRESHOLD
    out = {}
    total = particles_px.shape[-2]
    for n in sorted({n for n in ORACLE_COUNTS if n < total} | {total}):
        out[f"best_of_{n}_le_1m"] = 100.0 * float(np.mean(np.min(xy[..., :n], -1) <= d))
        out[f"best_of_{n}_le_1m_30deg"] = 100.0 * float(np.mean(np.any((xy[..., :n] <= d) & (th[..., :n] <= a), -1)))
    return out


def score_auc(xy_err: np.ndarray, th_err: np.ndarray, score: np.ndarray, valid: np.ndarray) -> float | None:
    """How well a candidate score ranks within each query: over queries whose valid candidates
    (``[N, K]`` errors, scores, validity) include both right ones (within 1 m + 30 deg) and wrong
    ones, the mean probability that a right one outscores a wrong one (ties count half). 0.5: the
    score does not know which is right; 1: it always ranks a right candidate first. None when
    no query has both."""
    d, a = JOINT_THRESHOLD
    right = (xy_err <= d) & (th_err <= a) & valid
    wrong = ~right & valid
    per_query = []
    for s, r, w in zip(score, right, wrong):
        if r.any() and w.any():
            diff = s[r][:, None] - s[w][None, :]
            per_query.append(np.mean(diff > 0) + 0.5 * np.mean(diff == 0))
    return float(np.mean(per_query)) if per_query else None


def summary(xy_err: np.ndarray, th_err: np.ndarray) -> dict[str, float]:
    """Recalls plus mean/median errors, as the official evaluation prints."""
    out = recalls(xy_err, th_err)
    if np.size(xy_err):
        out.update(
            mean_xy_m=float(np.mean(xy_err)),
            median_xy_m=float(np.median(xy_err)),
            mean_theta_deg=float(np.mean(th_err)),
            median_theta_deg=float(np.median(th_err)),
            count=int(np.size(xy_err)),
        )
    return out


Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson_interval(percent: float, n: int, z: float = Z95) -> tuple[float, float]:
    """95 % Wilson score interval (percent) of a recall of ``percent`` over ``n`` queries: the
    spread a recall measured on ``n`` photos has (it stays inside [0, 100] for small ``n``)."""
    if n <= 0:
        return (0.0, 100.0)
    p = percent / 100.0
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # At p = 0 (or 1) the bound is exactly 0 (100) %; the formula leaves float rounding there.
    low = 0.0 if p <= 0.0 else max(0.0, centre - half)
    high = 1.0 if p >= 1.0 else min(1.0, centre + half)
    return 100.0 * low, 100.0 * high


def table(rows: Mapping[str, Mapping[str, float]], op: str = "le", intervals: bool = True) -> str:
    """A Markdown table of recalls, one row per method/stage, for ``op`` in ``lt``/``le``; with
    ``intervals`` each recall carries its 95 % Wilson interval over the row's ``count`` queries."""
    d, a = JOINT_THRESHOLD
    keys = [f"recall_{op}_{_name(t)}" for t in DISTANCE_THRESHOLDS_M] + [f"recall_{op}_{_name(d)}_{a:g}deg"]
    sym = "<" if op == "lt" else "<="
    head = [f"{sym} {_name(t)}" for t in DISTANCE_THRESHOLDS_M] + [f"{sym} {_name(d)}, {a:g}°"]
    lines = ["| | " + " | ".join(head) + " | n |", "|---|" + "---:|" * (len(head) + 1)]

    def cell(r: Mapping[str, float], k: str) -> str:
        if k not in r:
            return "-"
        if not (intervals and r.get("count")):
            return f"{r[k]:.1f}"
        lo, hi = wilson_interval(r[k], int(r["count"]))
        return f"{r[k]:.1f} ({lo:.1f}-{hi:.1f})"

    for name, r in rows.items():
        vals = " | ".join(cell(r, k) for k in keys)
        lines.append(f"| {name} | {vals} | {r.get('count', '-')} |")
    return "\n".join(lines)


def random_pose_hits(free_mask: np.ndarray, true_px: np.ndarray, resolution: float, samples: int = CHANCE_SAMPLES,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Chance level: per query, the fraction of uniformly random free-space poses within 1 m
    (and within 1 m + 30 deg). ``free_mask`` is ``[H, W]`` bool, ``true_px`` ``[N, 3]``."""
    rows, cols = np.nonzero(free_mask)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, rows.size, size=samples)
    rand = np.stack([cols[pick] + 0.5, rows[pick] + 0.5, rng.uniform(0, 2 * math.pi, samples)], -1)
    xy, th = pose_errors(rand[None], np.asarray(true_px)[:, None], resolution)
    d, a = JOINT_THRESHOLD
    return np.mean(xy <= d, -1), np.mean((xy <= d) & (th <= a), -1)


def chance_level(dataset: Any, frame_ids: np.ndarray, seed: int = 0) -> dict[str, Any]:
    """Recall (percent, ``<=``) of uniformly random poses in the free space a camera may stand in,
    and ``free_space``: where that space came from (:func:`cf2loc_jax.floorplan.plan.camera_free_space`:
    the rooms of each scene's floorplan JSON, else a flood fill of the raster from the true poses),
    with the scene count per source. ``dataset`` is a :class:`~cf2loc_jax.data.layouts.FrameDataset`."""
    hit, hit30 = [], []
    by_scene: dict[int, list[int]] = {}
    for i in frame_ids:
        by_scene.setdefault(dataset.locate(int(i))[0], []).append(int(i))
    sources: dict[str, int] = {}
    for s, ids in by_scene.items():
        scene = dataset.scenes[s]
        poses = np.stack([dataset.pose(i) for i in ids])
        free, source = floorplan.camera_free_space(dataset.maps(s, "gray"), scene.resolution, poses,
                                                   floorplan.scene_plan_path(scene.dir))
        sources[source] = sources.get(source, 0) + 1
        h, h30 = random_pose_hits(free, poses, scene.resolution, seed=seed + s)
        hit.append(h), hit30.append(h30)
    return {"recall_le_1m": 100.0 * float(np.mean(np.concatenate(hit))),
            "recall_le_1m_30deg": 100.0 * float(np.mean(np.concatenate(hit30))),
            "free_space": "; ".join(f"{k} ({n} scene{'s' * (n != 1)})" for k, n in sorted(sources.items()))}
