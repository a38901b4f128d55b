"""Damaged run directories: detected at restore with one line, falling back to the previous good step."""

from __future__ import annotations

import json
import os
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.core import configlib
from cf2loc_jax.models import experiment
from cf2loc_jax.weights import checkpoints
from cf2loc_jax.core.errors import InputError


def _trees(step: int):
    model = {"params": {"w": jnp.full((3, 4), float(step)), "b": jnp.arange(5.0) + step}, "batch_stats": {}}
    train = {"step": jnp.int32(step), "opt_state": {"mu": jnp.full((7,), step, jnp.float32)},
             "key": jnp.array([step, 1], jnp.uint32)}
    return model, train


@pytest.fixture(scope="module")
def run_template(tmp_path_factory):
    """A run directory with latest steps 2 and 4 and best step 4, all complete and sealed."""
    run = tmp_path_factory.mktemp("ckpt") / "run"
    store = checkpoints.RunCheckpoints(str(run), keep_latest=2)
    for step in (2, 4):
        model, train = _trees(step)
        store.save_latest(step, model, train, {"iter": step}, {"epoch": 0, "step": step})
    store.save_best(4, _trees(4)[0], {"value": 0.5, "step": 4})
    store.close()
    return run


def _copy(template, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(template, run)
    return run


def _restore_latest(run):
    store = checkpoints.RunCheckpoints(str(run))
    try:
        model, train = _trees(0)
        return store.restore_latest(model, train)
    finally:
        store.close()


def _damage(path: str, how: str) -> None:
    data = open(path, "rb").read()
    if how == "truncate":
        data = data[: len(data) // 2]
    elif how == "zero":
        data = bytes(len(data))
    elif how == "flip":
        data = data[: len(data) // 2] + bytes([data[len(data) // 2] ^ 0x55]) + data[len(data) // 2 + 1:]
    elif how == "delete":
        os.remove(path)
        return
    with open(path, "wb") as f:
        f.write(data)


def test_intact_run_restores_newest_and_is_sealed(run_template, tmp_path):
    run = _copy(run_template, tmp_path)
    for sub in ("latest/2", "latest/4", "best/4"):
        assert (run / "checkpoints" / sub / checkpoints.INTEGRITY_FILE).is_file()
    step, model, train, data, meta = _restore_latest(run)
    assert step == 4 and data == {"iter": 4} and int(train["step"]) == 4
    np.testing.assert_array_equal(model["params"]["w"], np.full((3, 4), 4.0))


@pytest.mark.parametrize("how", ["truncate", "zero", "flip", "delete"])
def test_any_damaged_file_of_the_newest_step_falls_back(run_template, tmp_path, capsys, how):
    step_dir = run_template / "checkpoints" / "latest" / "4"
    files = sorted(os.path.relpath(os.path.join(d, n), step_dir) for d, _, names in os.walk(step_dir) for n in names)
    assert len(files) > 10
    for i, rel in enumerate(files):
        run = tmp_path / f"r{i}"
        shutil.copytree(run_template, run)
        _damage(str(run / "checkpoints" / "latest" / "4" / rel), how)
        if how == "zero" and os.path.getsize(run / "checkpoints" / "latest" / "4" / rel) == 0:
            continue  # an empty file zeroed is unchanged
        step, model, train, data, _ = _restore_latest(run)
        err = capsys.readouterr().err.strip().splitlines()
        if how == "delete" and rel == checkpoints.INTEGRITY_FILE:  # the data is intact: checked structurally
            assert step == 4 and err == [], err
            continue
        assert step == 2 and data == {"iter": 2} and int(train["step"]) == 2, rel
        np.testing.assert_array_equal(model["params"]["b"], np.arange(5.0) + 2)
        assert len(err) == 1 and err[0].startswith("warning: ") and "latest/4" in err[0], (rel, err)
        assert rel in err[0] and "using checkpoints/latest/2" in err[0], (rel, err)
        shutil.rmtree(run)


def test_unsealed_step_gets_structural_and_orbax_checks(run_template, tmp_path, capsys):
    """A step without an integrity record (a crash right after its save) is still checked."""
    for damage in ("drop_item", "empty_file", "orbax"):
        run = tmp_path / damage
        shutil.copytree(run_template, run)
        step4 = run / "checkpoints" / "latest" / "4"
        os.remove(step4 / checkpoints.INTEGRITY_FILE)
        if damage == "drop_item":
            shutil.rmtree(step4 / "train")
        elif damage == "empty_file":
            (step4 / "data" / "metadata").write_bytes(b"")
        else:  # every array data file cut short: only orbax itself notices
            for d, _, names in os.walk(step4 / "model"):
                for n in names:
                    if os.path.basename(d) == "d":  # the OCDBT data files
                        with open(os.path.join(d, n), "r+b") as f:
                            f.truncate(8)
        step, *_ = _restore_latest(run)
        err = capsys.readouterr().err.strip().splitlines()
        assert step == 2 and len(err) == 1 and "latest/4" in err[0], (damage, err)
        assert "Traceback" not in err[0]


def test_every_step_damaged_is_one_error_line(run_template, tmp_path):
    run = _copy(run_template, tmp_path)
    for sub in ("latest/2", "latest/4", "best/4"):
        _damage(str(run / "checkpoints" / sub / "model" / "_METADATA"), "flip")
    with pytest.raises(InputError) as e:
        _restore_latest(run)
    msg = str(e.value)
    assert "\n" not in msg and "no intact checkpoint" in msg and "latest/4" in msg and "1 older damaged" in msg
    store = checkpoints.RunCheckpoints(str(run), read_only=True)
    try:
        with pytest.raises(InputError, match="no intact checkpoint: checkpoints/best/4"):
            store.restore_model("best")
    finally:
        store.close()


def test_damaged_best_falls_back_to_latest(run_template, tmp_path, capsys):
    run = _copy(run_template, tmp_path)
    shutil.rmtree(run / "checkpoints" / "best" / "4" / "model")
    store = checkpoints.RunCheckpoints(str(run), read_only=True)
    try:
        step, model, meta = store.restore_model("best")
        assert step == 4 and meta == {"epoch": 0, "step": 4}  # latest/4's meta, not best's
        assert "best/4" in capsys.readouterr().err
    finally:
        store.close()
    _damage(str(run / "checkpoints" / "best" / "4" / "meta" / "metadata"), "zero")
    store = checkpoints.RunCheckpoints(str(run))
    try:
        assert store.best_meta() is None
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "new best" in err[0]
    finally:
        store.close()


def test_empty_and_broken_run_dirs(tmp_path):
    (tmp_path / "empty" / "checkpoints").mkdir(parents=True)
    store = checkpoints.RunCheckpoints(str(tmp_path / "empty"), read_only=True)
    try:
        assert store.restore_latest(*_trees(0)) is None
        with pytest.raises(InputError, match="no checkpoint yet"):
            store.restore_model()
    finally:
        store.close()
    assert os.listdir(tmp_path / "empty" / "checkpoints") == []  # read-only opens create nothing
    with pytest.raises(InputError, match="no checkpoints/ folder"):
        checkpoints.RunCheckpoints(str(tmp_path / "none"), read_only=True)
    (tmp_path / "file" / "checkpoints").mkdir(parents=True)
    (tmp_path / "file" / "checkpoints" / "latest").write_text("x")
    with pytest.raises(InputError, match="is not a folder"):
        checkpoints.RunCheckpoints(str(tmp_path / "file"))


def test_staged_config_commits_only_after_a_saved_checkpoint(tmp_path):
    run = str(tmp_path / "run")
    old = configlib.apply_overrides(experiment.stage1_base(), [])
    checkpoints.stage_config(run, old)  # a fresh run writes at once
    assert checkpoints.read_config(run).optim.lr == old.optim.lr
    new = configlib.apply_overrides(old, ["optim.lr=0.5"])
    checkpoints.stage_config(run, new)
    assert checkpoints.read_config(run).optim.lr == old.optim.lr  # not yet
    store = checkpoints.RunCheckpoints(run)
    store.close()  # a resume that failed before its first checkpoint
    assert checkpoints.read_config(run).optim.lr == old.optim.lr
    assert not os.path.exists(os.path.join(run, checkpoints.CONFIG_FILE + checkpoints.STAGED_SUFFIX))
    checkpoints.stage_config(run, new)
    store = checkpoints.RunCheckpoints(run)
    store.save_latest(1, *_trees(1), {"iter": 1}, {"step": 1})
    store.close()
    assert checkpoints.read_config(run).optim.lr == 0.5
    assert json.loads(open(os.path.join(run, "config.json")).read())["optim"]["lr"] == 0.5


def test_reading_a_model_logs_no_absl_metadata_warning(run_template, tmp_path, caplog):
    """A command that loads a checkpoint prints nothing before its own lines: the restore target
    of a step's model is read without orbax looking for (and warning about) a step's
    _CHECKPOINT_METADATA inside the item folder."""
    import logging

    run = _copy(run_template, tmp_path)
    store = checkpoints.RunCheckpoints(str(run), read_only=True)
    try:
        with caplog.at_level(logging.WARNING):
            step, variables, _ = store.restore_model("best")
    finally:
        store.close()
    assert step == 4 and np.asarray(variables["params"]["w"]).shape == (3, 4)
    noisy = [r.getMessage() for r in caplog.records if "does not exist" in r.getMessage()]
    assert not noisy, noisy
