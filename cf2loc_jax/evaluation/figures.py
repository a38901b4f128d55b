"""The evaluation's figures, written beside ``results.md`` and linked from it (issue 12, §3).

* ``error_cdf.png``: the cumulative distribution of the position and heading errors, one curve
  per stage of this evaluation (CF2Loc coarse, and refined for a refiner run; or the ray
  matching of ``--method raymatch[_oracle]``), plus the curves of every ``--compare DIR``: other
  ``evaluate`` output folders, read from their ``predictions.jsonl``. So CF2Loc and the
  ray-matching baseline go on one figure in either order: evaluate one, then the other with
  ``--compare`` naming the first. The runs must cover the same queries (same split and
  ``--max-queries``). ``results.md`` gets the recalls read off the curves, one row per curve.
* ``steps_sweep.png`` (``--steps-sweep 1,2,5,10,20``, the paper's Fig. 4): stage 1 (and the
  refiner of a refiner run) re-run at each number of DDIM steps on the same queries with the same
  initial noise (each query's key), recall at 0.5 m, 1 m and 1 m + 30° and the median
  per-query latency; a table in ``results.md`` and ``summary.json["steps_sweep"]``. The DDIM step
  count is static in the jitted sampler (:class:`cf2loc_jax.localization.inference.SamplerConfig` is the jit's
  cache key), so every step count compiles once; one untimed warm-up batch per step count keeps
  the compilation out of the latency.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from typing import Any, Sequence

import numpy as np

from cf2loc_jax.core import files, validate
from cf2loc_jax.evaluation import metrics, plots
from cf2loc_jax.core.errors import InputError

PREDICTIONS = "predictions.jsonl"
RESULTS = "results.md"
CDF_FILE = "error_cdf.png"
SWEEP_FILE = "steps_sweep.png"
OUTPUTS = (PREDICTIONS, "summary.json", CDF_FILE, SWEEP_FILE, RESULTS)  # an evaluation folder, renamed in this order
DEFAULT_SWEEP = "1,2,5,10,20"  # the paper's Fig. 4

# What a sweep row records (the ``<=`` convention), in the order of the table's columns.
SWEEP_RECALLS = (("recall_le_0.5m", "0.5 m"), ("recall_le_1m", "1 m"), ("recall_le_1m_30deg", "1 m + 30°"))

LABELS = {
    "coarse": "CF2Loc coarse (stage 1)",
    "refined": "CF2Loc refined (stage 2)",
    "raymatch": "ray matching (depth head)",
    "raymatch_oracle": "ray matching oracle (true depth40)",
}


@dataclasses.dataclass(frozen=True)
class Curve:
    """One method/stage of one evaluation folder: its errors per query."""

    label: str
    xy_m: np.ndarray
    theta_deg: np.ndarray


@dataclasses.dataclass(frozen=True)
class Evaluated:
    """The curves of one ``predictions.jsonl`` and the queries it covers."""

    folder: str
    queries: frozenset
    curves: tuple[Curve, ...]


# --------------------------------------------------------------------------- command line


parse_steps = validate.int_list("DDIM step counts", 1, DEFAULT_SWEEP)  # --steps-sweep 1,2,5,10,20


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The figure flags of ``evaluate``."""
    g = parser.add_argument_group("figures (error_cdf.png is always written beside results.md)")
    g.add_argument("--compare", nargs="+", default=[], metavar="DIR",
                   help="other evaluate output folders (e.g. of --method raymatch_oracle on the same split) whose "
                        "predictions.jsonl curves go on error_cdf.png and in its table")
    g.add_argument("--steps-sweep", type=parse_steps, metavar="N,N,...",
                   help=f"re-run stage 1 (and the refiner) at each number of DDIM steps, e.g. {DEFAULT_SWEEP} "
                        "(the paper's Fig. 4): recall and latency table in results.md, steps_sweep.png")


def check_compare(folders: Sequence[str], out_dir: str | None) -> None:
    """Refuse, before any work, ``--compare`` folders that hold no evaluation."""
    for d in folders:
        if not os.path.isdir(d):
            raise InputError("--compare: not a folder (name evaluate --out folders)", d)
        if not os.path.isfile(os.path.join(d, PREDICTIONS)):
            raise InputError(f"--compare: no {PREDICTIONS} here (name folders written by evaluate --out)", d)
        if out_dir and os.path.realpath(d) == os.path.realpath(out_dir):
            raise InputError("--compare: this is the evaluation's own output folder (--out)", d)


# --------------------------------------------------------------------------- predictions


def _field(rec: dict, key: str, path: str, line: int) -> Any:
    if key not in rec:
        raise InputError(f"line {line}: no {key!r} (not written by evaluate?)", path)
    return rec[key]


def read_predictions(folder: str) -> Evaluated:
    """The curves of ``folder/predictions.jsonl``: CF2Loc coarse (+ refined when the records have
    the refined candidates), or the ray matching the records name in ``method``."""
    path = os.path.join(folder, PREDICTIONS)
    records = []
    with open(path) as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise InputError(f"line {i}: not JSON ({e.msg})", path) from None
            if not isinstance(rec, dict):
                raise InputError(f"line {i}: not a JSON object", path)
            records.append((i, rec))
    if not records:
        raise InputError("holds no predictions", path)
    methods = {rec.get("method", "cf2loc") for _, rec in records}
    stages = {"refined_px" in rec for _, rec in records}
    if len(methods) > 1 or len(stages) > 1:
        raise InputError(f"mixes methods or stages ({sorted(methods)}); one evaluation per file", path)
    method, two_stage = methods.pop(), stages.pop()

    def errors(prefix: str) -> tuple[np.ndarray, np.ndarray]:
        xy = [float(_field(r, f"{prefix}xy_error_m", path, i)) for i, r in records]
        th = [float(_field(r, f"{prefix}theta_error_deg", path, i)) for i, r in records]
        return np.asarray(xy), np.asarray(th)

    if method == "cf2loc":
        curves = [Curve(LABELS["coarse"], *errors("coarse_"))]
        if two_stage:
            curves.append(Curve(LABELS["refined"], *errors("")))
    elif method in LABELS:
        curves = [Curve(LABELS[method], *errors(""))]
    else:
        raise InputError(f"unknown method {method!r} in its records", path)
    queries = frozenset((_field(r, "scene", path, i), _field(r, "frame", path, i)) for i, r in records)
    if len(queries) != len(records):
        raise InputError(f"{len(records)} records for {len(queries)} distinct queries (scene, frame)", path)
    return Evaluated(folder, queries, tuple(curves))


def same_queries(own: Evaluated, other: Evaluated) -> None:
    """Curves are compared on the same queries only: refuse a folder that covers others."""
    if other.queries != own.queries:
        missing = len(own.queries - other.queries)
        raise InputError(f"--compare: covers {len(other.queries)} queries, {missing} of this evaluation's "
                         f"{len(own.queries)} missing (evaluate both on the same split, data and --max-queries)",
                         os.path.join(other.folder, PREDICTIONS))


def labelled(evaluations: Sequence[Evaluated]) -> list[Curve]:
    """All curves; a label that occurs more than once gets its folder's name appended."""
    curves = [(e.folder, c) for e in evaluations for c in e.curves]
    count: dict[str, int] = {}
    for _, c in curves:
        count[c.label] = count.get(c.label, 0) + 1
    return [dataclasses.replace(c, label=f"{c.label} [{folder_label(folder)}]") if count[c.label] > 1 else c
            for folder, c in curves]


def folder_label(folder: str) -> str:
    """An evaluation folder's name in a table; the one being written is read from its staging
    folder (:func:`cf2loc_jax.core.files.one_generation`), named for the folder it will become."""
    path = os.path.normpath(folder)
    if os.path.basename(path) == files.STAGING:
        path = os.path.dirname(path)
    return os.path.basename(path)


# --------------------------------------------------------------------------- the error CDF


def cdf_section(curves: Sequence[Curve], n: int) -> str:
    a = metrics.JOINT_THRESHOLD[1]
    rows = {c.label: metrics.summary(c.xy_m, c.theta_deg) for c in curves}
    medians = "; ".join(f"{name}: {r['median_xy_m']:.2f} m / {r['median_theta_deg']:.1f}°" for name, r in rows.items())
    return "\n".join([
        "## Error distribution", "",
        f"![Cumulative position and heading errors]({CDF_FILE})", "",
        f"Cumulative position and heading errors on the same {n} queries (`{CDF_FILE}`; the grey verticals are "
        f"the recall thresholds {', '.join(f'{t:g} m' for t in metrics.DISTANCE_THRESHOLDS_M)} and {a:g}°). "
        f"Recall read off the curves (error <= threshold), %:", "",
        metrics.table(rows, "le"), "", f"Median errors: {medians}.", ""])


def write_error_cdf(out_dir: str, compare: Sequence[str] = ()) -> str:
    """Draw ``error_cdf.png`` from ``out_dir``'s and the ``compare`` folders' predictions; returns
    its ``results.md`` section."""
    own = read_predictions(out_dir)
    others = [read_predictions(d) for d in compare]
    for o in others:
        same_queries(own, o)
    curves = labelled([own, *others])
    plots.error_cdf_figure(os.path.join(out_dir, CDF_FILE), [(c.label, c.xy_m, c.theta_deg) for c in curves],
                           metrics.DISTANCE_THRESHOLDS_M, (metrics.JOINT_THRESHOLD[1],))
    return cdf_section(curves, len(own.queries))


# --------------------------------------------------------------------------- recall vs DDIM steps


def sweep_row(steps: int, p) -> dict[str, Any]:
    """Recalls and median latencies of one step count's :class:`~cf2loc_jax.evaluation.predictions.Predictions`."""
    def recalls(pose: np.ndarray) -> dict[str, float]:
        r = metrics.recalls(*metrics.pose_errors(pose, p.true, p.resolution))
        return {k: r[k] for k, _ in SWEEP_RECALLS}

    row: dict[str, Any] = {"steps": int(steps), "count": int(len(p.frame_ids)), "coarse": recalls(p.pose),
                           "stage1_ms": float(np.median(p.stage1_ms))}
    total = p.stage1_ms
    if p.two_stage:
        row.update(refined=recalls(p.final), stage2_ms=float(np.median(p.stage2_ms)))
        total = p.stage1_ms + p.stage2_ms
    row["total_ms"] = float(np.median(total))
    return row


def steps_sweep(run_stage1, config, steps: Sequence[int], batch_size: int, max_queries: int,
                progress: bool = True, **run_kwargs) -> dict[str, Any]:
    """Re-run ``run_stage1(model, variables, config, ..., batch_size=, max_queries=, **run_kwargs)``
    (:func:`cf2loc_jax.evaluation.evaluate.run_stage1` with its dataset, mesh and stage 2 bound) at each DDIM
    step count: one untimed warm-up batch (the compilation), then the timed run over all queries."""
    from cf2loc_jax.core import configlib

    rows = []
    for s in steps:
        cfg = configlib.apply_overrides(config, [f"diffusion.sample_steps={s}"])
        run_stage1(config=cfg, batch_size=batch_size, max_queries=min(batch_size, max_queries or batch_size),
                   progress=False, **run_kwargs)
        rows.append(sweep_row(s, run_stage1(config=cfg, batch_size=batch_size, max_queries=max_queries,
                                            progress=progress, **run_kwargs)))
    return {"batch_size": int(batch_size), "rows": rows}


def sweep_series(sweep: dict) -> tuple[list[int], list[plots.Series], list[plots.Series]]:
    """The figure's lines: recall per threshold (final stage solid, coarse dashed when refined)
    and latency (both stages solid, stage 1 dashed when refined), x = the step count."""
    rows = sweep["rows"]
    steps = [r["steps"] for r in rows]
    two_stage = "refined" in rows[0]
    stages = ("refined", "coarse") if two_stage else ("coarse",)
    recall = [plots.Series(f"{st} ≤ {name}", steps, [r[st][k] for r in rows], style="o--" if j else "o-",
                           color=plots.PALETTE[i % len(plots.PALETTE)])
              for i, (k, name) in enumerate(SWEEP_RECALLS) for j, st in enumerate(stages)]
    latency = [plots.Series("latency, both stages (ms)" if two_stage else "latency (ms)", steps,
                            [r["total_ms"] for r in rows], style="s-", color=plots.LATENCY)]
    if two_stage:
        latency.append(plots.Series("latency, stage 1 (ms)", steps, [r["stage1_ms"] for r in rows], style="s--",
                                    color=plots.LATENCY))
    return steps, recall, latency


def sweep_section(sweep: dict) -> str:
    rows = sweep["rows"]
    two_stage = "refined" in rows[0]
    stages = ("coarse", "refined") if two_stage else ("coarse",)
    head = [f"{st} <= {name}" for st in stages for _, name in SWEEP_RECALLS]
    head += ["stage 1 ms", "stage 2 ms", "total ms"] if two_stage else ["ms per query"]
    lines = ["| DDIM steps | " + " | ".join(head) + " |", "|---:|" + "---:|" * len(head)]
    for r in rows:
        cells = [f"{r[st][k]:.1f}" for st in stages for k, _ in SWEEP_RECALLS]
        cells += [f"{r[k]:.1f}" for k in (("stage1_ms", "stage2_ms", "total_ms") if two_stage else ("total_ms",))]
        lines.append(f"| {r['steps']} | " + " | ".join(cells) + " |")
    what = "Stage 1 and the refiner" if two_stage else "Stage 1"
    return "\n".join([
        "## Recall vs DDIM steps and latency", "",
        f"{what} re-run at each number of DDIM steps on the same {rows[0]['count']} queries with the same "
        f"initial noise; recall in % (error <= threshold), latency the median per-query share of a batch of "
        f"{sweep['batch_size']} after an untimed warm-up batch (compilation not counted).", "",
        *lines, "", f"![Recall and latency vs DDIM steps]({SWEEP_FILE})", ""])


def write_steps_sweep(out_dir: str, sweep: dict) -> str:
    """Draw ``steps_sweep.png``; returns its ``results.md`` section."""
    plots.steps_sweep_figure(os.path.join(out_dir, SWEEP_FILE), *sweep_series(sweep))
    return sweep_section(sweep)


# --------------------------------------------------------------------------- results.md


def write_figures(out_dir: str, compare: Sequence[str] = (), sweep: dict | None = None) -> str:
    """Write the figures of an evaluation folder and append their sections to its ``results.md``
    (which ``evaluate`` has just written); returns the appended Markdown."""
    sections = [write_error_cdf(out_dir, compare)]
    if sweep:
        sections.append(write_steps_sweep(out_dir, sweep))
    text = "\n".join(sections)
    with open(os.path.join(out_dir, RESULTS), "a") as f:
        f.write("\n" + text)
    return text
