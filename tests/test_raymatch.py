"""F3Loc-style ray matching: rays from depth40, the lookup table, the matcher, the evaluate CLI."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from cf2loc_jax.evaluation import evaluate, raymatch
from cf2loc_jax.floorplan import rays
from cf2loc_jax.models import experiment
from cf2loc_jax.models.stage1 import Stage1Model
from cf2loc_jax.weights import checkpoints
from cf2loc_jax.core.errors import InputError

RES = 0.02  # m/px, the S3D layout's


def asymmetric_room() -> np.ndarray:
    """A 4 x 5 m room (1 px walls) with a partition stub and an off-centre pillar: no symmetry."""
    gray = np.full((220, 270), 255, np.uint8)
    gray[10, 10:261] = gray[210, 10:261] = 0
    gray[10:211, 10] = gray[10:211, 260] = 0
    gray[10:90, 170] = 0  # partition from the top wall
    gray[130:150, 60:85] = 0  # pillar
    return gray


def _grid_pose(grid: raymatch.Grid, row: int, col: int, orn: int) -> np.ndarray:
    x, y = grid.corner_px(row, col)
    return np.array([float(x), float(y), orn * 2 * math.pi / grid.orientations])


def _main_exit(argv, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.main(argv)
    return e.value.code, capsys.readouterr().err.strip().splitlines()


def test_rays_read_the_depth_columns_left_to_right_as_ranges():
    cfg = raymatch.RayMatchConfig()
    angles = raymatch.ray_angles(cfg)
    np.testing.assert_allclose(np.degrees(angles), [40, 30, 20, 10, 0, -10, -20, -30, -40])
    depth = np.arange(40, dtype=np.float64)[None] + 1.0  # column j holds j + 1
    r = raymatch.depth_to_rays(depth, cfg)[0]
    # The outer rays sit half a column outside the column centres: clamped to columns 0 and 39.
    assert r[0] == pytest.approx(1.0 / math.cos(math.radians(40)))
    assert r[-1] == pytest.approx(40.0 / math.cos(math.radians(40)))
    assert r[4] == pytest.approx(20.5)  # the centre ray: between columns 19 and 20, z-depth = range
    w = 19.5 - math.tan(math.radians(20)) * 40 * rays.focal_width()
    assert r[2] == pytest.approx((w + 1.0) / math.cos(math.radians(20)))
    # A layout that stores the other handedness (SemRayLoc) is flipped to ours.
    np.testing.assert_allclose(raymatch.depth_to_rays(depth[:, ::-1], cfg, ray_sign=-1)[0], r)
    # Exact z-depths from the map become exact ranges wherever a ray lands on a column centre.
    gray, pose = asymmetric_room(), np.array([[120.0, 110.0, 0.3]])
    ranges = rays.cast_rays(gray != 255, np.repeat(pose[:, :2], 9, 0), pose[0, 2] + angles, 1e4) * RES
    got = raymatch.depth_to_rays(rays.depth_columns(gray, pose, RES), cfg)[0]
    np.testing.assert_allclose(got[4], ranges[4], rtol=0.05)


def test_lookup_table_equals_a_brute_force_cast_at_sample_cells():
    gray = asymmetric_room()
    cfg = raymatch.RayMatchConfig(cast_chunk=997, max_range_m=3.0)  # several chunks; truncation bites
    table = raymatch.build_table(gray, RES, cfg)
    g = table.grid
    # The grid is the walls' bounding box rounded out to 0.1 m (5 px) cells, corners from (10, 10) px.
    assert (g.step_px, g.c0 * g.step_px, g.r0 * g.step_px) == (5.0, 10.0, 10.0)
    assert (g.rows, g.cols, g.orientations) == (41, 51, 36) and table.ranges.shape == (41, 51, 36)
    rng = np.random.default_rng(0)
    picks = np.stack([rng.integers(0, g.rows, 40), rng.integers(0, g.cols, 40), rng.integers(0, 36, 40)], -1)
    for row, col, orn in picks:
        x, y, th = _grid_pose(g, row, col, orn)
        want = min(rays.cast_rays(gray != 255, np.array([[x, y]]), np.array([th]), 1e4)[0] * RES, 3.0)
        assert table.ranges[row, col, orn] == pytest.approx(want, abs=1e-5), (row, col, orn)
    # Near the west wall, looking west (orientation 18 = 180 deg): to the wall pixel's east edge.
    assert table.ranges[5, 1, 18] == pytest.approx(0.08, abs=1e-6)  # corner x = 15 px; wall pixel 10 ends at 11
    assert table.ranges.max() == pytest.approx(3.0)


def test_matching_is_f3locs_flipped_circular_window_cost():
    """Against F3Loc's own formulation: flip the rays, pad the orientations circularly by V//2 in
    front and V - V//2 behind, window i scores orientation i."""
    rng = np.random.default_rng(1)
    cfg = raymatch.RayMatchConfig()
    table = rng.uniform(0, 8, (5, 7, 36)).astype(np.float32)
    q = rng.uniform(0, 8, (3, 9)).astype(np.float32)
    flipped = q[:, ::-1]
    pad = np.concatenate([table[..., -4:], table, table[..., :5]], -1)
    cost = np.stack([np.abs(pad[None, :, :, i:i + 9] - flipped[:, None, None]).sum(-1) for i in range(36)], -1)
    prob = np.exp(-cost / 40.0)
    best, ll = jax.device_get(raymatch.match_volume(jnp.asarray(table), jnp.asarray(q), raymatch.ray_offsets(cfg), 40.0))
    np.testing.assert_array_equal(best, prob.reshape(3, -1).argmax(-1))
    np.testing.assert_allclose(np.exp(ll), prob.reshape(3, -1).max(-1), rtol=1e-5)


@pytest.mark.parametrize("orientations", [36, 72])
def test_oracle_recovers_grid_poses_and_a_mirrored_profile_does_not(orientations):
    gray = asymmetric_room()
    cfg = raymatch.RayMatchConfig(orientations=orientations)
    table = raymatch.build_table(gray, RES, cfg)
    g = table.grid
    # Views that see a corner, the partition or the pillar: a view of one flat wall alone fits every
    # pose at that distance from any wall of that heading, for any matcher.
    cells = [(31, 24, 18), (25, 15, 35), (4, 3, 1), (37, 10, 32), (26, 33, 23), (14, 8, 5)]
    poses = np.stack([_grid_pose(g, r, c, o * orientations // 36) for r, c, o in cells])
    depth40 = rays.depth_columns(gray, poses, RES)
    exact = raymatch.depth_to_rays(depth40, cfg)
    assert np.all(np.abs(exact - exact[:, ::-1]).sum(-1) > 0.3)  # the profiles are not mirror-symmetric
    found, ll = raymatch.localize_rays(table, exact, cfg)
    bin_deg = 360.0 / orientations
    for want, got in zip(poses, found):
        assert np.all(np.abs(got[:2] - want[:2]) <= g.step_px + 1e-9), (want, got)
        dth = math.degrees(abs((got[2] - want[2] + math.pi) % (2 * math.pi) - math.pi))
        assert dth <= bin_deg + 1e-6, (want, got)
    # Handedness: the same profile mirrored (image left <-> right) matches the true pose far worse
    # and is localized elsewhere.
    mirrored, ll_m = raymatch.localize_rays(table, exact[:, ::-1], cfg)
    for want, got in zip(poses, mirrored):
        near = np.all(np.abs(got[:2] - want[:2]) <= g.step_px) and math.degrees(
            abs((got[2] - want[2] + math.pi) % (2 * math.pi) - math.pi)) <= bin_deg
        assert not near, (want, got)
    assert np.all(ll_m < ll)


def test_memory_refusal_names_the_size_and_a_step_that_fits():
    cfg = raymatch.RayMatchConfig(memory_limit_gib=1.0)
    huge = raymatch.Grid(0, 0, 20000, 30000, 5.0, 36)  # a 2 km x 3 km map at 0.1 m: never allocated
    with pytest.raises(InputError) as e:
        raymatch.check_memory(huge, cfg, "big/map.png")
    msg = str(e.value)
    assert msg.startswith("big/map.png: ") and "160.9 GiB" in msg and "\n" not in msg
    step = float(re.search(r"--grid-step (\d+\.\d+)", msg).group(1))
    scale = step / cfg.grid_step_m
    coarse = raymatch.Grid(0, 0, int(huge.rows / scale) + 1, int(huge.cols / scale) + 1, 5.0 * scale, 36)
    assert raymatch.check_memory(coarse, cfg) >= 1
    assert raymatch.check_memory(raymatch.Grid(0, 0, 100, 100, 5.0, 36), cfg) == cfg.query_chunk
    with pytest.raises(InputError, match="multiple of 36"):
        raymatch.RayMatchConfig(orientations=40)


def _untrained_run(root, path):
    """A stage-1 run directory with a depth head and freshly initialised weights (no training)."""
    from conftest import tiny_config

    c = tiny_config(root, **{"model.depth_head": True})
    model = experiment.build_model(c)
    b = experiment.example_batch(c, 1)
    init = jax.jit(functools.partial(model.init, train=False))
    variables = init(jax.random.PRNGKey(0), b["image"], b["floorplan"], jnp.zeros((1, 1, 4)),
                     jnp.zeros((1, 1), jnp.int32), b["wh"], b["resolution"])
    checkpoints.write_config(str(path), c)
    store = checkpoints.RunCheckpoints(str(path))
    store.save_best(0, {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}, {"stage": 1})
    store.wait()
    store.close()
    return path


def test_depth_from_the_photos_image_grid_is_the_depth_from_the_photo(tiny_dataset):
    """``depth_fn(from_grid=True)`` (the tracker computes the photo's features once for CF2Loc and
    the depth head) reads the same depth40 as from the photo."""
    from conftest import tiny_config

    c = tiny_config(tiny_dataset, **{"model.depth_head": True})
    model = experiment.build_model(c)
    b = experiment.example_batch(c, 2)
    variables = jax.jit(functools.partial(model.init, train=False))(
        jax.random.PRNGKey(0), b["image"], b["floorplan"], jnp.zeros((2, 1, 4)), jnp.zeros((2, 1), jnp.int32),
        b["wh"], b["resolution"])
    image = jnp.asarray(np.random.default_rng(0).normal(size=b["image"].shape).astype(np.float32))
    grid = model.apply(variables, image, method=Stage1Model.image_grid)
    depth = np.asarray(raymatch.depth_fn(model)(variables, image))
    assert depth.shape == (2, c.model.depth_columns) and np.ptp(depth) > 0
    np.testing.assert_allclose(np.asarray(raymatch.depth_fn(model, from_grid=True)(variables, grid)), depth, rtol=1e-5)


def test_oracle_cli_writes_predictions_summary_and_timings(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "oracle"
    evaluate.main(["--method", "raymatch_oracle", "--root", str(tiny_dataset), "--layout", "s3d", "--split", "test",
                   "--out", str(out), "--no-progress"])
    printed = capsys.readouterr().out
    assert "true depth40" in printed and "ms per query" in printed and "s per map" in printed
    test_scenes = yaml.safe_load((tiny_dataset / "split.yaml").read_text())["test"]
    n = sum(len(list((tiny_dataset / s / "imgs").iterdir())) for s in test_scenes)
    recs = [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]
    assert len(recs) == n and recs[0]["scene"] == test_scenes[0] and recs[0]["method"] == "raymatch_oracle"
    for r in recs:  # predictions lie on the 0.1 m x 10 deg grid, errors as metrics computes them
        assert (r["pred_px"][0] / 5.0) == pytest.approx(round(r["pred_px"][0] / 5.0), abs=1e-4)
        assert math.degrees(r["pred_px"][2]) / 10.0 == pytest.approx(round(math.degrees(r["pred_px"][2]) / 10.0), abs=1e-3)
        err = math.hypot(r["pred_px"][0] - r["true_px"][0], r["pred_px"][1] - r["true_px"][1]) * r["resolution"]
        assert r["xy_error_m"] == pytest.approx(err, rel=1e-4)
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "raymatch_oracle" and s["raymatch"]["count"] == n
    assert s["timing"]["maps"] == len(test_scenes) and s["timing"]["build_s_per_map"] > 0
    assert s["settings"]["orientations"] == 36 and 0 < s["chance"]["recall_le_1m"] < 100
    # With true rays, the oracle beats chance on the tiny test house.
    assert s["raymatch"]["recall_le_1m"] > s["chance"]["recall_le_1m"]
    # --raymatch-cache: a second evaluation reads every table and localizes the same.
    cache = tmp_path / "tables"
    for name in ("first", "second"):
        evaluate.main(["--method", "raymatch_oracle", "--root", str(tiny_dataset), "--layout", "s3d", "--split", "test",
                       "--out", str(tmp_path / name), "--no-progress", "--raymatch-cache", str(cache)])
    first, second = (json.loads((tmp_path / n / "summary.json").read_text()) for n in ("first", "second"))
    assert first["timing"]["maps_from_cache"] == 0 and second["timing"]["maps_from_cache"] == len(test_scenes)
    assert first["raymatch"] == second["raymatch"] == s["raymatch"]
    assert "read from the cache" in (tmp_path / "second" / "results.md").read_text()


def test_table_cache_returns_the_built_table_and_keys_on_the_map(tmp_path):
    gray, cfg = asymmetric_room(), raymatch.RayMatchConfig()
    grid = raymatch.table_grid(gray, RES, cfg)
    built = raymatch.cached_table(gray, RES, cfg, "room", grid, str(tmp_path))
    again = raymatch.cached_table(gray, RES, cfg, "room", grid, str(tmp_path))
    assert not built.from_cache and again.from_cache and again.build_s == built.build_s
    np.testing.assert_array_equal(again.ranges, built.ranges)
    moved = gray.copy()
    moved[130:150, 60:85], moved[130:150, 90:115] = 255, 0  # the pillar elsewhere: another table
    assert raymatch.table_key(moved, RES, cfg, grid) != raymatch.table_key(gray, RES, cfg, grid)
    assert raymatch.table_key(gray, RES, dataclasses.replace(cfg, max_range_m=5.0), grid) != \
        raymatch.table_key(gray, RES, cfg, grid)
    (path,) = tmp_path.glob("*.npz")
    path.write_bytes(b"damaged")  # rebuilt (and rewritten), not an error
    rebuilt = raymatch.cached_table(gray, RES, cfg, "room", grid, str(tmp_path))
    assert not rebuilt.from_cache
    np.testing.assert_array_equal(rebuilt.ranges, built.ranges)
    assert raymatch.cached_table(gray, RES, cfg, "room", grid, str(tmp_path)).from_cache
    whole = path.read_bytes()
    path.write_bytes(whole[:len(whole) // 2])  # a truncated archive (e.g. a half-copied cache) is rebuilt too
    assert not raymatch.cached_table(gray, RES, cfg, "room", grid, str(tmp_path)).from_cache


def test_learned_cli_uses_the_depth_head_and_refuses_runs_without_one(tiny_dataset, tmp_path, capsys):
    run = _untrained_run(tiny_dataset, tmp_path / "depth_run")
    out = tmp_path / "learned"
    evaluate.main(["--method", "raymatch", "--checkpoint", str(run), "--split", "test", "--out", str(out),
                   "--no-progress"])
    assert "from the depth head" in capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == "raymatch" and s["timing"]["depth_ms_per_query"] > 0
    # Rows follow the frames asked for, whatever order the loader yields them in.
    from cf2loc_jax.localization.inference import load_stage1

    config, model, variables, _ = load_stage1(str(run))
    ds = experiment.open_split(config, "test", False)
    all_rows, _ = raymatch.predicted_depth(str(run), config, model, variables, ds, np.arange(len(ds)), 4, False)
    some, _ = raymatch.predicted_depth(str(run), config, model, variables, ds, np.array([3, 1]), 4, False)
    np.testing.assert_allclose(some, all_rows[[3, 1]], rtol=1e-5)
    assert all_rows.shape == (len(ds), 40) and np.all(all_rows > 0)

    # A run without a depth head (what load_stage1 builds from its config) is refused, naming the run.
    from conftest import tiny_config

    plain = experiment.build_model(tiny_config(tiny_dataset))
    with pytest.raises(InputError, match="no depth head") as e:
        raymatch.require_depth_head(plain, "runs/plain")
    assert str(e.value).startswith("runs/plain: ")


def test_bad_input_is_one_line_and_exit_2(tiny_dataset, tmp_path, capsys):
    root = str(tiny_dataset)
    code, err = _main_exit(["--method", "nope", "--root", root], capsys)
    assert code == 2 and len(err) == 1 and "invalid choice: 'nope'" in err[0]
    code, err = _main_exit(["--method", "raymatch_oracle", "--root", root], capsys)
    assert code == 2 and len(err) == 1 and "needs --out" in err[0]
    code, err = _main_exit(["--method", "raymatch", "--root", root, "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and len(err) == 1 and "needs --checkpoint" in err[0]
    code, err = _main_exit(["--method", "raymatch_oracle", "--root", root, "--out", str(tmp_path / "o"),
                            "--grid-step", "0.002", "--raymatch-memory-gib", "0.05", "--no-progress"], capsys)
    assert code == 2 and len(err) == 1 and "GiB" in err[0] and "use --grid-step" in err[0] and "map.png" in err[0]
    code, err = _main_exit(["--method", "raymatch_oracle", "--root", root, "--out", str(tmp_path / "o"),
                            "--orientations", "50"], capsys)
    assert code == 2 and len(err) == 1 and "multiple of 36" in err[0]
    (tmp_path / "a_file").write_text("")
    code, err = _main_exit(["--method", "raymatch_oracle", "--root", root, "--out", str(tmp_path / "o"),
                            "--raymatch-cache", str(tmp_path / "a_file")], capsys)
    assert code == 2 and len(err) == 1 and "--raymatch-cache" in err[0] and "not a folder" in err[0]
    # A dataset without depth40: the oracle has nothing to match.
    broken = tmp_path / "no_depth"
    shutil.copytree(tiny_dataset, broken)
    scene = yaml.safe_load((broken / "split.yaml").read_text())["test"][0]
    (broken / scene / "depth40.txt").unlink()
    code, err = _main_exit(["--method", "raymatch_oracle", "--root", str(broken), "--out", str(tmp_path / "o"),
                            "--no-progress"], capsys)
    assert code == 2 and len(err) == 1 and "depth40.txt" in err[0] and "missing" in err[0]
    assert not (tmp_path / "o").exists()
