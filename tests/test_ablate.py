"""``bin/ablate`` at the tiny size: both tables with every row on the same queries, finished runs
reused, the relative-bias switch, and bad input as one line with exit 2."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import yaml

from cf2loc_jax.localization import inference
from cf2loc_jax.studies import ablate
from cf2loc_jax.weights import keys as weights
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.models.stage1 import Stage1Config

ROOT = Path(__file__).resolve().parents[1]
OFFICIAL_KEYS = json.loads((ROOT / "tests" / "fixtures" / "official_keys.json").read_text())
# The first run compiles every variant's training step: XLA's optimisation passes would cost more
# than the few steps they speed up (about half the test's time on 2 cores).
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
TABLE3_RUNS = ["stage1_no_rot90", "stage1_no_rot90", "refiner_crop5m", "refiner_crop5m_axis", "refiner_crop5m",
               "stage1", "stage1", "stage1_no_relbias"]


def _param_paths(tree) -> list[str]:
    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(tree)]


def _test_photos(root: Path) -> int:
    split = yaml.safe_load((root / "split.yaml").read_text())
    return sum(len(os.listdir(root / s / "imgs")) for s in split["test"])


def _main_exit(argv, capsys) -> tuple[int, list[str]]:
    with pytest.raises(SystemExit) as e:
        ablate.main(argv)
    return e.value.code, capsys.readouterr().err.strip().splitlines()


@pytest.fixture(scope="module")
def ablation(tiny_dataset, tmp_path_factory):
    """One tiny ablation, run as the command (a fresh process), and how long it took."""
    out = tmp_path_factory.mktemp("ablate") / "out"
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=FAST_COMPILE)
    argv = ["--tiny", "--root", str(tiny_dataset), "--out", str(out), "--no-progress"]
    r = subprocess.run([sys.executable, "-m", "cf2loc_jax.ablate", *argv], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, argv, r.stdout, json.loads((out / "ablation.json").read_text())


def test_both_tables_have_every_row_on_the_same_queries(ablation, tiny_dataset):
    out, _, printed, report = ablation
    n = _test_photos(tiny_dataset)
    assert report["queries"] == n == ablate.TINY_QUERIES and report["seeds"] == list(ablate.DEFAULT_SEEDS)
    assert [r["run"] for r in report["table3"]] == TABLE3_RUNS
    assert [r["modes"] for r in report["table3"]] == ["mean", "top_k", "top_k", "top_k", "top_k", "mean", "first",
                                                      "top_k"]
    assert [r["part"] for r in report["table3"]] == ["stage1"] * 3 + ["refined"] * 2 + ["stage1"] * 3
    # MS, RA, RB, Refiner, LPR: the paper's five cumulative rows, then the three of our own.
    assert [r["marks"].count("✓") for r in report["table3"][:5]] == [1, 2, 3, 4, 5]
    assert [r["run"] for r in report["table4"]] == ["refiner_crop3m", "refiner_crop5m", "refiner_crop7m"]
    text = (out / "ablation.md").read_text()
    assert printed.rstrip().endswith(text.strip())
    for r in report["table3"] + report["table4"]:
        assert r["queries_total"] == n and r["label"] in text
        for v in r["recalls"].values():
            assert v["low"] - 1e-9 <= v["mean"] <= v["high"] + 1e-9 and v["high"] - v["low"] > 30.0  # 6 queries: wide
    assert text.count(f"| {n} |") == len(report["table3"]) + len(report["table4"])
    assert "## Table 3" in text and "## Table 4" in text and "training seed 42" in text and f"{n} test queries" in text
    # Every row saw the same queries with the same initial particles: the two refiners on the full
    # stage 1 start from identical coarse poses, and the 5 m row of Table 4 is the full method's.
    coarse = [[json.loads(line)["coarse_px"] for line in (out / "seed42" / "eval" / f"{run}_top_k" /
                                                        "predictions.jsonl").read_text().splitlines()]
              for run in ("refiner_crop5m", "refiner_crop5m_axis", "refiner_crop3m")]
    assert len(coarse[0]) == n and coarse[0] == coarse[1] == coarse[2]
    assert report["table4"][1]["recalls"] == report["table3"][4]["recalls"]


def test_runs_have_the_asked_steps_and_the_no_bias_model_has_no_bias(ablation):
    out, _, _, report = ablation
    steps = {r["run"]: r["step"] for r in report["runs"]}
    assert len(steps) == 7 and not any(r["reused"] for r in report["runs"])
    assert all(steps[name] == (ablate.TINY_STEPS[0] if name.startswith("stage1") else ablate.TINY_STEPS[1])
               for name in steps)
    rotated = json.loads((out / "seed42" / "stage1_no_rot90" / "config.json").read_text())
    assert rotated["data"]["rot90_p"] == 0.0 and rotated["seed"] == 42
    refiner = json.loads((out / "seed42" / "refiner_crop5m_axis" / "config.json").read_text())
    assert refiner["model"]["oriented_crop"] is False and refiner["model"]["crop_size_m"] == 5.0
    _, _, with_bias, _ = inference.load_stage1(str(out / "seed42" / "stage1"))
    _, model, without, _ = inference.load_stage1(str(out / "seed42" / "stage1_no_relbias"))
    assert not model.config.relative_bias
    assert any("relative_bias" in p for p in _param_paths(with_bias["params"]))
    assert not any("relative_bias" in p for p in _param_paths(without["params"]))


def test_a_second_invocation_reuses_runs_and_evaluations(ablation, capsys, monkeypatch):
    out, argv, _, first = ablation
    metrics = {p: p.read_bytes() for p in out.glob("seed42/*/metrics.jsonl")}
    assert len(metrics) == 7
    monkeypatch.chdir(ROOT)
    ablate.main(argv)
    assert "## Table 4" in capsys.readouterr().out
    second = json.loads((out / "ablation.json").read_text())
    assert all(r["reused"] for r in second["runs"]) and second["runs"] == [dict(r, reused=True) for r in first["runs"]]
    assert second["table3"] == first["table3"] and second["table4"] == first["table4"]
    assert {p: p.read_bytes() for p in metrics} == metrics  # nothing was trained again
    # Other steps for a finished run: refused, not mixed into the tables.
    code, err = _main_exit([*argv, "--stage1-steps", "5"], capsys)
    assert code == 2 and len(err) == 1 and "stage1" in err[0] and "max_steps 3 (now 5)" in err[0]


def test_relative_bias_switch_keeps_the_official_mapping():
    official = Stage1Config.from_official(OFFICIAL_KEYS["stage1_s3d_config"])
    assert official.relative_bias  # official checkpoints always carry it
    shapes = weights.stage1_variable_shapes(official)["params"]
    assert sum("relative_bias" in p for p in _param_paths(shapes)) == 8  # 2 blocks x (fc1, fc2) x (kernel, bias)
    off = Stage1Config(relative_bias=False)
    assert not any("relative_bias" in p for p in _param_paths(weights.stage1_variable_shapes(off)["params"]))
    assert not any("relative_bias" in e.key for e in weights.stage1_entries(off))
    mapped = {e.key for e in weights.stage1_entries(official)}
    assert sum("relative_bias" in k for k in mapped) == 8
    state = {k: np.zeros(s, np.float32) for k, s in OFFICIAL_KEYS["stage1_s3d"].items()}
    weights.convert_stage1(state, official)  # maps completely (tests/test_weights.py checks the values)
    with pytest.raises(InputError, match="relative_bias"):
        weights.convert_stage1(state, Stage1Config.from_official(OFFICIAL_KEYS["stage1_s3d_config"],
                                                                 relative_bias=False))


def test_quickstart_dataset_command_is_bin_quickstart_s():
    text = (ROOT / "bin" / "quickstart").read_text()
    synth = shlex.split(text.split("SYNTH_ARGS=(", 1)[1].split(")", 1)[0].replace("\\\n", " "), comments=True)
    line = next(ln for ln in text.splitlines() if "python -m cf2loc_jax.synthetic --out \"$DATA\"" in ln)
    args = shlex.split(line.split("python -m cf2loc_jax.synthetic", 1)[1])
    args = [a for a in args if a != "${SYNTH_ARGS[@]}"]
    at = args.index("--out")
    assert tuple(synth + args[:at] + args[at + 2:]) == ablate.QUICKSTART_SYNTHETIC_ARGS


def test_bad_input_is_one_line_and_exit_2(tiny_dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    missing = tmp_path / "no_such_data"
    cases = [
        (["--root", str(missing), "--out", str(tmp_path / "a")], str(missing)),
        (["--root", str(tiny_dataset), "--max-queries", "0", "--out", str(tmp_path / "b")], "--max-queries"),
        (["--root", str(tiny_dataset), "--max-queries", "100", "--out", str(tmp_path / "c")], "--min-queries"),
        (["--root", str(tiny_dataset), "--out", str(tmp_path / "d")], "fewer than the 300 queries"),
        (["--root", str(tiny_dataset), "--seeds", "1", "1", "--out", str(tmp_path / "e")], "repeats a seed"),
        (["--root", str(tiny_dataset), "--crops", "0", "--out", str(tmp_path / "f")], "--crops"),
    ]
    for argv, needle in cases:
        code, err = _main_exit(argv, capsys)
        assert code == 2 and len(err) == 1 and needle in err[0], (argv, err)
    assert not any((tmp_path / d).exists() for d in "abcdef")  # refused before any run was made


def test_a_run_from_before_the_switch_keeps_its_model(tiny_dataset, tmp_path):
    """A config.json written before ``model.relative_bias`` existed is the same model as the
    default (it resumes) and not the no-bias one (refused before any step)."""
    from cf2loc_jax.core import configlib
    from cf2loc_jax.models import experiment
    from cf2loc_jax.training import train
    from tests.conftest import tiny_config

    config = tiny_config(tiny_dataset)
    old = json.loads(configlib.to_json(config))
    del old["model"]["relative_bias"]
    assert experiment.model_section(configlib.from_json(json.dumps(old))) == experiment.model_section(config)
    (tmp_path / "config.json").write_text(json.dumps(old))
    no_bias = configlib.apply_overrides(config, ["model.relative_bias=false"])
    with pytest.raises(InputError, match="different model config"):
        train.train_and_evaluate(no_bias, str(tmp_path), progress=False)
