"""The command-line tools end to end on a tiny run: evaluate, localize, and their bad input."""

from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest
import yaml

from cf2loc_jax import localize
from cf2loc_jax.core import configlib
from cf2loc_jax.evaluation import evaluate
from cf2loc_jax.localization import camera
from cf2loc_jax.localization import localize as localize_work
from cf2loc_jax.studies import diagnose
from cf2loc_jax.training import train
from cf2loc_jax.weights import checkpoints


def _main_exit(main, argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return e.value.code, err


def test_evaluate_writes_predictions_and_tables(trained_run, tiny_dataset, tmp_path, capsys):
    run, _, _ = trained_run
    evaluate.main(["--checkpoint", str(run), "--split", "test", "--out", str(tmp_path / "ev"), "--no-progress"])
    printed = capsys.readouterr().out
    assert "<= 1m" in printed and "< 1m" in printed and "Chance level" in printed
    test_scenes = yaml.safe_load((tiny_dataset / "split.yaml").read_text())["test"]
    n = sum(len(list((tiny_dataset / s / "imgs").iterdir())) for s in test_scenes)
    lines = [json.loads(l) for l in (tmp_path / "ev" / "predictions.jsonl").read_text().splitlines()]
    assert len(lines) == n
    rec = lines[0]
    assert rec["scene"] == test_scenes[0] and rec["frame"] == 0
    res = rec["resolution"]
    assert rec["pred_m"][0] == pytest.approx(rec["pred_px"][0] * res)
    err = math.hypot(rec["pred_px"][0] - rec["true_px"][0], rec["pred_px"][1] - rec["true_px"][1]) * res
    assert rec["xy_error_m"] == pytest.approx(err, rel=1e-5)
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    s1 = summary["stage1"]
    assert s1["count"] == n and 0.0 <= s1["recall_le_1m"] <= 100.0
    assert s1["recall_lt_1m"] <= s1["recall_le_1m"] and s1["best_of_16_le_1m"] >= s1["recall_le_1m"]
    assert "best_of_64_le_1m" not in s1 and "Best-of-16 particle oracle" in (tmp_path / "ev" / "results.md").read_text()
    assert 0.0 < summary["chance"]["recall_le_1m"] < 50.0
    assert (tmp_path / "ev" / "results.md").read_text().startswith("# ")


def test_localize_prints_pose_and_writes_picture(trained_run, tiny_dataset, tmp_path, capsys, monkeypatch):
    run, _, _ = trained_run
    scene = yaml.safe_load((tiny_dataset / "split.yaml").read_text())["test"][0]
    out = tmp_path / "pic.png"
    localize.main([str(tiny_dataset / scene / "imgs" / "000.png"), str(tiny_dataset / scene / "map.png"),
                   "--checkpoint", str(run), "--resolution", "0.02", "--out", str(out)])
    result = json.loads(capsys.readouterr().out)
    p = result["pose"]
    assert p["x_m"] == pytest.approx(p["x_px"] * 0.02) and 0 <= p["theta_deg"] < 360
    assert len(result["particles_px"]) == 16 and result["hypotheses"][0]["valid"]
    assert out.stat().st_size > 1000
    # The same photo on the scene's vector floorplan (scene.json) gives a pose too; without --out the
    # picture goes to the current folder, not into the dataset beside the photo.
    monkeypatch.chdir(tmp_path)
    images = sorted(os.listdir(tiny_dataset / scene / "imgs"))
    localize.main([str(tiny_dataset / scene / "imgs" / "000.png"), str(tiny_dataset / scene / "scene.json"),
                   "--checkpoint", str(run)])
    result = json.loads(capsys.readouterr().out)
    assert "pose" in result and result["picture"] == "000_localized.png" and (tmp_path / "000_localized.png").exists()
    assert sorted(os.listdir(tiny_dataset / scene / "imgs")) == images


def test_localize_a_folder_goes_on_past_a_broken_photo(trained_run, tiny_dataset, tmp_path, capsys):
    """A folder of photos on one plan: a JSON line and a picture per readable photo, each the same
    as that photo localized alone; the broken one is said in one line and counted (exit 2)."""
    run = trained_run[0]
    scene = yaml.safe_load((tiny_dataset / "split.yaml").read_text())["test"][0]
    folder = tmp_path / "photos"
    folder.mkdir()
    for name in ("000.png", "001.png"):
        shutil.copy(tiny_dataset / scene / "imgs" / name, folder / name)
    (folder / "broken.jpg").write_bytes(b"not a jpeg")
    fmap = str(tiny_dataset / scene / "map.png")
    with pytest.raises(SystemExit) as e:
        localize.main([str(folder), fmap, "--checkpoint", str(run), "--resolution", "0.02", "--out",
                       str(tmp_path / "pics"), "--hfov", "80"])
    out, err = capsys.readouterr()
    lines = [json.loads(x) for x in out.splitlines()]
    assert e.value.code == 2 and [os.path.basename(r["image"]) for r in lines] == ["000.png", "001.png"]
    assert sorted(os.listdir(tmp_path / "pics")) == ["000_localized.png", "001_localized.png"]
    errors = [x for x in err.splitlines() if "error" in x]
    assert len(errors) == 2 and "broken.jpg" in errors[0] and "1 of 3 photos" in errors[1], err
    assert all(0.0 <= r["confidence"] <= 1.0 and r["hypotheses"] and r["camera"]["converted"] for r in lines)
    alone = localize_work.localize(str(folder / "001.png"), fmap, str(run), 0.02,
                                   user=camera.UserCamera(hfov_deg=80.0))
    assert lines[1]["pose"] == alone["pose"]
    # training recorded the dataset's camera in the run
    assert json.loads((run / "camera.json").read_text())["width_px"] == 48


def test_bad_input_is_one_line_and_exit_2(trained_run, tiny_dataset, tmp_path, capsys):
    run, _, _ = trained_run
    scene = yaml.safe_load((tiny_dataset / "split.yaml").read_text())["test"][0]
    img, fmap = str(tiny_dataset / scene / "imgs" / "000.png"), str(tiny_dataset / scene / "map.png")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    blank = tmp_path / "blank.png"
    shutil.copy(fmap, blank)
    import cv2

    cv2.imwrite(str(blank), np.full((50, 60), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "black.png"), np.zeros((50, 60), np.uint8))
    cases = [
        (localize.main, [str(tmp_path / "broken.png"), fmap, "--checkpoint", str(run), "--resolution", "0.02"], "broken.png"),
        (localize.main, [img, fmap, "--checkpoint", str(run)], "--resolution"),
        (localize.main, [img, str(blank), "--checkpoint", str(run), "--resolution", "0.02"], "no walls"),
        (localize.main, [img, str(tmp_path / "black.png"), "--checkpoint", str(run), "--resolution", "0.02"], "no free space"),
        (localize.main, [img, fmap, "--checkpoint", str(tmp_path), "--resolution", "0.02"], "config.json"),
        (localize.main, [img, fmap, "--checkpoint", str(run), "--resolution", "0.02",
                         "--config.model.feature_dim=64"], "fixed by the checkpoint"),
        (evaluate.main, ["--checkpoint", str(run), "--split", "nope"], "nope"),
        (evaluate.main, ["--checkpoint", str(run), "--config.modes.methd=x"], "did you mean config.modes.method"),
        (evaluate.main, ["--checkpoint", str(run), "--coordinator", "localhost:1234"], "go together"),
        (evaluate.main, ["--method", "raymatch_oracle", "--root", str(tiny_dataset), "--multihost"], "one process"),
        (train.main, ["--config", str(tmp_path / "none.py"), "--workdir", str(tmp_path / "w")], "not found"),
        (train.main, ["--config", "configs/synthetic.py", "--workdir", str(tmp_path / "w"), "--lr=3"], "unrecognized"),
        (evaluate.main, ["--checkpoint", str(run), "--stpes", "3"], "unrecognized arguments: --stpes 3"),
        (localize.main, [img, fmap, "--checkpoint", str(run), "--resolution", "0.02", "--sed=1"], "unrecognized"),
        (diagnose.main, ["--checkpoint", str(run), "--querys", "4"], "unrecognized arguments: --querys 4"),
    ]
    for main, argv, needle in cases:
        code, err = _main_exit(main, argv, capsys)
        assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and needle in err[0], (argv, err)


def test_wrong_stage_and_mismatched_checkpoint_are_refused(trained_run, tmp_path, capsys):
    run, _, _ = trained_run
    other = tmp_path / "other"
    shutil.copytree(run, other)
    c = checkpoints.read_config(str(other))
    c.stage = 2  # a stage-1 model labelled as a refiner: it names no stage-1 run
    checkpoints.write_config(str(other), c)
    code, err = _main_exit(evaluate.main, ["--checkpoint", str(other)], capsys)
    assert code == 2 and len(err) == 1 and "refiner checkpoint without its stage-1 run" in err[0]
    c.stage = 3
    checkpoints.write_config(str(other), c)
    code, err = _main_exit(evaluate.main, ["--checkpoint", str(other)], capsys)
    assert code == 2 and "unknown model stage" in err[0]
    c.stage = 1
    c.model.feature_dim = 48
    checkpoints.write_config(str(other), configlib.apply_overrides(c, []))
    code, err = _main_exit(evaluate.main, ["--checkpoint", str(other)], capsys)
    assert code == 2 and "does not match its model config" in err[0]


def test_top_down_plans_are_flipped_for_the_model_and_back(trained_run, tiny_dataset, tmp_path):
    import cv2

    from cf2loc_jax.core import geometry

    run, _, _ = trained_run
    scene = yaml.safe_load((tiny_dataset / "split.yaml").read_text())["test"][0]
    img, fmap = str(tiny_dataset / scene / "imgs" / "001.png"), tiny_dataset / scene / "map.png"
    m = cv2.imread(str(fmap), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(tmp_path / "top_down.png"), m[::-1])  # how the floor looks from above
    a = localize_work.localize(img, str(fmap), str(run), 0.02, seed=5)
    b = localize_work.localize(img, str(tmp_path / "top_down.png"), str(run), 0.02, seed=5, map_frame="top-down")
    pa = np.array([a["pose"]["x_px"], a["pose"]["y_px"], a["pose"]["theta_rad"]])
    pb = np.array([b["pose"]["x_px"], b["pose"]["y_px"], b["pose"]["theta_rad"]])
    np.testing.assert_allclose(geometry.flip_rows_pose(pb, m.shape[0]), pa, atol=1e-3)
