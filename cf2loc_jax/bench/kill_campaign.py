"""Kill campaign: SIGKILL training at random moments, resume with the same command, compare.

``python -m cf2loc_jax.bench.kill_campaign --out DIR [--trials 4] [--kills 4] [--seed 0]``
(``bin/kill_campaign``). Makes a tiny synthetic dataset, trains a tiny stage-1 config once
without interruption (the reference), then per trial trains the same config in a fresh run
directory, killing it ``--kills`` times at random phases and moments (:mod:`cf2loc_jax.core.faults`:
inside a step, right after or during a checkpoint save, inside validation; at a phase's end, a
random time into it, or a random time after it began) and resuming each time with the same
command until it finishes. Each finished trial is compared with the reference, bitwise:
parameters, batch statistics, optimizer state, step, RNG key, the input iterator's state, the
``best`` checkpoint and every ``metrics.jsonl`` record (losses, validation metrics, the frame ids
of every step). Writes ``DIR/report.json``: the kills by phase and mode, how many left a partial
checkpoint behind, every start's exit code, the comparisons. Exit 1 if any comparison failed or
a start could not read its run directory.

The helpers (:func:`train_command`, :func:`compare_runs`, ...) are what ``tests/test_crash.py``
uses on its fixed schedule of kills.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np

from cf2loc_jax.core import faults
from cf2loc_jax.core.errors import ArgumentParser, cli

TMP_MARK = ".orbax-checkpoint-tmp"
TIMING_KEYS = ("steps_per_sec",)  # differ between any two runs
START_TIMEOUT_S = 900
MAX_DELAY_S = 1.5  # random kill moments are drawn up to this far into (or after the start of) a phase
CAMPAIGN_STEPS, CAMPAIGN_EVAL_EVERY, CAMPAIGN_CKPT_EVERY = 16, 5, 3
# configs/synthetic_cnn.py at test size (a few seconds per start once compiled).
CAMPAIGN_OVERRIDES = (
    "data.image_size=[32, 48]", "data.floorplan_size=[32, 32]", "data.batch_size=4", "model.cnn_channels=[8, 16]",
    "model.feature_dim=32", "model.num_heads=2", "model.map_feature_dim=16", "model.image_token_grid=[2, 6]",
    "model.map_resnet_widths=[8, 16]", "model.dropout=0.1", "diffusion.sample_particles=16",
    "diffusion.sample_steps=4", "optim.warmup_steps=2", f"train.max_steps={CAMPAIGN_STEPS}",
    f"train.eval_every_steps={CAMPAIGN_EVAL_EVERY}", f"train.checkpoint_every_steps={CAMPAIGN_CKPT_EVERY}",
    "train.log_every_steps=1", "train.val_batch_size=4", "train.val_max_queries=8", "train.log_frame_ids=true",
)


# --------------------------------------------------------------------------- running


def train_command(config: str, workdir: str, overrides: tuple[str, ...] = ()) -> list[str]:
    """The training command line (the same for every start of a run)."""
    return [sys.executable, "-m", "cf2loc_jax.train", "--config", config, "--workdir", workdir, "--no-progress",
            *(f"--config.{o}" for o in overrides)]


def run_start(cmd: list[str], fault: str = "", cwd: str | None = None,
              timeout: float = START_TIMEOUT_S) -> subprocess.CompletedProcess:
    """One start of ``cmd``, with ``CF2LOC_FAULT=fault`` (none when empty)."""
    env = dict(os.environ)
    env.pop(faults.ENV, None)
    if fault:
        env[faults.ENV] = fault
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout)


def killed(proc: subprocess.CompletedProcess) -> bool:
    return proc.returncode == -signal.SIGKILL


def committed_steps(run: str, which: str = "latest") -> list[int]:
    """Steps of the committed checkpoints in ``run/checkpoints/which``."""
    path = os.path.join(run, "checkpoints", which)
    return sorted(int(n) for n in os.listdir(path) if n.isdigit()) if os.path.isdir(path) else []


def partial_checkpoints(run: str) -> list[str]:
    """Checkpoint folders an interrupted save left behind (orbax's temporary names)."""
    out = []
    for which in ("latest", "best"):
        path = os.path.join(run, "checkpoints", which)
        if os.path.isdir(path):
            out += [f"{which}/{n}" for n in os.listdir(path) if TMP_MARK in n]
    return sorted(out)


# --------------------------------------------------------------------------- comparing


def _restore(run: str, which: str, items: tuple[str, ...]) -> tuple[int, dict]:
    """The newest checkpoint's ``items`` on this process's first device, whatever devices and
    processes saved it (a two-process run compared with a one-process one)."""
    import orbax.checkpoint as ocp

    from cf2loc_jax.weights.checkpoints import local_target

    path = os.path.abspath(os.path.join(run, "checkpoints", which))
    manager = ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(create=False), item_names=items)
    try:
        step = manager.latest_step()
        args = {k: ocp.args.JsonRestore() if k in ("data", "meta") else
                ocp.args.StandardRestore(local_target(os.path.join(path, str(step), k))) for k in items}
        return step, dict(manager.restore(step, args=ocp.args.Composite(**args)))
    finally:
        manager.close()


def _leaves(tree: Any) -> list[tuple[str, np.ndarray]]:
    import jax

    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [(jax.tree_util.keystr(p), np.asarray(v)) for p, v in flat]


def _bitwise_diff(a: Any, b: Any, name: str) -> list[str]:
    """The leaves of two trees that are not bitwise equal (dtype, shape and bytes)."""
    la, lb = _leaves(a), _leaves(b)
    if [p for p, _ in la] != [p for p, _ in lb]:
        return [f"{name}: different structure"]
    return [f"{name}{p}" for (p, x), (_, y) in zip(la, lb)
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes()]


def read_metrics(run: str) -> list[dict]:
    """``metrics.jsonl`` without the timing fields."""
    with open(os.path.join(run, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records]


def compare_runs(reference: str, other: str) -> dict:
    """Bitwise comparison of two finished runs of the same config: final ``latest`` checkpoint
    (model, optimizer, step, key, iterator state), ``best``, ``metrics.jsonl`` and the frame ids
    of every step. ``equal`` is True when nothing differs; ``mismatches`` names what does."""
    ref_step, ref = _restore(reference, "latest", ("model", "train", "data", "meta"))
    step, got = _restore(other, "latest", ("model", "train", "data", "meta"))
    mismatches = [] if step == ref_step else [f"latest step {step} != {ref_step}"]
    for item in ("model", "train"):
        mismatches += _bitwise_diff(ref[item], got[item], item)
    mismatches += [f"{item} differs" for item in ("data", "meta") if ref[item] != got[item]]
    ref_best_step, ref_best = _restore(reference, "best", ("model", "meta"))
    best_step, best = _restore(other, "best", ("model", "meta"))
    if best_step != ref_best_step or best["meta"] != ref_best["meta"]:
        mismatches.append(f"best step/meta differ ({best_step} vs {ref_best_step})")
    mismatches += _bitwise_diff(ref_best["model"], best["model"], "best")
    ref_rec, rec = read_metrics(reference), read_metrics(other)
    ids = lambda rs: [(r["step"], r.get("frame_ids")) for r in rs if r["split"] == "train"]  # noqa: E731
    if ids(ref_rec) != ids(rec):
        mismatches.append("frame ids per step differ")
    if ref_rec != rec:
        mismatches.append("metrics.jsonl records differ")
    return {"equal": not mismatches, "mismatches": mismatches[:20], "latest_step": step, "best_step": best_step,
            "leaves_compared": len(_leaves(ref["model"])) + len(_leaves(ref["train"])) + len(_leaves(ref_best["model"])),
            "records_compared": len(ref_rec), "steps_compared": len(ids(ref_rec))}


# --------------------------------------------------------------------------- campaign


def _steps_of(phase: str, total: int, eval_every: int, ckpt_every: int) -> list[int]:
    steps = range(1, total + 1)
    if phase == "val":
        return [s for s in steps if s % eval_every == 0 or s == total]
    if phase == "save":
        return [s for s in steps if s % eval_every == 0 or s % ckpt_every == 0 or s == total]
    return list(steps)


def random_fault(rng: random.Random, after: int, total: int, eval_every: int, ckpt_every: int) -> str:
    """A fault at a random phase of a step after ``after``, at the phase's end, a random time into
    it (``+``) or a random time after it began (``~``)."""
    while True:
        phase = rng.choice(faults.KILL_PHASES)
        candidates = [s for s in _steps_of(phase, total, eval_every, ckpt_every) if s > after]
        if candidates:
            break
    step = rng.choice(candidates[:3])  # soon after the resume point: more kills per run
    mode = rng.choice(("", "+", "~"))
    return f"{phase}@{step}" + (f"{mode}{rng.uniform(0.0, MAX_DELAY_S):.3f}" if mode else "")


def write_dataset(root: str, seed: int) -> None:
    """A tiny synthetic dataset (4 houses x 6 views) unless ``root`` holds one."""
    if os.path.isfile(os.path.join(root, "split.yaml")):
        return
    from cf2loc_jax.synthetic.houses import PRESETS
    from cf2loc_jax.synthetic.render import Camera
    from cf2loc_jax.synthetic.writer import DatasetSpec, write_dataset as write

    write(root, DatasetSpec(scenes=4, views_per_scene=6, seed=seed, camera=Camera(32, 48), house=PRESETS["small"],
                            val_fraction=0.25, test_fraction=0.25), progress=False)


def campaign(out: str, trials: int, kills: int, seed: int, config: str) -> dict:
    rng = random.Random(seed)
    data = os.path.join(out, "data")
    write_dataset(data, seed)
    overrides = (f"dataset.root={os.path.abspath(data)}", *CAMPAIGN_OVERRIDES)
    reference = os.path.join(out, "reference")
    shutil.rmtree(reference, ignore_errors=True)
    t0 = time.perf_counter()
    proc = run_start(train_command(config, reference, overrides))
    if proc.returncode != 0:
        raise RuntimeError(f"reference run failed:\n{proc.stderr[-3000:]}")
    report: dict[str, Any] = {"config": config, "overrides": list(overrides), "steps": CAMPAIGN_STEPS,
                              "reference_s": round(time.perf_counter() - t0, 1), "trials": []}
    for trial in range(trials):
        run = os.path.join(out, f"trial{trial}")
        shutil.rmtree(run, ignore_errors=True)
        cmd = train_command(config, run, overrides)
        starts = []
        while True:
            resume_at = (committed_steps(run) or [0])[-1]
            fault = random_fault(rng, resume_at, CAMPAIGN_STEPS, CAMPAIGN_EVAL_EVERY, CAMPAIGN_CKPT_EVERY) \
                if sum(s["killed"] for s in starts) < kills else ""
            t = time.perf_counter()
            proc = run_start(cmd, fault)
            start = {"fault": fault, "resumed_at": resume_at, "rc": proc.returncode, "killed": killed(proc),
                     "partial_checkpoints": partial_checkpoints(run), "s": round(time.perf_counter() - t, 1)}
            if not start["killed"] and proc.returncode != 0:
                start["stderr"] = proc.stderr[-2000:]
            starts.append(start)
            print(json.dumps({"trial": trial, **{k: v for k, v in start.items() if k != "stderr"}}), flush=True)
            if not start["killed"]:  # finished (a fault whose moment never came included) or failed
                break
        finished = starts[-1]["rc"] == 0
        comparison = compare_runs(reference, run) if finished else {"equal": False, "mismatches": ["did not finish"]}
        report["trials"].append({"starts": starts, "comparison": comparison})
    report["summary"] = summarize(report["trials"])
    return report


def summarize(trials: list[dict]) -> dict:
    starts = [s for t in trials for s in t["starts"]]
    kills = [s for s in starts if s["killed"]]
    by = lambda key: {k: sum(key(s) == k for s in kills) for k in sorted({key(s) for s in kills})}  # noqa: E731
    return {
        "trials": len(trials), "starts": len(starts), "kills": len(kills),
        "kills_by_phase": by(lambda s: s["fault"].split("@")[0]),
        "kills_by_mode": by(lambda s: {"+": "into phase", "~": "after phase start"}.get(
            (re.findall(r"[+~]", s["fault"]) or [""])[0], "phase end")),
        "kills_leaving_partial_checkpoint": sum(bool(s["partial_checkpoints"]) for s in kills),
        "failed_starts": sum(not s["killed"] and s["rc"] != 0 for s in starts),
        "trials_bitwise_equal": sum(t["comparison"]["equal"] for t in trials),
        "leaves_compared_per_trial": trials[0]["comparison"].get("leaves_compared") if trials else 0,
        "records_compared_per_trial": trials[0]["comparison"].get("records_compared") if trials else 0,
    }


@cli
def main(argv: list[str] | None = None) -> None:
    p = ArgumentParser(prog="cf2loc_jax.bench.kill_campaign", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="work folder (dataset, runs, report.json)")
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--kills", type=int, default=4, help="kills per trial")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", default="configs/synthetic_cnn.py")
    a = p.parse_args(argv)
    if a.trials < 1 or a.kills < 0:
        p.error("--trials must be >= 1 and --kills >= 0")
    os.makedirs(a.out, exist_ok=True)
    report = campaign(a.out, a.trials, a.kills, a.seed, a.config)
    with open(os.path.join(a.out, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    print(json.dumps(report["summary"], indent=2))
    s = report["summary"]
    sys.exit(0 if s["trials_bitwise_equal"] == s["trials"] and not s["failed_starts"] else 1)


if __name__ == "__main__":
    main()
