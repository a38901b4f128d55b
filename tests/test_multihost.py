"""Multi-host training on JAX's runtime: two CPU processes (gloo collectives) on localhost train
as one process with the same global batch does, resume after one of them is killed, and each
process reads only its rows of every batch. Validation and ``evaluate --multihost`` split the
queries over the processes and merge the results: the same metrics and predictions as one process."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from cf2loc_jax.core import distributed
from cf2loc_jax.localization import inference
from cf2loc_jax.models import experiment
from cf2loc_jax.bench.kill_campaign import compare_runs, read_metrics, train_command
from cf2loc_jax.data.pipeline import stage1_loader
from cf2loc_jax.core.distributed import check_arguments, gather_rows, query_share
from cf2loc_jax.core.errors import InputError
from conftest import tiny_config
from test_crash import FAST_COMPILE_FLAGS, write_config

ROOT = Path(__file__).resolve().parents[1]
PROCESSES = 2
TIMEOUT_S = 600
# 3 validation queries: an uneven split (2 + 1) that the merged metrics must not notice.
OVERRIDES = {"train.max_steps": 4, "train.eval_every_steps": 100, "train.checkpoint_every_steps": 2,
             "train.log_frame_ids": True, "model.dropout": 0.1, "train.val_max_queries": 3}
EVAL_QUERIES = 5  # of the test split's 6: 3 + 2 over two processes, one partial batch each


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(devices: int, fault: str = "") -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices} {FAST_COMPILE_FLAGS}")
    env.pop("CF2LOC_FAULT", None)
    if fault:
        env["CF2LOC_FAULT"] = fault
    return env


def _start_processes(cmd: list[str], faults: dict[int, str] | None = None,
                     explicit: bool = True) -> list[subprocess.Popen]:
    """``cmd`` as each of the processes; ``explicit=False`` passes port and index as arguments
    (a script without the CLI flags)."""
    port = _free_port()
    flags = (lambda i: ["--coordinator", f"localhost:{port}", "--num-processes", str(PROCESSES), "--process-id", str(i)]
             if explicit else [str(port), str(i)])
    return [subprocess.Popen(cmd + flags(i), env=_env(1, (faults or {}).get(i, "")), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in range(PROCESSES)]


def _finish(procs: list[subprocess.Popen]) -> list[tuple[int, str]]:
    return [(p.wait(TIMEOUT_S), p.communicate()[1][-3000:]) for p in procs]


def _finish_with_output(procs: list[subprocess.Popen]) -> list[tuple[int, str, str]]:
    out = [p.communicate(timeout=TIMEOUT_S) for p in procs]
    return [(p.returncode, o, e[-3000:]) for p, (o, e) in zip(procs, out)]


@pytest.fixture(scope="module")
def two_process_run(tiny_dataset, tmp_path_factory) -> dict:
    """A run trained (and validated) by one process with two devices and the same run by two
    processes, one of them killed on the way and both resumed."""
    tmp_path = tmp_path_factory.mktemp("multihost")
    config = write_config(tmp_path / "tiny.py", tiny_dataset, **OVERRIDES)
    reference, multi = str(tmp_path / "one_process"), str(tmp_path / "two_processes")
    # The reference: one process with two devices, the same mesh shape and global batch.
    one = subprocess.run(train_command(config, reference), env=_env(PROCESSES), cwd=ROOT, capture_output=True,
                         text=True, timeout=TIMEOUT_S)
    assert one.returncode == 0, one.stderr[-3000:]
    # Two processes; process 1 dies inside step 3 (latest = 2, or none if its asynchronous save
    # had not finished); process 0 then waits in a collective until the launcher (as SLURM
    # would) takes it down. The same command resumes both and they finish the run.
    procs = _start_processes(train_command(config, multi), faults={1: "step@3"})
    assert procs[1].wait(TIMEOUT_S) == -signal.SIGKILL, procs[1].communicate()[1][-3000:]
    time.sleep(0.5)
    if procs[0].poll() is None:
        procs[0].send_signal(signal.SIGKILL)
    procs[0].wait(TIMEOUT_S)
    assert not any(r["step"] > 2 for r in read_metrics(multi))
    results = _finish(_start_processes(train_command(config, multi)))
    assert all(rc == 0 for rc, _ in results), results
    return {"reference": reference, "multi": multi, "tmp": tmp_path}


def test_two_processes_train_like_one_and_resume_after_one_is_killed(two_process_run):
    reference, multi = two_process_run["reference"], two_process_run["multi"]
    # Bitwise equal: parameters, optimizer state, iterator state, best, every record and the
    # frame ids of every step (process 0's metrics hold the global batch's ids).
    same = compare_runs(reference, multi)
    assert same["equal"], same["mismatches"]
    # The validation record too: two processes localized 2 + 1 of the queries, merged them and
    # wrote the metrics one process computes on all 3 (compare_runs compares every record).
    assert same["steps_compared"] == 4 and any(r["split"] == "val" for r in read_metrics(multi))
    assert all(len(r["frame_ids"]) == 4 for r in read_metrics(multi) if r["split"] == "train")
    # One process reads the two-process run (its arrays were saved from a two-device mesh).
    _, _, variables, meta = inference.load_stage1(multi)
    assert meta["step"] == 4 and jax.tree.leaves(variables)[0].sharding.num_devices == 1


def _evaluate_command(run: str, out: Path) -> list[str]:
    return [sys.executable, "-m", "cf2loc_jax.evaluate", "--checkpoint", run, "--split", "test", "--out", str(out),
            "--max-queries", str(EVAL_QUERIES), "--no-progress"]


def _without_latency(records: list[dict]) -> list[dict]:
    """The records without their latencies (a measurement, not a result)."""
    return [{k: v for k, v in r.items() if not k.endswith("_ms")} for r in records]


def _leaves(tree, path=()):
    """``(path, value)`` of every number or string in nested dicts and lists."""
    if isinstance(tree, dict):
        return [leaf for k in sorted(tree) for leaf in _leaves(tree[k], path + (k,))]
    if isinstance(tree, list):
        return [leaf for i, v in enumerate(tree) for leaf in _leaves(v, path + (i,))]
    return [(path, tree)]


def assert_same_results(got, want) -> None:
    """The same fields, the same strings and integers, floats equal up to float32 rounding: the
    XLA:CPU programs of one process with two devices and of two processes round alike on some CPUs
    (bitwise equal on the Intel machine) and not on others (2e-5 px on an AMD EPYC)."""
    got, want = _leaves(got), _leaves(want)
    assert [p for p, _ in got] == [p for p, _ in want]
    for (path, g), (_, w) in zip(got, want):
        if isinstance(w, float) or isinstance(g, float):
            assert g == pytest.approx(w, rel=1e-5, abs=1e-3), path
        else:
            assert g == w, path


def _predictions(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]


def test_two_process_evaluate_writes_the_predictions_of_one_process(two_process_run):
    run, tmp = two_process_run["multi"], two_process_run["tmp"]
    # One process with two devices: every device runs the rows it runs in the two-process
    # evaluation (the batch size is global), so the predictions agree to float32 rounding (a wrong
    # share of the queries would move poses by pixels, not 1e-5 px).
    one = subprocess.run(_evaluate_command(run, tmp / "eval_one"), env=_env(PROCESSES), cwd=ROOT,
                         capture_output=True, text=True, timeout=TIMEOUT_S)
    assert one.returncode == 0, one.stderr[-3000:]
    results = _finish_with_output(_start_processes(_evaluate_command(run, tmp / "eval_two") + ["--multihost"]))
    assert all(rc == 0 for rc, _, _ in results), results
    assert "Official convention" in results[0][1] and "Official convention" not in results[1][1]  # process 0 reports
    want, got = _predictions(tmp / "eval_one"), _predictions(tmp / "eval_two")
    assert [r["frame_id"] for r in got] == list(range(EVAL_QUERIES))  # all queries, in the dataset's order
    assert_same_results(_without_latency(got), _without_latency(want))
    summaries = [json.loads((tmp / d / "summary.json").read_text()) for d in ("eval_one", "eval_two")]
    first, second = _without_latency([s["stage1"] for s in summaries])
    assert_same_results(first, second)
    assert summaries[0]["chance"] == summaries[1]["chance"]


@pytest.mark.parametrize("queries", [0, 1, 2, 6, 7, 8])
@pytest.mark.parametrize("processes", [1, 2, 3])
def test_query_shares_cover_every_query_once_in_order(queries, processes):
    shares = [query_share(queries, p, processes) for p in range(processes)]
    covered = np.concatenate([np.arange(queries)[s] for s in shares])
    np.testing.assert_array_equal(covered, np.arange(queries))  # each once, in order, contiguous
    sizes = [s.stop - s.start for s in shares]
    assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)
    if (queries, processes) == (7, 3):
        assert sizes == [3, 2, 2]


def test_gather_rows_returns_every_dtype_bitwise_in_one_process():
    tree = {"f64": np.random.default_rng(0).normal(size=(5, 2, 3)), "b": np.arange(5) % 2 == 0,
            "i": np.arange(5, dtype=np.int16), "none": None}
    got = gather_rows(tree, 5, [3])
    assert got["none"] is None
    for key in ("f64", "b", "i"):
        assert got[key].dtype == tree[key].dtype
        np.testing.assert_array_equal(got[key], tree[key][:3])
    with pytest.raises(ValueError, match="5 rows"):
        gather_rows({"x": np.zeros(4)}, 5, [5])
    assert distributed.split_queries(lambda q, mesh, b: {"q": q * b}, np.arange(3), None, 2)["q"].tolist() == [0, 2, 4]


def test_two_processes_split_queries_and_merge_them_bitwise():
    results = _finish_with_output(_start_processes([sys.executable, str(ROOT / "tests" / "multihost_split.py")],
                                                   explicit=False))
    assert all(rc == 0 for rc, _, _ in results), results
    for index, (_, out, _) in enumerate(results):
        record = json.loads(out.strip().splitlines()[-1])
        assert record == {"process": index, "global_devices": PROCESSES, "equal_1": True, "equal_2": True,
                          "equal_7": True, "local_copy": True}, record


def test_each_process_reads_its_rows_of_the_same_global_batches(tiny_dataset):
    c = tiny_config(tiny_dataset)
    ds = experiment.open_split(c, "train", progress=False)
    cfg = experiment.data_config(c)
    with stage1_loader(ds, cfg, training=True) as full:
        whole = [next(full) for _ in range(5)]
        state = full.get_state()
    for count in (2, 4):
        parts = []
        for index in range(count):
            with stage1_loader(ds, cfg, training=True, shard=(index, count)) as loader:
                parts.append([next(loader) for _ in range(5)])
                assert loader.get_state() == state  # the state counts global batches: resumable anywhere
        for b in range(5):
            for key in whole[b]:
                np.testing.assert_array_equal(np.concatenate([p[b][key] for p in parts]), whole[b][key])
    with stage1_loader(ds, cfg, training=True, shard=(1, 2), state={**state, "next_batch": 3}) as loader:
        np.testing.assert_array_equal(next(loader)["frame_id"], whole[3]["frame_id"][2:])
    with pytest.raises(ValueError, match="does not split"):
        stage1_loader(ds, cfg, training=True, shard=(0, 3))


@pytest.mark.parametrize("argv, message", [
    (["--coordinator", "localhost:1234"], "go together"),
    (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
    (["--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"], "at least 1"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], r"\[0, 2\)"),
])
def test_bad_multihost_flags_are_one_line(argv, message):
    from cf2loc_jax.core import distributed
    from cf2loc_jax.core.errors import ArgumentParser

    p = ArgumentParser()
    distributed.add_arguments(p)
    with pytest.raises(InputError, match=message):
        check_arguments(p.parse_args(argv))


def test_multihost_without_a_cluster_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cf2loc_jax.train", "--config", "configs/synthetic.py",
                           "--workdir", str(tmp_path / "w"), "--multihost"], env=_env(1), cwd=ROOT,
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1].startswith("error: cannot start the multi-host runtime"), proc.stderr
