"""Scoring sequential localization: recall against frame index, success, convergence, kidnapped
recovery, latency and a calibrated confidence, for every method on the same trajectories.

``python -m cf2loc_jax.evaluate --sequences ROOT --checkpoint RUN --split test --out DIR`` writes
``DIR/results.md``, ``summary.json``, ``tracks.jsonl`` (one line per sequence and frame) and
``recall_vs_frame.png``. Houses with a symmetric twin (no method can tell the twins apart) are
reported apart from the others. A walk is a success when its estimate converges (is within 1 m +
30 deg from some frame on to the end) at least :data:`SUCCESS_MIN_FRAMES` frames before its end. The
confidence threshold is fitted on the validation split's
sequences (``--calibrate-on val``): the smallest confidence at which at least
:data:`CONFIDENT_PRECISION` of the validation frames are within 1 m + 30 deg. A root without val
walks (a user's own test set) is scored without a threshold, with a one-line warning.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

import ml_collections
import numpy as np

from cf2loc_jax.core import configlib, files, validate
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli
from cf2loc_jax.data.layouts import read_splits
from cf2loc_jax.data.sequences import is_sequence_folder, open_sequences
from cf2loc_jax.evaluation import metrics, plots
from cf2loc_jax.localization.inference import load_run
from cf2loc_jax.tracking import histogram, particle
from cf2loc_jax.tracking.run import CF2LOC, HIST_LEARNED, HIST_ORACLE, METHODS, Tracks, run_sequences

THRESHOLDS = {"0.5m": (0.5, 180.0), "1m": (1.0, 180.0), "1m_30deg": (1.0, 30.0)}
REPORT_FRAMES = (1, 2, 4, 8, 16)  # 1-based frame indices of the table (plus the last frame)
CONFIDENT_PRECISION = 0.9
SUCCESS_MIN_FRAMES = 4  # success: within 1 m + 30 deg over at least the last this many frames
LABELS = {CF2LOC: "CF²Loc tracking", HIST_LEARNED: "histogram filter, depth head",
          HIST_ORACLE: "histogram filter, true depth40 (oracle)"}
GROUPS = ("others", "twins", "all", "kidnapped")  # all = others + twins; kidnapped walks apart
NO_TRUTH = "without_truth"  # walks without ground truth: tracked, listed, not scored
DEFAULT_CALIBRATION = "val"  # the split --calibrate-on names unless told otherwise
OUTPUTS = ("tracks.jsonl", "recall_vs_frame.png", "summary.json", "results.md")  # renamed into place in this order


def hits(t: Tracks, which: str = "pose") -> dict[str, np.ndarray]:
    """Per threshold, whether each frame's estimate is within it ``[S, F]`` (``<=``)."""
    xy, th = metrics.pose_errors(getattr(t, which), t.true, t.resolution[:, None])
    return {k: (xy <= d) & (th <= a) for k, (d, a) in THRESHOLDS.items()}


def converged_at(hit: np.ndarray, start: int = 0) -> np.ndarray:
    """Per sequence, the first frame ``>= start`` from which every frame to the end is a hit ``[S]``
    (-1: never)."""
    s, f = hit.shape
    tail = np.flip(np.logical_and.accumulate(np.flip(hit, 1), 1), 1)  # tail[i, k]: hits from k to the end
    tail[:, :start] = False
    return np.where(tail.any(1), np.argmax(tail, 1), -1)


def _pct(x: np.ndarray) -> float:
    return 100.0 * float(np.mean(x)) if np.size(x) else float("nan")


def _with_interval(x: np.ndarray) -> dict[str, Any]:
    p = _pct(x)
    lo, hi = metrics.wilson_interval(p, int(np.size(x)))
    return {"percent": p, "lo": lo, "hi": hi, "n": int(np.size(x))}


def group_summary(t: Tracks, mask: np.ndarray, threshold: float | None) -> dict[str, Any]:
    """What one method reaches on the sequences of ``mask`` (walks of different lengths: frame
    ``k``'s recall is over the walks that have a frame ``k``)."""
    if not mask.any():
        return {"sequences": 0}
    lengths = np.asarray(t.lengths)[mask]
    n_frames = int(lengths.max())
    valid = t.valid[mask][:, :n_frames]
    h = {k: v[mask][:, :n_frames] for k, v in hits(t).items()}
    curve = {k: [_with_interval(v[valid[:, f], f]) for f in range(n_frames)] for k, v in h.items()}
    # Padding after a walk's end counts as a hit, so "to the end" is each walk's own end; a walk that
    # only "converges" on its padding (conv == its length) did not.
    conv = converged_at(h["1m_30deg"] | ~valid)
    ok = (conv >= 0) & (conv <= lengths - np.minimum(SUCCESS_MIN_FRAMES, lengths))
    xy, th = metrics.pose_errors(t.pose[mask][:, :n_frames], t.true[mask][:, :n_frames],
                                 t.resolution[mask, None])
    after = (np.arange(n_frames)[None, :] >= np.where(ok, conv, n_frames)[:, None]) & valid
    ms = t.frame_ms[mask][:, :n_frames]
    warm = ms[:, 1:][valid[:, 1:]]
    out = {
        "sequences": int(mask.sum()), "frames": n_frames, "curve": curve,
        "success": _with_interval(ok),
        "frames_to_converge_median": float(np.median(conv[ok] + 1)) if ok.any() else None,
        "error_after_convergence": ({"median_xy_m": float(np.median(xy[after])), "median_theta_deg": float(np.median(th[after]))}
                                    if after.any() else None),
        "latency_ms": {"first_frame_median": float(np.median(ms[:, 0])),
                       "per_frame_median": float(np.median(warm)) if warm.size else None},
    }
    if int(lengths.min()) != n_frames:
        out["frames_min"] = int(lengths.min())
    if threshold is not None:
        confident = (t.confidence[mask][:, :n_frames] >= threshold)[valid]
        good = h["1m_30deg"][valid]
        out["confident"] = {"threshold": threshold, "share_of_frames": _pct(confident),
                            "precision": _pct(good[confident]) if confident.any() else None}
    kid = t.kidnap[mask]
    if (kid >= 0).any():
        rec = np.array([converged_at((h["1m_30deg"] | ~valid)[i:i + 1], int(kid[i]))[0]
                        for i in np.flatnonzero(kid >= 0)])
        back = (rec >= 0) & (rec < lengths[kid >= 0])
        out["kidnapped"] = {"sequences": int((kid >= 0).sum()), "recovered": _with_interval(back),
                            "frames_to_recover_median": float(np.median(rec[back] - kid[kid >= 0][back])) if back.any() else None}
    return out


def _scored(t: Tracks) -> np.ndarray:
    """``[S, F]``: the frames that are scored (a walk's own frames, walks with ground truth)."""
    return t.valid & t.has_truth[:, None]


def fit_threshold(t: Tracks) -> float | None:
    """The smallest confidence at which the frames at or above it are within 1 m + 30 deg for at
    least :data:`CONFIDENT_PRECISION` of them (``None`` when no threshold gets there)."""
    scored = _scored(t)
    conf = t.confidence[scored]
    good = hits(t)["1m_30deg"][scored]
    order = np.argsort(-conf, kind="stable")
    prec = np.cumsum(good[order]) / np.arange(1, len(order) + 1)
    ok = np.flatnonzero(prec >= CONFIDENT_PRECISION)
    return float(conf[order][ok[-1]]) if ok.size else None


def calibration_table(t: Tracks, bins: int = 5) -> list[dict[str, Any]]:
    """Share of frames within 1 m + 30 deg per confidence bin."""
    scored = _scored(t)
    conf = t.confidence[scored]
    good = hits(t)["1m_30deg"][scored]
    edges = np.linspace(0.0, 1.0, bins + 1)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (conf >= lo) & ((conf < hi) | (hi == 1.0))
        rows.append({"confidence": [float(lo), float(hi)], "frames": int(sel.sum()), "within_1m_30deg": _pct(good[sel])})
    return rows


def summarize(tracks: dict[str, Tracks], thresholds: dict[str, float | None]) -> dict[str, Any]:
    """Per method: :func:`group_summary` of every group, the confidence calibration table."""
    out: dict[str, Any] = {}
    for m, t in tracks.items():
        truth = t.has_truth  # walks without ground truth are tracked, reported apart, never scored
        walk = (t.kidnap < 0) & truth
        masks = {"all": walk, "others": walk & ~t.symmetric, "twins": walk & t.symmetric,
                 "kidnapped": (t.kidnap >= 0) & truth}
        out[m] = {g: group_summary(t, masks[g], thresholds.get(m)) for g in GROUPS}
        out[m][NO_TRUTH] = {"sequences": int((~truth).sum()), "names": [n for n, k in zip(t.names, truth) if not k]}
        out[m]["calibration"] = calibration_table(t)
        if m == CF2LOC:  # single-frame reference: the first frame is a cold stage-1 query + refiner
            coarse, scored = hits(t, "coarse")["1m_30deg"], _scored(t)
            out[m]["coarse_curve_1m_30deg"] = [_pct(coarse[scored[:, f], f]) for f in range(coarse.shape[1])]
    return out


def _frame_columns(n_frames: int) -> list[int]:
    cols = [f for f in REPORT_FRAMES if f <= n_frames]
    return cols + ([n_frames] if n_frames not in cols else [])


def results_markdown(summary: dict[str, Any], title: str, calibrated_on: str | None = None) -> str:
    """The report of :func:`summarize`'s output (methods as keys); ``calibrated_on``: the split
    the confidence thresholds were fitted on (None: not calibrated, said in the report)."""
    lines = [f"# {title}", ""]
    if calibrated_on is None:
        lines += ["No confidence calibration: no threshold was fitted (`--calibrate-on SPLIT` names walks to fit it on).",
                  ""]
    for group in GROUPS:
        first = next(iter(summary.values()))[group]
        if not first.get("sequences"):
            continue
        cols = _frame_columns(first["frames"])
        lines += [f"## {group} ({first['sequences']} sequences)", "",
                  "Recall within 1 m + 30° at frame (95 % interval):", "",
                  "| method | " + " | ".join(f"frame {c}" for c in cols) + " | success | frames to converge | ms/frame |",
                  "|---|" + "---:|" * (len(cols) + 3)]
        for m, s in summary.items():
            g = s[group]
            cells = [f"{g['curve']['1m_30deg'][c - 1]['percent']:.1f} ({g['curve']['1m_30deg'][c - 1]['lo']:.0f}-"
                     f"{g['curve']['1m_30deg'][c - 1]['hi']:.0f})" for c in cols]
            conv = g["frames_to_converge_median"]
            lat = g["latency_ms"]["per_frame_median"]
            lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(cells) + f" | {g['success']['percent']:.1f} | "
                         f"{'-' if conv is None else f'{conv:g}'} | {'-' if lat is None else f'{lat:.1f}'} |")
        lines += ["", "Recall at the last frame (0.5 m / 1 m / 1 m + 30°), error after convergence, confidence:", ""]
        for m, s in summary.items():
            g = s[group]
            last = {k: g["curve"][k][-1]["percent"] for k in THRESHOLDS}
            err = g["error_after_convergence"]
            err_s = "-" if err is None else f"{err['median_xy_m']:.2f} m / {err['median_theta_deg']:.1f}°"
            conf = g.get("confident")
            conf_s = ("" if conf is None or conf["precision"] is None else
                      f"; confident (>= {conf['threshold']:.2f}) on {conf['share_of_frames']:.0f} % of frames, "
                      f"{conf['precision']:.0f} % of them right")
            kid = g.get("kidnapped")
            kid_s = ("" if kid is None else f"; kidnapped: {kid['recovered']['percent']:.0f} % of {kid['sequences']} "
                     f"recover, median {kid['frames_to_recover_median']} frames")
            lines.append(f"- {LABELS.get(m, m)}: {last['0.5m']:.1f} / {last['1m']:.1f} / {last['1m_30deg']:.1f} %; "
                         f"after convergence {err_s}{conf_s}{kid_s}")
        lines.append("")
    apart = next(iter(summary.values())).get(NO_TRUTH, {})
    if apart.get("sequences"):
        names = ", ".join(apart["names"][:10]) + (", ..." if len(apart["names"]) > 10 else "")
        lines += [f"{apart['sequences']} walk(s) without ground truth were tracked (tracks.jsonl) and not scored: "
                  f"{names}", ""]
    return "\n".join(lines)


def _num(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None  # JSON has no NaN


def write_outputs(out_dir: str, tracks: dict[str, Tracks], summary: dict[str, Any], title: str) -> None:
    """The four outputs, replacing the folder's previous evaluation as one generation
    (:func:`~cf2loc_jax.core.files.one_generation`: never files of two runs)."""
    with files.one_generation(out_dir, OUTPUTS) as stage:
        _write_outputs_in(stage, tracks, summary, title)


def _write_outputs_in(stage: str, tracks: dict[str, Tracks], summary: dict[str, Any], title: str) -> None:
    """:func:`write_outputs`' files, written in the staging folder ``stage``."""
    path = {name: os.path.join(stage, name) for name in OUTPUTS}
    first = next(iter(tracks.values()))
    series = []
    per_method = summary["methods"]
    for m, t in tracks.items():
        group = next((per_method[m][g] for g in ("others", "all", "kidnapped") if per_method[m][g].get("sequences")),
                     None)
        if group is None:  # no walk with ground truth: nothing to draw
            continue
        g = group["curve"]["1m_30deg"]
        x = np.arange(1, len(g) + 1)
        series.append(plots.Series(LABELS.get(m, m), x, [c["percent"] for c in g], [c["lo"] for c in g],
                                   [c["hi"] for c in g], "o-"))
    scored = first.has_truth & (first.kidnap < 0)
    group = ("sequences without a symmetric twin" if (~first.symmetric[scored]).any() and first.symmetric[scored].any()
             else "all sequences")
    if series:
        plots.line_chart(path["recall_vs_frame.png"], series, title=f"{title}: {group}",
                         x_label="frame", y_label="within 1 m + 30° (%)", y_limits=(0, 100), legend_loc="upper left")
    with open(path["tracks.jsonl"], "w") as f:
        for m, t in tracks.items():
            for i, name in enumerate(t.names):
                res = float(t.resolution[i])
                for k in range(int(t.lengths[i])):
                    f.write(json.dumps({
                        "method": m, "sequence": name, "frame": k, "pose_px": [_num(v) for v in t.pose[i, k]],
                        "coarse_px": [_num(v) for v in t.coarse[i, k]],
                        "true_px": [float(v) for v in t.true[i, k]] if np.isfinite(t.true[i, k]).all() else None,
                        "resolution": res, "confidence": _num(t.confidence[i, k]), "num_modes": int(t.num_modes[i, k]),
                        "frame_ms": float(t.frame_ms[i, k])}) + "\n")
    with open(path["summary.json"], "w") as f:
        json.dump(summary, f, indent=1, sort_keys=True)
    with open(path["results.md"], "w") as f:
        f.write(results_markdown(per_method, title, summary["settings"]["calibrated_on"]))


def tracker_configs(overrides: tuple[str, ...] = ()) -> tuple[particle.TrackerConfig, histogram.HistogramConfig]:
    """The two filters' settings with ``--config.tracking.x=y`` / ``--config.histogram.x=y`` overrides
    (the fields of :class:`~cf2loc_jax.tracking.particle.TrackerConfig` and
    :class:`~cf2loc_jax.tracking.histogram.HistogramConfig`)."""
    defaults = ml_collections.ConfigDict({
        "tracking": dataclasses.asdict(particle.TrackerConfig()),
        "histogram": {k: v for k, v in dataclasses.asdict(histogram.HistogramConfig()).items() if k != "raymatch"},
    })
    c = configlib.apply_overrides(defaults, overrides)
    t = {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in c.tracking.items()}
    try:
        return particle.TrackerConfig(**t), histogram.HistogramConfig(**dict(c.histogram))
    except ValueError as e:
        raise InputError(str(e)) from None


def check_arguments(methods: tuple[str, ...], batch_size: int, split: str, calibrate_on: str | None,
                    raymatch_cache: str | None) -> None:
    """The flags of ``evaluate --sequences``, before any work (one line each)."""
    if not methods:
        raise InputError(f"--methods names no method; give a comma list of {', '.join(METHODS)}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise InputError(f"--methods: unknown method(s) {', '.join(unknown)}; expected some of {', '.join(METHODS)}")
    validate.at_least(batch_size, 1, "--batch-size")
    if calibrate_on and calibrate_on == split:
        raise InputError(f"--calibrate-on {calibrate_on} is the split being scored: the confidence threshold would be "
                         "fitted on the walks it then scores; calibrate on another split (val) or none ('')")
    if raymatch_cache:
        validate.output_dir(raymatch_cache, "--raymatch-cache")


def calibration_split(root: str, split: str, calibrate_on: str | None) -> str | None:
    """The split whose walks fit the confidence threshold: ``calibrate_on`` when given ('': none;
    a split that does not exist is an error where it is opened); by default (None) ``val``, skipped
    with a one-line warning where ``root`` has no val walks (a user's own test set) or ``val`` is
    the split being scored."""
    if calibrate_on is not None:
        return calibrate_on or None
    splits = {} if is_sequence_folder(root) else read_splits(Path(root) / "split.yaml")
    if split != DEFAULT_CALIBRATION and splits.get(DEFAULT_CALIBRATION):
        return DEFAULT_CALIBRATION
    why = "is the split being scored" if split == DEFAULT_CALIBRATION else "has no walks here"
    print(f"warning: {root}: scored without a confidence threshold, {DEFAULT_CALIBRATION} {why} "
          "(--calibrate-on SPLIT names the walks to fit it on, --calibrate-on '' silences this)", file=sys.stderr)
    return None


def evaluate_sequences(checkpoint: str, root: str, split: str, out_dir: str, methods: tuple[str, ...] = METHODS,
                       calibrate_on: str | None = None, overrides: tuple[str, ...] = (), batch_size: int = 16,
                       seed: int = 0, raymatch_cache: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Track ``root``'s ``split`` sequences with each method and write the report to ``out_dir``;
    ``overrides`` are ``--config.tracking.x=y`` / ``--config.histogram.x=y``; ``calibrate_on``: see
    :func:`calibration_split`."""
    check_arguments(methods, batch_size, split, calibrate_on, raymatch_cache)
    cfg, hcfg = tracker_configs(overrides)
    scored = open_sequences(root, split)  # every split is read before any work
    calibrate_on = calibration_split(root, split, calibrate_on)
    calibration = open_sequences(root, calibrate_on) if calibrate_on else None
    run = load_run(checkpoint)
    thresholds: dict[str, float | None] = {}
    if calibration is not None:
        cal = run_sequences(calibration, run, methods, cfg, hcfg, batch_size, seed + 1, raymatch_cache, progress)
        thresholds = {m: fit_threshold(t) for m, t in cal.items()}
    tracks = run_sequences(scored, run, methods, cfg, hcfg, batch_size, seed, raymatch_cache, progress)
    summary = {"methods": summarize(tracks, thresholds),
               "settings": {"tracking": dataclasses.asdict(cfg), "histogram": dataclasses.asdict(hcfg),
                            "checkpoint": checkpoint, "root": root, "split": split, "calibrated_on": calibrate_on,
                            "thresholds": thresholds}}
    write_outputs(out_dir, tracks, summary, f"Tracking on {split} ({os.path.basename(os.path.normpath(root))})")
    return summary


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="python -m cf2loc_jax.evaluate --sequences",
                       description="Evaluate sequential localization (CF2Loc tracking and the histogram filters).")
    p.add_argument("--sequences", required=True, help="a sequence dataset root (docs/sequences.md)")
    p.add_argument("--checkpoint", required=True, help="a refiner run (or a stage-1 run: no refinement)")
    p.add_argument("--split", default="test")
    p.add_argument("--out", required=True, help="output folder (results.md, summary.json, tracks.jsonl, figure)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma list of {', '.join(METHODS)}")
    p.add_argument("--calibrate-on", default=None,
                   help=f"split whose sequences fit the confidence threshold ('' = none; default {DEFAULT_CALIBRATION}, "
                        "skipped with a warning where the root has no such walks)")
    p.add_argument("--batch-size", type=int, default=16, help="sequences tracked at once")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--raymatch-cache", default=None, help="folder of ray-matching lookup tables (shared with evaluate)")
    p.add_argument("--no-progress", action="store_true")
    return p


@cli
def main(argv: list[str] | None = None) -> None:
    args, overrides = build_parser().parse_with_overrides(argv)
    methods = tuple(dict.fromkeys(m.strip() for m in args.methods.split(",") if m.strip()))
    check_arguments(methods, args.batch_size, args.split, args.calibrate_on, args.raymatch_cache)
    validate.output_dir(args.out, "--out")
    summary = evaluate_sequences(args.checkpoint, args.sequences, args.split, args.out, methods,
                                 args.calibrate_on, tuple(overrides), args.batch_size, args.seed,
                                 args.raymatch_cache, not args.no_progress)
    print(results_markdown(summary["methods"], f"Tracking on {args.split}", summary["settings"]["calibrated_on"]))
