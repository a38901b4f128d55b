"""Crash-proof training: SIGKILLed at chosen moments and resumed, a run ends bitwise where an
uninterrupted one ends; non-finite steps never reach a checkpoint; the fault hooks themselves."""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import numpy as np
import pytest

from cf2loc_jax.core import faults
from cf2loc_jax.training import train
from cf2loc_jax.weights import checkpoints
from cf2loc_jax.bench.kill_campaign import (
    committed_steps, compare_runs, killed, partial_checkpoints, read_metrics, run_start, train_command,
)
from cf2loc_jax.core.errors import InputError
from conftest import tiny_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG_TEMPLATE = '''"""A tiny stage-1 config for subprocess runs (written by tests)."""
import sys

sys.path.insert(0, {tests!r})
from conftest import tiny_config


def get_config():
    return tiny_config({root!r}, **{overrides!r})
'''
# 8 steps: checkpoints at 2, 4 (and 3, 6, 8 with validation), dropout on so the RNG matters.
# Subprocess runs compile without XLA's optimisation passes (twice as fast to start cold on CPU;
# the runs compared all use the same flags, so bitwise equality still means the same program).
FAST_COMPILE_FLAGS = "--xla_backend_optimization_level=0"
CRASH_OVERRIDES = {"train.max_steps": 8, "train.eval_every_steps": 3, "train.checkpoint_every_steps": 2,
                   "train.log_frame_ids": True, "model.dropout": 0.1}


def write_config(path: Path, root, **overrides) -> str:
    """A config file of ``tiny_config(root, **overrides)`` (what a subprocess ``train`` reads)."""
    path.write_text(CONFIG_TEMPLATE.format(tests=str(ROOT / "tests"), root=str(root), overrides=overrides))
    return str(path)


@pytest.fixture
def fast_compile(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", FAST_COMPILE_FLAGS)


def test_killed_three_times_ends_bitwise_like_an_uninterrupted_run(tiny_dataset, tmp_path, fast_compile):
    config = write_config(tmp_path / "tiny.py", tiny_dataset, **CRASH_OVERRIDES)
    reference, run = str(tmp_path / "reference"), str(tmp_path / "crashed")
    proc = run_start(train_command(config, reference), cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    cmd = train_command(config, run)
    # In the step making step 3; while orbax writes step 4; 0.2 s into (at the latest: at the
    # end of) the validation at step 6, before its record and checkpoints. Saves are
    # asynchronous: a kill soon after one may lose it (the next start resumes from the one before).
    for fault, at_most in (("step@3", 2), ("save@4", 4), ("val@6+0.2", 4)):
        proc = run_start(cmd, fault, cwd=str(ROOT))
        assert killed(proc), (fault, proc.returncode, proc.stderr[-3000:])
        assert all(s <= at_most for s in committed_steps(run)), (fault, committed_steps(run))
        assert not any(r["step"] >= 6 and r["split"] == "val" for r in read_metrics(run))
    proc = run_start(cmd, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = compare_runs(reference, run)
    assert result["equal"], result["mismatches"]
    assert result["latest_step"] == 8 and result["steps_compared"] == 8 and result["leaves_compared"] > 10
    records = read_metrics(run)
    assert [r["step"] for r in records if r["split"] == "train"] == list(range(1, 9))  # no step twice
    assert all(len(r["frame_ids"]) == 4 for r in records if r["split"] == "train")
    assert not partial_checkpoints(run)


def _nan_run(tiny_dataset, tmp_path, monkeypatch, action: str, name: str):
    monkeypatch.setenv(faults.ENV, "nan@3")
    c = tiny_config(tiny_dataset, **{"train.max_steps": 4, "train.eval_every_steps": 2,
                                     "train.checkpoint_every_steps": 1, "train.keep_checkpoints": 5,
                                     "train.nonfinite": action})
    return str(tmp_path / name), c


def _latest(run: str, step: int) -> dict:
    ckpt = checkpoints.RunCheckpoints(run, read_only=True)
    try:
        import orbax.checkpoint as ocp

        out = ckpt.latest.restore(step, args=ocp.args.Composite(model=ocp.args.StandardRestore(),
                                                                train=ocp.args.StandardRestore()))
        return jax.device_get({"model": out["model"], "opt_state": out["train"]["opt_state"]})
    finally:
        ckpt.close()


def test_nonfinite_step_is_skipped_counted_and_never_saved(tiny_dataset, tmp_path, monkeypatch):
    run, c = _nan_run(tiny_dataset, tmp_path, monkeypatch, "skip", "skip")
    result = train.train_and_evaluate(c, run, progress=False)
    assert result["step"] == 4 and result["nonfinite_skipped"] == 1
    records = [json.loads(line) for line in Path(run, "metrics.jsonl").read_text().splitlines()]
    bad = [r for r in records if r["split"] == "nonfinite"]
    assert bad == [{"step": 3, "split": "nonfinite", "nonfinite": ["loss", "grads"], "loss": None,
                    "action": "skip", "skipped_total": 1}]
    # The skipped step changed neither parameters nor optimizer state (Adam's count included);
    # the steps around it did, and every saved value is finite.
    s2, s3, s4 = (_latest(run, s) for s in (2, 3, 4))
    jax.tree.map(np.testing.assert_array_equal, s3, s2)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(s4["model"]), jax.tree.leaves(s3["model"])))
    assert all(np.all(np.isfinite(x)) for s in (s2, s3, s4) for x in jax.tree.leaves(s))


def test_nonfinite_stop_keeps_the_last_good_checkpoints(tiny_dataset, tmp_path, monkeypatch):
    run, c = _nan_run(tiny_dataset, tmp_path, monkeypatch, "stop", "stop")
    with pytest.raises(InputError) as e:  # the CLIs print it as one line, exit 2
        train.train_and_evaluate(c, run, progress=False)
    assert "non-finite loss and grads at step 3" in str(e.value) and "step 2" in str(e.value)
    assert "\n" not in str(e.value)
    assert committed_steps(run) == [1, 2] and committed_steps(run, "best") == [2]
    records = [json.loads(line) for line in Path(run, "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["split"] == "nonfinite" and records[-1]["action"] == "stop" and records[-1]["step"] == 3
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(_latest(run, 2)))


def test_fault_specs_parse_and_bad_ones_are_one_line():
    plan = faults.parse("step@3, save@4+0.5,val@6~1.25,nan@2")
    assert [(f.phase, f.step, f.delay, f.bounded) for f in plan] == [
        ("step", 3, None, True), ("save", 4, 0.5, True), ("val", 6, 1.25, False), ("nan", 2, None, True)]
    for bad in ("step3", "boom@3", "step@-1", "save@2+x"):
        with pytest.raises(InputError, match=faults.ENV):
            faults.parse(bad)
    empty = faults.FaultPlan()
    batch = {"image": np.ones((2, 3), np.float32)}
    assert empty.poison(batch, 2) is batch
    assert np.isnan(faults.FaultPlan(plan).poison(batch, 2)["image"]).all()
    assert faults.FaultPlan(plan).poison(batch, 3) is batch


def test_metrics_rewind_drops_later_records_and_a_torn_line(tmp_path):
    writer = train.MetricsWriter(str(tmp_path))
    for step in (1, 2, 3):
        writer.write({"step": step, "split": "train", "loss": float(step)})
    writer.write({"step": 3, "split": "val", "x": float("nan")})
    with open(writer.path, "a") as f:
        f.write('{"step": 4, "spl')  # a kill in the middle of an append
    assert writer.rewind(2) == 3
    assert [json.loads(line)["step"] for line in open(writer.path)] == [1, 2]
    assert writer.rewind(2) == 0 and not os.path.exists(writer.path + ".tmp")
    assert train.MetricsWriter(str(tmp_path / "none")).rewind(5) == 0


def test_a_bad_nonfinite_choice_is_one_line(tmp_path):
    with pytest.raises(InputError, match="train.nonfinite must be one of skip, stop"):
        train.NonFiniteMonitor("ignore", train.MetricsWriter(str(tmp_path)))
