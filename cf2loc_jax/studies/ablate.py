"""Ablations with the structure of the paper's Table 3 and Table 4: ``bin/ablate``
(``python -m cf2loc_jax.ablate [--root DATA] [--out runs/ablate] [--max-queries 640] [--seeds 42]``).

Trains the variants the tables need with :func:`cf2loc_jax.training.train.train_and_evaluate`, evaluates
every row on the same test queries with :func:`cf2loc_jax.evaluation.evaluate.evaluate` (same initial noise,
``eval.seed``) and writes one Markdown file (``OUT/ablation.md``) and its JSON
(``OUT/ablation.json``): recall at 0.1 / 0.5 / 1 m and 1 m + 30 deg (``<=``, the official
convention) with 95 % Wilson intervals, the number of queries, the seeds, each run's training steps
and the date; the paper's S3D numbers beside each row for the shape of the result.

Table 3 (paper caption: MS = mode selection, RA = rotation augmentation, LPR = local patch
rotation), rows cumulative as in the paper:

1. stage 1 trained without the rot90 augmentation, the mean of the particles ("naively averaging
   diffusion samples"), coarse;  2. the same stage 1, KDE top-density pick (MS);  3. the full
   stage 1 (MS + RA);  4. + the refiner on axis-aligned crops;  5. + the refiner on oriented crops
   (the full method).

Beyond the paper (issue 12): the relative attention bias of the denoiser (RB; stage 1 trained
with ``model.relative_bias=false``), and the full stage 1 with the mean or the first particle
instead of the KDE pick. Table 4: the refiner with 3 / 5 / 7 m oriented crops. Every refiner is
trained on the full stage 1.

Runs live in ``OUT/seed<S>/<run>/``; a run that finished (``ablate_run.json`` with the same
steps) is reused, an unfinished one resumes, so the ablation may span sittings; an evaluation
whose ``ablate_eval.json`` matches (checkpoint steps, queries, seed, split) is reused too. With
several seeds every run is trained once per seed and each recall is the mean over the seeds,
its interval over all seeds' queries (query noise only; the per-seed values are in the JSON and
in the table's last column).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys
from typing import Any, Sequence

from tqdm import tqdm

from cf2loc_jax.core import configlib, validate
from cf2loc_jax.evaluation import metrics
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli

QUICKSTART_DATA = "runs/quickstart/data"
# What bin/quickstart passes to ``python -m cf2loc_jax.synthetic`` (tests/test_ablate.py keeps them equal).
QUICKSTART_SYNTHETIC_ARGS = ("--scenes", "320", "--views-per-scene", "8", "--image-size", "120", "224",
                             "--preset", "small:3,apartment:1", "--seed", "0", "--val-fraction", "0.05",
                             "--test-fraction", "0.25", "--trajectories", "1", "--frames", "16",
                             "--kidnap-share", "0.25", "--workers", "2")
MIN_QUERIES = 300  # below this a difference of a few points of recall is noise (issue 12)
DEFAULT_MAX_QUERIES = 640  # the quickstart's whole test split
DEFAULT_SEEDS = (42,)  # the configs' seed: seed 42's full stage 1 is the quickstart recipe
RUN_MARKER = "ablate_run.json"
EVAL_MARKER = "ablate_eval.json"
RECALL_KEYS = ("recall_le_0.1m", "recall_le_0.5m", "recall_le_1m", "recall_le_1m_30deg")
RECALL_HEADS = ("≤ 0.1 m", "≤ 0.5 m", "≤ 1 m", "≤ 1 m, 30°")

# --tiny: what the test trains (a few steps of a tiny model, in seconds), as config overrides.
TINY_STAGE1 = ("data.image_size=[32, 48]", "data.floorplan_size=[32, 32]", "data.batch_size=4",
               "model.feature_dim=32", "model.num_heads=2", "model.map_feature_dim=16",
               "model.map_resnet_widths=[8, 16]", "model.image_token_grid=[2, 6]", "model.cnn_channels=[8]",
               "model.denoiser_layers=1", "model.map_context_blocks=0", "model.image_layers=0",
               "model.depth_head=false", "model.dropout=0.0", "diffusion.sample_particles=16",
               "diffusion.sample_steps=2", "optim.warmup_steps=0", "train.log_every_steps=1",
               "train.val_batch_size=4", "train.val_max_queries=4", "eval.batch_size=8")
TINY_REFINER = ("data.batch_size=4", "model.feature_dim=32", "model.num_heads=2", "model.crop_out_size=16",
                "model.map_resnet_widths=[8, 16]", "model.map_context_blocks=0", "model.dropout=0.0",
                "optim.warmup_steps=0", "train.log_every_steps=1", "train.val_batch_size=4",
                "train.val_max_queries=4")
TINY_STEPS = (3, 2)  # stage 1, refiner
TINY_QUERIES = 6  # the tiny test dataset's whole test split


@dataclasses.dataclass(frozen=True)
class AblationConfig:
    """Every size knob of an ablation (the CLI flags of the same names)."""

    root: str = ""  # dataset root; "" = the quickstart's (generated as bin/quickstart does if absent)
    out: str = "runs/ablate"
    stage1_config: str = "configs/synthetic_cnn.py"
    refiner_config: str = "configs/synthetic_refiner.py"
    stage1_steps: int = 0  # train.max_steps of each stage-1 run; 0 = the config's
    refiner_steps: int = 0  # train.max_steps of each refiner run; 0 = the config's
    seeds: tuple[int, ...] = DEFAULT_SEEDS  # config.seed and data.seed of every run
    eval_seed: int = 0  # eval.seed: the initial particles of every query
    split: str = "test"
    max_queries: int = DEFAULT_MAX_QUERIES  # the first N photos of the split
    min_queries: int = MIN_QUERIES  # refuse a split with fewer
    crops_m: tuple[float, ...] = (3.0, 5.0, 7.0)  # Table 4
    stage1_overrides: tuple[str, ...] = ()  # config.x=y for every stage-1 run
    refiner_overrides: tuple[str, ...] = ()  # config.x=y for every refiner run
    progress: bool = True

    def check(self) -> "AblationConfig":
        validate.at_least(self.max_queries, 1, "--max-queries")
        validate.at_least(self.min_queries, 1, "--min-queries")
        validate.at_least(self.stage1_steps, 0, "--stage1-steps")
        validate.at_least(self.refiner_steps, 0, "--refiner-steps")
        if not self.seeds:
            raise InputError("--seeds needs at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise InputError(f"--seeds repeats a seed: {list(self.seeds)}")
        for c in self.crops_m:
            validate.positive(c, "--crops")
        if self.max_queries < self.min_queries:
            raise InputError(f"--max-queries {self.max_queries} is below --min-queries {self.min_queries}: "
                             "differences of a few points are noise on so few queries")
        return self


def tiny_config() -> AblationConfig:
    """The test's size: a few steps of a tiny model, the tiny split's queries."""
    return AblationConfig(stage1_steps=TINY_STEPS[0], refiner_steps=TINY_STEPS[1], max_queries=TINY_QUERIES,
                          min_queries=1, stage1_overrides=TINY_STAGE1, refiner_overrides=TINY_REFINER)


# --------------------------------------------------------------------------- runs and rows


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of a seed: ``OUT/seed<S>/<name>/``."""

    name: str
    stage: int
    overrides: tuple[str, ...]
    what: str


@dataclasses.dataclass(frozen=True)
class Row:
    """One table row: the ``part`` ("stage1" or "refined") of the evaluation of ``run`` with
    ``modes`` (kde method); ``marks`` are the MS, RA, RB, Refiner, LPR columns."""

    label: str
    run: str
    modes: str
    part: str
    marks: tuple[str, ...]
    paper: tuple[float, ...] | None = None  # S3D (full), paper Tables 3 / 4: 0.1 m, 0.5 m, 1 m, 1 m 30 deg


def crop_run(crop_m: float, oriented: bool = True) -> str:
    return f"refiner_crop{crop_m:g}m" + ("" if oriented else "_axis")


def plan(config: AblationConfig, full_crop_m: float) -> tuple[list[Run], list[Row], list[Row]]:
    """The runs of one seed and the rows of Table 3 and Table 4. ``full_crop_m``: the refiner
    config's crop (the full method's, 5 m in the paper)."""
    runs = [Run("stage1", 1, (), "stage 1 as configured (rot90 augmentation, relative attention bias)"),
            Run("stage1_no_rot90", 1, ("data.rot90_p=0.0",), "stage 1 without the rot90 augmentation (RA)"),
            Run("stage1_no_relbias", 1, ("model.relative_bias=false",),
                "stage 1 without the denoiser's relative attention bias (RB)")]
    crops = sorted({*config.crops_m, full_crop_m})
    for c in crops:
        runs.append(Run(crop_run(c), 2, (f"model.crop_size_m={c}", "model.oriented_crop=true"),
                        f"refiner, {c:g} m oriented crops (LPR), on stage1"))
    runs.append(Run(crop_run(full_crop_m, False), 2, (f"model.crop_size_m={full_crop_m}", "model.oriented_crop=false"),
                    f"refiner, {full_crop_m:g} m axis-aligned crops (no LPR), on stage1"))
    full, axis = crop_run(full_crop_m), crop_run(full_crop_m, False)
    y, n = "✓", "-"
    table3 = [
        Row("no mode selection (mean of the particles)", "stage1_no_rot90", "mean", "stage1", (n, n, y, n, n),
            (4.2, 45.8, 63.7, 62.7)),
        Row("+ mode selection (KDE pick)", "stage1_no_rot90", "top_k", "stage1", (y, n, y, n, n), (5.4, 53.8, 71.5, 70.7)),
        Row("+ rotation augmentation", full, "top_k", "stage1", (y, y, y, n, n), (6.3, 58.5, 73.2, 72.2)),
        Row("+ refiner (axis-aligned crops)", axis, "top_k", "refined", (y, y, y, y, n), (6.9, 59.6, 73.1, 72.0)),
        Row("+ local patch rotation (full method)", full, "top_k", "refined", (y, y, y, y, y), (11.3, 64.4, 73.7, 72.6)),
        Row("beyond the paper: full stage 1, mean of the particles", "stage1", "mean", "stage1", (n, y, y, n, n)),
        Row("beyond the paper: full stage 1, first particle", "stage1", "first", "stage1", (n, y, y, n, n)),
        Row("beyond the paper: no relative attention bias", "stage1_no_relbias", "top_k", "stage1", (y, y, n, n, n)),
    ]
    paper4 = {3.0: (9.7, 62.2, 73.3, 72.3), 5.0: (11.3, 64.4, 73.7, 72.6), 7.0: (10.3, 63.1, 72.0, 71.0)}
    table4 = [Row(f"{c:g} m × {c:g} m", crop_run(c), "top_k", "refined", (y, y, y, y, y), paper4.get(float(c)))
              for c in sorted(config.crops_m)]
    return runs, table3, table4


# --------------------------------------------------------------------------- training


def _overrides(items: Sequence[str]) -> list[str]:
    return [item if item.startswith("--") else f"--config.{item.removeprefix('config.')}" for item in items]


def run_config(config: AblationConfig, run: Run, seed: int, root: str, seed_dir: str):
    """The experiment config of ``run`` for ``seed``."""
    common = [f"seed={seed}", f"data.seed={seed}"]
    if run.stage == 1:
        steps = [f"train.max_steps={config.stage1_steps}"] if config.stage1_steps else []
        items = [f"dataset.root={root}", *common, *steps, *config.stage1_overrides, *run.overrides]
        return configlib.load(config.stage1_config, _overrides(items))
    steps = [f"train.max_steps={config.refiner_steps}"] if config.refiner_steps else []
    items = [f"stage1_run={os.path.abspath(os.path.join(seed_dir, 'stage1'))}", *common, *steps,
             *config.refiner_overrides, *run.overrides]
    return configlib.load(config.refiner_config, _overrides(items))


def _read_json(path: str) -> dict | None:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


def _write_json(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)


def train_run(run_cfg, run_dir: str, progress: bool, stage1_marker: dict | None = None) -> dict:
    """Train (or resume) ``run_dir`` unless it finished with the same settings; returns its
    marker ``{"max_steps", "epochs", "dataset" | "stage1", "step", "reused"}``. A finished run
    made with other settings (steps, dataset, or for a refiner another stage-1 result) is
    refused: it would mix two experiments."""
    from cf2loc_jax.training import train

    want: dict[str, Any] = {"max_steps": int(run_cfg.train.max_steps), "epochs": int(run_cfg.train.epochs)}
    if stage1_marker is None:
        want["dataset"] = os.path.abspath(run_cfg.dataset.root)
    else:
        want["stage1"] = {k: v for k, v in stage1_marker.items() if k != "reused"}
    path = os.path.join(run_dir, RUN_MARKER)
    marker = _read_json(path)
    if marker is not None:
        if all(marker.get(k) == v for k, v in want.items()):
            return {**marker, "reused": True}
        diff = ", ".join(f"{k} {marker.get(k)!r} (now {v!r})" for k, v in want.items() if marker.get(k) != v)
        raise InputError(f"this finished run was made with {diff}: use another --out, or remove the run to "
                         "retrain it", run_dir)
    result = train.train_and_evaluate(run_cfg, run_dir, progress=progress)
    marker = {**want, "step": int(result["step"])}
    _write_json(path, marker)
    return {**marker, "reused": False}


# --------------------------------------------------------------------------- evaluation


def eval_run(config: AblationConfig, run_dir: str, modes: str, out_dir: str, progress: bool) -> dict:
    """The summary of ``run_dir`` (both stages for a refiner) on the ablation's queries with
    ``modes``; reused from ``out_dir`` when its key (steps, queries, seed, split) matches."""
    from cf2loc_jax.evaluation import evaluate

    key = {"run_marker": _read_json(os.path.join(run_dir, RUN_MARKER)), "modes": modes, "split": config.split,
           "max_queries": config.max_queries, "eval_seed": config.eval_seed}
    done = _read_json(os.path.join(out_dir, EVAL_MARKER))
    summary = _read_json(os.path.join(out_dir, "summary.json"))
    if done == key and summary is not None:
        return {**summary, "reused": True}
    overrides = (f"--config.modes.method={modes}", "--config.modes.k=1", f"--config.eval.seed={config.eval_seed}")
    summary = evaluate.evaluate(run_dir, config.split, out_dir, overrides, max_queries=config.max_queries,
                                progress=progress)
    _write_json(os.path.join(out_dir, EVAL_MARKER), key)
    return {**summary, "reused": False}


def _dataset_root(config: AblationConfig) -> str:
    """The dataset root; the quickstart's is generated (as bin/quickstart does) when absent."""
    if config.root:
        if not os.path.isdir(config.root):
            raise InputError("dataset root not found", config.root)
        return config.root
    if not os.path.isfile(os.path.join(QUICKSTART_DATA, "split.yaml")):
        from cf2loc_jax.synthetic.__main__ import main as synthetic_main

        print(f"generating the quickstart's synthetic dataset in {QUICKSTART_DATA}", file=sys.stderr)
        synthetic_main(["--out", QUICKSTART_DATA, *QUICKSTART_SYNTHETIC_ARGS, "--overwrite",
                        *([] if config.progress else ["--no-progress"])])
    return QUICKSTART_DATA


def _check_queries(config: AblationConfig, stage1_cfg) -> int:
    """The number of queries every row is evaluated on; refuses a split with too few."""
    from cf2loc_jax.models import experiment

    available = len(experiment.open_split(stage1_cfg, config.split, progress=False))
    n = min(available, config.max_queries)
    if n < config.min_queries:
        raise InputError(f"the {config.split} split has {available} photos, fewer than the {config.min_queries} "
                         "queries an ablation needs (below that, differences of a few points are noise): "
                         "generate a larger split or lower --min-queries", stage1_cfg.dataset.root)
    return n


# --------------------------------------------------------------------------- tables


def row_values(row: Row, evals: dict[tuple[int, str, str], dict], seeds: Sequence[int]) -> dict:
    """A row's recalls: the mean over seeds, its Wilson interval over all seeds' queries, and
    the per-seed values."""
    per_seed = [evals[(s, row.run, row.modes)][row.part] for s in seeds]
    counts = [int(r["count"]) for r in per_seed]
    total = sum(counts)
    out: dict[str, Any] = {"label": row.label, "run": row.run, "modes": row.modes, "part": row.part,
                           "marks": list(row.marks), "paper": None if row.paper is None else list(row.paper),
                           "queries_per_seed": counts[0], "queries_total": total, "recalls": {}}
    if len(set(counts)) != 1:
        raise InputError(f"row {row.label!r}: the seeds were evaluated on different numbers of queries {counts}")
    for k in RECALL_KEYS:
        vals = [float(r[k]) for r in per_seed]
        mean = sum(vals) / len(vals)
        lo, hi = metrics.wilson_interval(mean, total)
        out["recalls"][k] = {"mean": mean, "low": lo, "high": hi, "per_seed": vals}
    return out


def _table(rows: list[dict], first: str, marks: bool, several_seeds: bool) -> str:
    heads = [first] + (["MS", "RA", "RB", "Refiner", "LPR"] if marks else []) + list(RECALL_HEADS)
    heads += ["n", "paper (S3D): 0.1 / 0.5 / 1 m / 1 m 30°"] + (["≤ 1 m by seed"] if several_seeds else [])
    lines = ["| " + " | ".join(heads) + " |", "|---|" + (":-:|" * 5 if marks else "") + "---:|" * (len(heads) - 1 - 5 * marks)]
    for r in rows:
        cells = [r["label"]] + (r["marks"] if marks else [])
        cells += [f"{v['mean']:.1f} ({v['low']:.1f}-{v['high']:.1f})" for v in (r["recalls"][k] for k in RECALL_KEYS)]
        cells.append(str(r["queries_total"]))
        cells.append(" / ".join(f"{p:.1f}" for p in r["paper"]) if r["paper"] else "-")
        if several_seeds:
            cells.append(", ".join(f"{v:.1f}" for v in r["recalls"]["recall_le_1m"]["per_seed"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown(report: dict) -> str:
    """The two tables, the runs and how they were made."""
    seeds = report["seeds"]
    several = len(seeds) > 1
    n = report["queries"]
    lo, hi = metrics.wilson_interval(50.0, n * len(seeds))
    runs = "\n".join(f"| {r['run']} | {r['seed']} | {r['what']} | {r['step']} | {r['evaluated_step']} |"
                     for r in report["runs"])
    seed_text = (f"training seeds {', '.join(map(str, seeds))} (each recall is their mean; the interval covers "
                 "the queries, not the seeds)" if several else f"training seed {seeds[0]}")
    return "\n".join([
        f"# Ablations on {report['dataset']} ({report['split']} split), {report['date']}",
        "",
        f"{n} test queries (the first {n} photos of the split, the same for every row), {seed_text}, "
        f"evaluation seed {report['eval_seed']} (the same initial particles for every row). Recall in %, error "
        "≤ threshold (the official convention), with its 95 % Wilson interval over the queries: at 50 % it spans "
        f"{lo:.1f}-{hi:.1f}, so rows closer than that are not told apart. The paper's numbers (S3D full, other "
        "data and model sizes) show the expected shape only.",
        "",
        "## Table 3: components",
        "",
        f"MS: mode selection (the KDE top-density pick; without it the mean of the {report['particles']} particles, "
        "or the first one); RA: the joint map-pose rot90 augmentation in stage-1 training (the paper's RA); RB: the denoiser's "
        "relative attention bias (not a row of the paper: issue 12 asks for it); Refiner: stage 2 on the top "
        "candidate; LPR: local patch rotation (oriented crops; without it axis-aligned ones).",
        "",
        _table(report["table3"], "row", True, several),
        "",
        "## Table 4: local map size (refiner crop, oriented, on the full stage 1)",
        "",
        _table(report["table4"], "crop", False, several),
        "",
        "## Runs",
        "",
        "| run | seed | what | trained steps | evaluated checkpoint (best on validation) |",
        "|---|---:|---|---:|---|",
        runs,
        "",
        f"Command: `{report['command']}`",
        "",
    ])


# --------------------------------------------------------------------------- the ablation


def ablate(config: AblationConfig, command: str = "bin/ablate") -> dict:
    """Train what is missing, evaluate every row, write ``OUT/ablation.md`` and ``.json``;
    returns the report (``report["runs"]`` says which runs were reused)."""
    config = config.check()
    root = _dataset_root(config)
    validate.output_dir(config.out, "--out")
    probe = configlib.load(config.stage1_config, _overrides([f"dataset.root={root}", *config.stage1_overrides]))
    queries = _check_queries(config, probe)
    refiner_probe = configlib.load(config.refiner_config, _overrides(config.refiner_overrides))
    runs, table3, table4 = plan(config, float(refiner_probe.model.crop_size_m))
    needed = sorted({(r.run, r.modes) for r in table3 + table4})
    steps = len(config.seeds) * (len(runs) + len(needed))
    bar = tqdm(total=steps, desc="ablate", unit="job", dynamic_ncols=True, disable=not config.progress)
    markers: dict[tuple[int, str], dict] = {}
    evals: dict[tuple[int, str, str], dict] = {}
    try:
        for seed in config.seeds:
            seed_dir = os.path.join(config.out, f"seed{seed}")
            for run in runs:  # stage-1 runs first: the refiners read the full one
                bar.set_postfix_str(f"train {run.name} (seed {seed})")
                cfg = run_config(config, run, seed, root, seed_dir)
                stage1 = markers[(seed, "stage1")] if run.stage == 2 else None
                markers[(seed, run.name)] = train_run(cfg, os.path.join(seed_dir, run.name), config.progress, stage1)
                bar.update(1)
            for name, modes in needed:
                bar.set_postfix_str(f"evaluate {name} {modes} (seed {seed})")
                out_dir = os.path.join(seed_dir, "eval", f"{name}_{modes}")
                evals[(seed, name, modes)] = eval_run(config, os.path.join(seed_dir, name), modes, out_dir,
                                                      config.progress)
                bar.update(1)
    finally:
        bar.close()
    rows3 = [row_values(r, evals, config.seeds) for r in table3]
    rows4 = [row_values(r, evals, config.seeds) for r in table4]
    for r in rows3 + rows4:
        if r["queries_per_seed"] != queries:
            raise InputError(f"row {r['label']!r} was evaluated on {r['queries_per_seed']} queries, not {queries}")
    run_rows = []
    for seed in config.seeds:
        for run in runs:
            ev = next(e for (s, name, _), e in evals.items() if s == seed and name == run.name)
            evaluated = f"stage 1 step {ev['checkpoint_step']}" + (
                f", refiner step {ev['refiner_step']}" if "refiner_step" in ev else "")
            m = markers[(seed, run.name)]
            run_rows.append({"run": run.name, "seed": seed, "what": run.what, "step": m["step"],
                             "reused": m["reused"], "evaluated_step": evaluated,
                             "dir": os.path.join(config.out, f"seed{seed}", run.name)})
    report = {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
              "dataset": root, "split": config.split, "queries": queries, "seeds": list(config.seeds),
              "eval_seed": config.eval_seed, "particles": int(probe.diffusion.sample_particles), "table3": rows3, "table4": rows4, "runs": run_rows,
              "config": dataclasses.asdict(config), "command": command}
    text = markdown(report)
    with open(os.path.join(config.out, "ablation.md"), "w") as f:
        f.write(text)
    _write_json(os.path.join(config.out, "ablation.json"), report)
    report["markdown"] = text
    return report


LIST_FLAGS = {"seeds": "seeds", "crops": "crops_m", "stage1_override": "stage1_overrides",
              "refiner_override": "refiner_overrides"}


def build_parser() -> ArgumentParser:
    d = AblationConfig()
    p = ArgumentParser(prog="cf2loc_jax.ablate", description=__doc__.split("\n")[0])
    p.add_argument("--root", help=f"dataset root (default: {QUICKSTART_DATA}, generated as bin/quickstart does if absent)")
    p.add_argument("--out", help=f"folder of the runs, evaluations and tables (default {d.out})")
    p.add_argument("--stage1-config", help=f"default {d.stage1_config}")
    p.add_argument("--refiner-config", help=f"default {d.refiner_config}")
    p.add_argument("--stage1-steps", type=int, help="steps per stage-1 run (default: the config's)")
    p.add_argument("--refiner-steps", type=int, help="steps per refiner run (default: the config's)")
    p.add_argument("--seeds", type=int, nargs="+", help=f"training seeds, each run once per seed (default {list(d.seeds)})")
    p.add_argument("--eval-seed", type=int, help=f"initial particles of every query (default {d.eval_seed})")
    p.add_argument("--split", help=f"default {d.split}")
    p.add_argument("--max-queries", type=int, help=f"the first N photos of the split (default {d.max_queries})")
    p.add_argument("--min-queries", type=int, help=f"refuse a split with fewer queries (default {d.min_queries})")
    p.add_argument("--crops", type=float, nargs="+", help=f"Table 4 crop sizes in metres (default {list(d.crops_m)})")
    p.add_argument("--stage1-override", action="append", metavar="KEY=VALUE",
                   help="config override for every stage-1 run (repeatable)")
    p.add_argument("--refiner-override", action="append", metavar="KEY=VALUE",
                   help="config override for every refiner run (repeatable)")
    p.add_argument("--tiny", action="store_true", help="a few steps of a tiny model on the given --root (tests)")
    p.add_argument("--no-progress", action="store_true")
    return p


def config_from_args(a) -> AblationConfig:
    """The flags over the defaults (``--tiny``: over :func:`tiny_config`); overrides add up."""
    base = tiny_config() if a.tiny else AblationConfig()
    given = {LIST_FLAGS.get(k, k): v for k, v in vars(a).items() if v is not None and k not in ("tiny", "no_progress")}
    for k in ("seeds", "crops_m"):
        if k in given:
            given[k] = tuple(given[k])
    for k in ("stage1_overrides", "refiner_overrides"):
        if k in given:
            given[k] = getattr(base, k) + tuple(given[k])
    return dataclasses.replace(base, **given, progress=not a.no_progress)


@cli
def main(argv: list[str] | None = None) -> None:
    from cf2loc_jax.core import runtime

    argv = sys.argv[1:] if argv is None else argv
    config = config_from_args(build_parser().parse_args(argv)).check()  # bad flags fail before any work
    runtime.configure_cli()
    print(ablate(config, " ".join(["bin/ablate", *argv]))["markdown"])
