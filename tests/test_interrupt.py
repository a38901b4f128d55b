"""Ctrl-C of the long-running commands (issue 31): a real ``python -m`` process gets SIGINT at a
chosen moment (tests/interrupt_at.py); it exits 130 with the one line ``interrupted`` and leaves
nothing half-written: a folder's previous outputs whole, no temporary file, a training run its
complete checkpoints, a feature cache the shards it finished."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cf2loc_jax.bench.kill_campaign import committed_steps, partial_checkpoints, read_metrics
from cf2loc_jax.data import feature_cache
from cf2loc_jax.evaluation import figures
from cf2loc_jax.tracking import evaluate as tev
from cf2loc_jax.tracking import track
from test_crash import CRASH_OVERRIDES, FAST_COMPILE_FLAGS, write_config

ROOT = Path(__file__).resolve().parents[1]
RUNNER = Path(__file__).with_name("interrupt_at.py")
COMPILE = "jax._src.compiler:backend_compile_and_load"  # XLA compiles one jitted program here
TRACK_FLAGS = ("--no-progress", "--config.tracking.likelihood=kde", "--config.tracking.num_particles=16",
               "--config.tracking.num_proposals=8")


def interrupted(target: str, nth: int, delay: float, module: str, *args, cache: bool = True) -> None:
    """Run ``python -m module args`` with Ctrl-C (SIGINT to its process group) at the ``nth`` call of
    ``target`` (+``delay`` s); it must exit 130 with the line ``interrupted`` on stderr, after nothing
    but the command's own one-line notes (no traceback, no crash). ``cache=False``: without the
    persistent compilation cache, so that XLA really compiles."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **({} if cache else {"CF2LOC_XLA_CACHE": ""})}
    proc = subprocess.run([sys.executable, str(RUNNER), target, str(nth), str(delay), module, *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=300, start_new_session=True)
    lines = proc.stderr.splitlines()
    assert proc.returncode == 130 and lines[-1:] == ["interrupted"], (proc.returncode, proc.stderr[-3000:])
    # the command's own one-line notes: warnings, and what track did with the walk's camera
    assert all("warning: " in line or ": camera " in line for line in lines[:-1]), proc.stderr[-3000:]


def previous_outputs(folder: Path, names: tuple[str, ...]) -> dict[str, bytes]:
    """Stand-ins for a finished run's outputs in ``folder``; returns the folder's files."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        (folder / name).write_text(f"the previous run's {name}\n")
    return files_in(folder)


def files_in(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def _walk(walks: Path) -> Path:
    return next(p for p in sorted(walks.iterdir()) if p.is_dir())


@pytest.mark.parametrize("target, delay", [
    ("orbax.checkpoint:CheckpointManager.restore", 0),  # loading the run
    *[(f"{COMPILE}~track_frame", 1.0)] * 3,  # inside the tracker's XLA compilation: crashed (exit 139) before
    ("PIL.Image:Image.save", 0),  # writing particles.gif, after poses.jsonl and trajectory.png
], ids=["load", "compile-1", "compile-2", "compile-3", "writing"])
def test_track(walks, trained_refiner, tmp_path, target, delay):
    out = tmp_path / "track"
    before = previous_outputs(out, track.OUTPUTS)
    interrupted(target, 1, delay, "cf2loc_jax.track", _walk(walks), "--checkpoint", trained_refiner[0], "--out", out,
                *TRACK_FLAGS, cache=not target.startswith(COMPILE))
    assert files_in(out) == before


def test_evaluate_sequences_while_writing(walks, trained_refiner, tmp_path):
    out = tmp_path / "eval"
    before = previous_outputs(out, tev.OUTPUTS)
    interrupted("matplotlib.figure:Figure.savefig", 1, 0, "cf2loc_jax.evaluate", "--sequences", walks, "--checkpoint",
                trained_refiner[0], "--out", out, "--methods", "histogram_raymatch_oracle", "--calibrate-on", "",
                "--no-progress")
    assert files_in(out) == before


def test_evaluate_photos_while_writing(trained_run, tmp_path):
    out = tmp_path / "eval"
    before = previous_outputs(out, figures.OUTPUTS)
    interrupted("matplotlib.figure:Figure.savefig", 1, 0, "cf2loc_jax.evaluate", "--checkpoint", trained_run[0],
                "--method", "raymatch_oracle", "--out", out, "--no-progress")
    assert files_in(out) == before


def test_train_keeps_its_complete_checkpoints(tiny_dataset, tmp_path, monkeypatch):
    """Stopped before step 3, while step 2's checkpoint is being written: that one is finished and
    whole, no partial one is left, and metrics.jsonl holds whole records (a run resumes from such
    a folder with the same command: tests/test_crash.py, whose compiled train step this shares)."""
    monkeypatch.setenv("XLA_FLAGS", FAST_COMPILE_FLAGS)
    config = write_config(tmp_path / "tiny.py", tiny_dataset, **CRASH_OVERRIDES)
    run = str(tmp_path / "run")
    interrupted("cf2loc_jax.core.sharding:put_batch", 3, 0, "cf2loc_jax.train", "--config", config, "--workdir", run,
                "--no-progress")
    assert committed_steps(run) == [2] and not partial_checkpoints(run)
    assert [r["step"] for r in read_metrics(run)] == [1, 2]


@pytest.mark.parametrize("workers", [1, 2])
def test_synthetic_walks_leave_no_folder(tmp_path, workers):
    """With ``--workers 2`` the pool's workers get the Ctrl-C too: none prints a traceback."""
    out = tmp_path / "data"
    target = ("cf2loc_jax.synthetic.writer:_scene_job", 2, 0) if workers == 1 else (
        "multiprocessing.pool:Pool.imap_unordered", 1, 1.0)  # while the workers render (400 scenes: seconds)
    interrupted(*target, "cf2loc_jax.synthetic", "--out", out, "--scenes", 3 if workers == 1 else 400,
                "--views-per-scene", 1, "--image-size", 32, 48, "--preset", "small", "--trajectories", 1,
                "--frames", 3, "--workers", workers, "--no-progress")
    assert os.listdir(tmp_path) == []  # neither the output nor its .tmp-* folder


def test_floorplan_fix_leaves_no_file(tmp_path):
    out = tmp_path / "fixed.json"  # stopped as the repaired plan is renamed into place
    interrupted("os:replace~fixed.json", 1, 0, "cf2loc_jax.floorplan", "check", ROOT / "examples" / "traced_flat.json",
                "--fix", "--out", out)
    assert os.listdir(tmp_path) == []


def test_cache_build_keeps_its_finished_shards(tiny_dataset, tmp_path):
    """Stopped as its second shard is renamed into place: no ``.tmp`` shard is left and the
    manifest lists the finished shard, whole (a rerun resumes after it: tests/test_feature_cache.py)."""
    config = tmp_path / "frozen.py"
    config.write_text(f"import sys\nsys.path.insert(0, {str(ROOT / 'tests')!r})\n"
                      "from test_feature_cache import frozen_config\n\n\n"
                      f"def get_config():\n    return frozen_config({str(tiny_dataset)!r})\n")
    out = tmp_path / "cache"
    interrupted("os:replace~array_record.tmp", 2, 0, "cf2loc_jax.cache", "build", "--config", config, "--out", out,
                "--no-progress", "--batch-size", 3, "--shard-size", 3)
    assert sorted(p.name for p in (out / "train").iterdir()) == [feature_cache.shard_name(0)]
    shards = json.loads((out / "cache.json").read_text())["splits"]["train"]["shards"]
    assert [(s["file"], s["bytes"]) for s in shards] == [(feature_cache.shard_name(0),
                                                         (out / "train" / feature_cache.shard_name(0)).stat().st_size)]
