"""Stage 2 end to end: training the refiner on a frozen stage-1 run, coarse-to-fine evaluate and
localize, the two crop paths agreeing, and the refiner's bad inputs."""

from __future__ import annotations

import json
import shutil

import jax
import numpy as np
import pytest
from conftest import tiny_refiner_config

from cf2loc_jax.core import sharding
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.data.pipeline import stage2_loader
from cf2loc_jax.evaluation import evaluate
from cf2loc_jax.localization import inference
from cf2loc_jax.localization import localize as localize_work
from cf2loc_jax.models import experiment
from cf2loc_jax.training import init as train_init
from cf2loc_jax.training import train
from cf2loc_jax.weights import checkpoints


def test_refiner_run_directory(trained_refiner, trained_run):
    run, _, result = trained_refiner
    assert result["step"] == 4
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in records if r["split"] == "val"]
    assert [r["step"] for r in val] == [2, 4]
    for key in ("refined_recall_le_0.5m", "candidate_recall_le_0.5m", "refined_recall_lt_0.1m", "refined_median_xy_m"):
        assert key in val[-1]
    train_recs = [r for r in records if r["split"] == "train"]
    assert all(np.isfinite(r[k]) for r in train_recs for k in ("loss", "xy_loss", "theta_loss", "heatmap_loss"))
    config = checkpoints.read_config(str(run))
    assert config.stage == 2
    # The stage-1 run is recorded relative to the refiner run, and the image pipeline is its.
    assert (run / config.stage1_run / "config.json").is_file()
    assert list(config.data.image_size) == list(trained_run[1].data.image_size)


def test_refiner_learns_a_fixed_batch(trained_run):
    """The refiner's loss falls on one batch of jittered candidates (stage 1 frozen)."""
    c = tiny_refiner_config(trained_run[0], **{"data.rot90_p": 0.0})
    c, stage1 = train_init.with_stage1(c, str(trained_run[0]))
    task = train.make_task(c, stage1)
    state, tx = train.create_state(task.model, c, jax.random.PRNGKey(0), 10)
    mesh = sharding.make_mesh(1)
    step = train.jit_update(task.loss_fn, tx, train.lr_schedule(c.optim, 10, c.train.epochs), mesh, state,
                            task.frozen)
    ds = experiment.open_split(c, "train", progress=False)
    with stage2_loader(ds, experiment.data_config(c), training=False) as loader:
        batch = sharding.put_batch(next(loader), mesh)
    state, first = step(state, batch)
    for _ in range(40):
        state, logs = step(state, batch)
    assert float(logs["loss"]) < 0.6 * float(first["loss"])
    assert float(logs["heatmap_loss"]) < float(first["heatmap_loss"])
    # The stage-1 variables were not touched (they are an input, not a trained parameter).
    again = train_init.with_stage1(c, str(trained_run[0]))[1][2]
    jax.tree.map(np.testing.assert_array_equal, task.frozen, again)


def test_evaluate_two_stage_and_coarse(trained_refiner, tmp_path):
    run = str(trained_refiner[0])
    summary = evaluate.evaluate(run, "test", str(tmp_path / "fine"), progress=False)
    assert {"stage1", "refined", "chance"} <= set(summary)
    assert summary["refined"]["count"] == summary["stage1"]["count"] > 0
    text = (tmp_path / "fine" / "results.md").read_text()
    assert "CF2Loc + refiner (fine)" in text and "CF2Loc stage 1 (coarse)" in text
    recs = [json.loads(line) for line in (tmp_path / "fine" / "predictions.jsonl").read_text().splitlines()]
    for r in recs:
        assert len(r["refined_px"]) == len(r["refined_score"]) == 1
        assert r["pred_px"] == r["refined_px"][0]  # K = 1: the refined candidate is the answer
        assert r["stage1_ms"] > 0 and r["stage2_ms"] > 0
    coarse = evaluate.evaluate(run, "test", str(tmp_path / "coarse"), progress=False, coarse=True)
    assert "refined" not in coarse
    assert coarse["stage1"]["median_xy_m"] == summary["stage1"]["median_xy_m"]  # same seeds, same stage 1


def test_localize_matches_evaluate(trained_refiner, tmp_path):
    """The one-jit query (device crops) and the evaluation (OpenCV crops) agree on a test photo."""
    run = trained_refiner[0]
    evaluate.evaluate(str(run), "test", str(tmp_path / "ev"), progress=False, max_queries=1)
    rec = json.loads((tmp_path / "ev" / "predictions.jsonl").read_text().splitlines()[0])
    ds = experiment.open_split(inference.load_run(str(run)).config, "test", progress=False)
    scene = ds.scenes[ds.locate(0)[0]]
    out = localize_work.localize(str(scene.image_paths[0]), str(scene.map_path), str(run), resolution=scene.resolution)
    assert out["stages"] == 2 and len(out["refined"]) == 1
    # localize draws query key 0, evaluate the frame's id: the same for frame 0.
    np.testing.assert_allclose([out["coarse_pose"]["x_px"], out["coarse_pose"]["y_px"]], rec["coarse_px"][:2], atol=1e-2)
    np.testing.assert_allclose([out["pose"]["x_px"], out["pose"]["y_px"]], rec["pred_px"][:2], atol=0.5)
    assert out["pose"]["x_px"] == pytest.approx(out["refined"][0]["x_px"])
    coarse = localize_work.localize(str(scene.image_paths[0]), str(scene.map_path), str(run), resolution=scene.resolution,
                               coarse=True)
    assert coarse["stages"] == 1 and "refined" not in coarse
    assert coarse["pose"] == out["coarse_pose"]


def test_refiner_without_its_stage1_is_refused(trained_refiner, tmp_path):
    moved = tmp_path / "alone"
    shutil.copytree(trained_refiner[0], moved)
    config = checkpoints.read_config(str(moved))
    with config.unlocked():
        config.stage1_run = "does/not/exist"
    checkpoints.write_config(str(moved), config)
    with pytest.raises(InputError, match="without its stage-1 run"):
        inference.load_run(str(moved))


def test_stage1_of_another_map_mode_is_refused(trained_run, tmp_path):
    c = tiny_refiner_config(trained_run[0], **{"model.map_input_mode": "semantic_onehot", "train.max_steps": 1})
    with pytest.raises(InputError, match="map input mode"):
        train.train_and_evaluate(c, str(tmp_path / "r"), progress=False)
    c = tiny_refiner_config(trained_run[0], stage1_convention="metric_cell_center_v1", **{"train.max_steps": 1})
    with pytest.raises(InputError, match="coordinate convention"):
        train.train_and_evaluate(c, str(tmp_path / "r2"), progress=False)
    c = tiny_refiner_config(trained_run[0], **{"model.crop_size_m": 500.0, "train.max_steps": 1})
    with pytest.raises(InputError, match="does not fit"):
        train.train_and_evaluate(c, str(tmp_path / "r4"), progress=False)
    c = tiny_refiner_config(tmp_path / "nothing", **{"train.max_steps": 1})
    with pytest.raises(InputError, match="stage-1 run not found"):
        train.train_and_evaluate(c, str(tmp_path / "r3"), progress=False)


def test_data_crop_fields_follow_the_model(trained_run):
    c = tiny_refiner_config(trained_run[0], **{"model.crop_size_m": 3.0})
    assert experiment.data_config(c).refiner_crop_size_m == 3.0
    c = tiny_refiner_config(trained_run[0], **{"data.refiner_crop_size_m": 7.0})
    with pytest.raises(InputError, match="set by config.model"):
        experiment.data_config(c)


def test_hard_negatives_only_in_training_and_masked(trained_run):
    """data.jitter_negative_p (ours): negatives have residual_weight 0 and a low score target;
    evaluation streams never draw them; masked samples do not move the residual losses."""
    import jax.numpy as jnp

    from cf2loc_jax.models import refiner

    c = tiny_refiner_config(trained_run[0], **{"data.jitter_negative_p": 0.5, "data.batch_size": 24})
    c, _ = train_init.with_stage1(c, str(trained_run[0]))
    ds = experiment.open_split(c, "train", progress=False)
    with stage2_loader(ds, experiment.data_config(c), training=True) as loader:
        b = next(loader)
    w = b["residual_weight"]
    assert 0 < w.sum() < len(w)
    assert np.median(b["score_target"][w == 0]) < 0.2 < np.median(b["score_target"][w == 1])
    with stage2_loader(ds, experiment.data_config(c), training=False) as loader:
        assert np.all(next(loader)["residual_weight"] == 1.0)
    rng = np.random.default_rng(0)
    out = refiner.RefinerOutput(jnp.asarray(rng.normal(size=(4, 2))), jnp.asarray(rng.normal(size=4)),
                                jnp.asarray(rng.normal(size=4)), jnp.asarray(rng.normal(size=(4, 16))))
    batch = {"target_dxy_m": jnp.asarray(rng.normal(size=(4, 2))), "target_dtheta": jnp.zeros(4),
             "score_target": jnp.full(4, 0.5), "residual_weight": jnp.array([1.0, 1.0, 0.0, 1.0])}
    a = refiner.refiner_loss_terms(out, batch, 5.0, 0.2)
    moved = dict(batch, target_dxy_m=batch["target_dxy_m"].at[2].set(9.0), target_dtheta=batch["target_dtheta"].at[2].set(2.0))
    b2 = refiner.refiner_loss_terms(out, moved, 5.0, 0.2)
    for k in ("xy_loss", "theta_loss", "heatmap_loss"):
        assert float(a[k]) == pytest.approx(float(b2[k]))
    full = refiner.refiner_loss_terms(out, dict(moved, residual_weight=jnp.ones(4)), 5.0, 0.2)
    assert float(full["xy_loss"]) > float(a["xy_loss"])


def test_refiner_run_chooses_its_candidates(trained_refiner):
    """A refiner run's ``modes`` (its candidates) apply to the stage-1 sampler it loads; the
    user's overrides win; ``--coarse`` keeps stage 1's own pick."""
    run, _, _ = trained_refiner
    mine = run.parent / "tiny_modes"  # same parent: the relative stage1_run still resolves
    shutil.copytree(run, mine)
    config = json.loads((mine / "config.json").read_text())
    config["modes"].update(method="mean_shift", k=3)
    (mine / "config.json").write_text(json.dumps(config))
    stage1_modes = inference.load_run(str(mine), coarse_only=True).config.modes
    assert (stage1_modes.method, stage1_modes.k) == ("top_k", 1)
    loaded = inference.load_run(str(mine))
    assert (loaded.config.modes.method, loaded.config.modes.k) == ("mean_shift", 3)
    loaded = inference.load_run(str(mine), ("--config.modes.k=2",))
    assert (loaded.config.modes.method, loaded.config.modes.k) == ("mean_shift", 2)


def test_shuffled_photo_control(trained_refiner, tmp_path):
    """``evaluate --shuffle-photos``: every query sees a photo of another house (a permutation
    when the houses have equal numbers of photos), with its own floorplan and truth."""
    run = str(trained_refiner[0])
    loaded = inference.load_run(run, coarse_only=True)
    ds = experiment.open_split(loaded.config, "train", progress=False)
    ids = np.arange(len(ds))
    photos = evaluate.photos_from_other_scenes(ds, ids)
    assert all(ds.locate(i)[0] != ds.locate(p)[0] for i, p in zip(ids, photos))
    assert sorted(photos.tolist()) == ids.tolist()
    # The photo loader stays aligned with the queries: the identity mapping changes nothing.
    mesh = sharding.make_mesh(1)
    same = evaluate.run_stage1(loaded.stage1, loaded.stage1_vars, loaded.config, ds, mesh, 4, 0, progress=False,
                               photos={int(i): int(i) for i in ids})
    ref = evaluate.run_stage1(loaded.stage1, loaded.stage1_vars, loaded.config, ds, mesh, 4, 0, progress=False)
    np.testing.assert_array_equal(same.particles, ref.particles)
    real = evaluate.evaluate(run, "train", str(tmp_path / "real"), progress=False)
    shuffled = evaluate.evaluate(run, "train", str(tmp_path / "shuf"), progress=False, shuffle_photos=True)
    assert shuffled["control"] == "shuffled_photos" and "control" not in real
    a, b = (evaluate_records(tmp_path / d) for d in ("real", "shuf"))
    assert [r["true_px"] for r in a] == [r["true_px"] for r in b]
    assert any(r["coarse_px"] != s["coarse_px"] for r, s in zip(a, b))  # the photo reaches stage 1
    assert "another house" in (tmp_path / "shuf" / "results.md").read_text()
    with pytest.raises(InputError, match="at least two scenes"):
        evaluate.evaluate(run, "test", str(tmp_path / "one"), progress=False, shuffle_photos=True)


def evaluate_records(out) -> list[dict]:
    return [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]
