"""The trackers' pieces: motion, resampling, estimate and confidence of the CF2Loc particle filter;
motion, observation and estimate of the histogram filter; one whole CF2Loc frame on a tiny run."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.core import geometry
from cf2loc_jax.evaluation import raymatch
from cf2loc_jax.models.stage1 import Stage1Model
from cf2loc_jax.tracking import histogram, particle

QUIET = particle.TrackerConfig(xy_rel=0.0, xy_abs_m=0.0, theta_rel=0.0, theta_abs_deg=0.0)


def test_predict_without_noise_is_the_odometry_composed_onto_each_particle():
    rng = np.random.default_rng(0)
    p = np.concatenate([rng.uniform(0, 200, (2, 5, 2)), rng.uniform(0, 2 * np.pi, (2, 5, 1))], -1).astype(np.float32)
    odo = np.array([[10.0, -3.0, 0.2], [0.0, 5.0, -1.0]], np.float32)
    out = particle.predict(jnp.asarray(p), jnp.asarray(odo), jnp.full((2,), 0.02), jax.random.PRNGKey(0), QUIET)
    np.testing.assert_allclose(np.asarray(out), geometry.compose(p, odo[:, None]), atol=1e-4)


def test_predict_noise_grows_with_the_motion():
    cfg = particle.TrackerConfig(xy_rel=0.1, xy_abs_m=0.0, theta_rel=0.0, theta_abs_deg=0.0)
    p = jnp.zeros((1, 4000, 3))
    spread = []
    for d in (10.0, 40.0):
        out = particle.predict(p, jnp.array([[d, 0.0, 0.0]]), jnp.full((1,), 0.02), jax.random.PRNGKey(1), cfg)
        spread.append(float(jnp.std(out[0, :, 1])))
    assert spread[1] == pytest.approx(4 * spread[0], rel=0.05)
    assert spread[0] == pytest.approx(1.0, rel=0.05)  # 0.1 * 10 px


def test_systematic_resampling_draws_each_particle_in_proportion_to_its_weight():
    w = np.array([[0.5, 0.25, 0.125, 0.125, 0.0]])
    idx = np.asarray(particle.systematic_indices(jnp.log(jnp.asarray(w) + 1e-30), jax.random.PRNGKey(3), 16))
    counts = np.bincount(idx[0], minlength=5)
    np.testing.assert_array_equal(counts, [8, 4, 2, 2, 0])  # systematic: exactly n * w for these weights


def test_resample_keeps_the_heaviest_when_weights_are_even_and_redraws_when_they_collapse():
    cfg = particle.TrackerConfig(num_particles=4)
    poses = jnp.arange(6 * 3, dtype=jnp.float32).reshape(1, 6, 3)
    even = jnp.log(jnp.array([[0.2, 0.2, 0.2, 0.2, 0.1, 0.1]]))
    kept = particle.resample(poses, even, jax.random.PRNGKey(0), cfg)
    np.testing.assert_array_equal(np.sort(np.asarray(kept.particles)[0, :, 0]), [0, 3, 6, 9])
    np.testing.assert_allclose(np.exp(np.asarray(kept.log_weights)), 0.25, rtol=1e-6)
    peaked = jnp.log(jnp.array([[0.97, 0.006, 0.006, 0.006, 0.006, 0.006]]))
    drawn = particle.resample(poses, peaked, jax.random.PRNGKey(0), cfg)
    assert int(np.sum(np.asarray(drawn.particles)[0, :, 0] == 0)) >= 3  # mostly copies of the heavy one
    np.testing.assert_allclose(np.asarray(drawn.log_weights), -math.log(4), rtol=1e-6)


def test_estimate_confidence_and_modes_of_two_clusters():
    res = jnp.full((1,), 0.02)
    a = np.array([100.0, 100.0, 0.5])
    b = np.array([400.0, 100.0, 2.0])  # 6 m away
    pts = np.stack([a] * 6 + [b] * 4)[None].astype(np.float32)
    pts[0, :, :2] += np.random.default_rng(0).normal(0, 2.0, (10, 2))
    state = particle.TrackState(jnp.asarray(pts), jnp.full((1, 10), -math.log(10)))
    pose, conf, modes = particle.estimate(state, res, particle.TrackerConfig())
    assert np.linalg.norm(np.asarray(pose)[0, :2] - a[:2]) * 0.02 < 0.1
    assert float(conf[0]) == pytest.approx(0.6, abs=1e-5)
    assert int(modes[0]) == 2


def test_in_free_space_reads_the_mask_at_the_pose_pixel():
    free = np.zeros((1, 10, 20), bool)
    free[0, 2:5, 3:8] = True
    poses = jnp.array([[[4.5, 3.2, 0.0], [8.5, 3.0, 0.0], [-1.0, 3.0, 0.0], [4.0, 12.0, 0.0]]])
    np.testing.assert_array_equal(np.asarray(particle.in_free_space(jnp.asarray(free), poses)), [[True, False, False, False]])


def test_uniform_free_poses_are_drawn_in_each_maps_own_extent_whatever_the_padding():
    """A 40 x 60 px map a third free, padded into a 400 x 600 raster beside a map that fills it:
    every draw lands in its own free space (drawn over the padding, 8 tries would leave many out)."""
    free = np.zeros((2, 400, 600), bool)
    free[0, 10:30, 10:50] = True  # a third of the small map's own 40 x 60 px
    free[1] = True
    wh = jnp.array([[60.0, 40.0], [600.0, 400.0]])
    poses = particle.uniform_free_poses(jnp.asarray(free), wh, jax.random.PRNGKey(0), 256)
    assert poses.shape == (2, 256, 3)
    assert bool(np.all(particle.in_free_space(jnp.asarray(free), poses)))
    xy = np.asarray(poses[0, :, :2])
    assert xy[:, 0].min() < 15 and xy[:, 0].max() > 45 and xy[:, 1].min() < 13 and xy[:, 1].max() > 27  # all of it


def test_tracking_chunks_group_maps_of_one_size_and_pad_to_one_shape():
    from types import SimpleNamespace

    from cf2loc_jax.tracking import run

    seqs = [SimpleNamespace(frame_ids=[0] * n, resolution=0.02) for n in (5, 5, 5, 5, 3)]
    sizes = [900, 100, 400, 100, 50]
    assert list(run._chunks(seqs, 2, sizes)) == [[1, 3], [2, 0], [4]]  # by size within one walk length
    assert [len(c) for c in run._chunks(seqs[:1] * 18, 16, [0] * 18)] == [9, 9]  # even: one compiled shape
    rasters = [np.zeros((300, 100)), np.zeros((10, 513))]
    assert run.padded_shape(rasters) == (512, 768)
    stacked = run.pad_stack([np.ones((3, 2)), np.ones((1, 4))], 0.0, (4, 5))
    assert stacked.shape == (2, 4, 5) and stacked.sum() == 10
    with pytest.raises(ValueError, match="smaller"):
        run.pad_stack([np.ones((3, 2))], 0.0, (2, 2))


def _grid(rows=20, cols=30, orn=36):
    table = np.ones((1, rows, cols, orn), np.float32)
    free = np.ones((1, rows, cols), bool)
    return histogram.Grids(jnp.asarray(table), jnp.asarray(free), jnp.zeros(1), jnp.zeros(1), jnp.full((1,), 5.0))


def _delta(rows, cols, orn, r, c, o):
    b = np.zeros((1, rows, cols, orn), np.float32)
    b[0, r, c, o] = 1.0
    return jnp.asarray(b)


@pytest.mark.parametrize("o, dr, dc", [(0, 0, 3), (9, 3, 0), (18, 0, -3), (27, -3, 0)])
def test_histogram_motion_moves_each_heading_along_its_own_forward(o, dr, dc):
    """0.3 m forward at 0.1 m cells is 3 cells along the heading (0 deg = +columns, 90 deg = +rows)."""
    cfg = histogram.HistogramConfig(xy_rel=0.0, xy_abs_m=1e-4, theta_rel=0.0, theta_abs_deg=1e-3)
    grids = _grid()
    b = _delta(20, 30, 36, 8, 10, o)
    out = np.asarray(histogram.motion_update(b, jnp.array([[0.3, 0.0, 0.0]]), grids, jnp.full((1,), 0.02), cfg))
    r, c, oo = np.unravel_index(np.argmax(out[0]), out[0].shape)
    assert (r - 8, c - 10, oo) == (dr, dc, o)
    assert out.sum() == pytest.approx(1.0, rel=1e-5)


def test_histogram_motion_turns_the_headings():
    cfg = histogram.HistogramConfig(xy_rel=0.0, xy_abs_m=1e-4, theta_rel=0.0, theta_abs_deg=1e-3)
    b = _delta(20, 30, 36, 8, 10, 4)
    out = np.asarray(histogram.motion_update(b, jnp.array([[0.0, 0.0, math.radians(20.0)]]), _grid(),
                                             jnp.full((1,), 0.02), cfg))
    assert np.unravel_index(np.argmax(out[0]), out[0].shape) == (8, 10, 6)


def test_histogram_observation_with_true_rays_finds_the_pose():
    """A room's lookup table; the rays seen from one corner and heading peak the belief there."""
    cfg = histogram.HistogramConfig()
    rc = cfg.raymatch
    gray = np.full((200, 300), 255, np.uint8)
    gray[[10, 189], 10:290] = 0
    gray[10:190, [10, 289]] = 0
    gray[60:120, 150] = 0  # an asymmetric inner wall
    table = raymatch.build_table(gray, 0.02, rc)
    free = np.zeros_like(gray, bool)
    free[11:189, 11:289] = True
    grids = histogram.stack_grids([table], [free])
    r, c, o = 6, 9, 7
    rays = np.stack([table.ranges[r, c, (o + off) % rc.orientations] for off in raymatch.ray_offsets(rc)])[None]
    belief, pose, conf = histogram.filter_frame(None, None, jnp.asarray(rays, jnp.float32), grids,
                                                jnp.full((1,), 0.02), cfg)
    x, y = table.grid.corner_px(np.array(r), np.array(c))
    np.testing.assert_allclose(np.asarray(pose)[0], [x, y, o * 2 * math.pi / rc.orientations], atol=1e-3)
    assert 0.0 < float(conf[0]) <= 1.0
    assert float(jnp.sum(belief)) == pytest.approx(1.0, rel=1e-4)


def test_one_cf2loc_frame_on_a_tiny_run(trained_refiner):
    """A first frame (a cold query) and a second with odometry: normalised weights, poses in the
    map, the particle count kept, dead particles weightless."""
    from cf2loc_jax.localization.inference import SamplerConfig, load_run

    run = load_run(str(trained_refiner[0]))
    cfg = particle.TrackerConfig(num_particles=24, num_proposals=8, likelihood="elbo", elbo_timesteps=(50,))
    sampler = SamplerConfig.from_config(run.config)
    b, (h, w) = 2, run.config.data.image_size
    fh, fw = run.config.data.floorplan_size
    free = np.zeros((b, 100, 120), bool)
    free[:, 10:90, 10:110] = True
    inputs = particle.FrameInputs(jnp.zeros((b, h, w, 3)), jnp.ones((b, fh, fw, 1)), jnp.tile(jnp.array([[120.0, 100.0]]), (b, 1)),
                                  jnp.full((b,), 0.02), jnp.full((b, 100, 120, 1), 255.0), jnp.asarray(free))
    variables = {"stage1": run.stage1_vars, "refiner": run.refiner_vars}
    state, out = particle.track_frame(run.stage1, run.refiner, variables, None, None, inputs, jax.random.PRNGKey(0),
                                      sampler, cfg, 0.02)
    assert state.particles.shape == (b, 24, 3) and out.pose.shape == (b, 3)
    np.testing.assert_allclose(np.exp(np.asarray(jax.scipy.special.logsumexp(state.log_weights, -1))), 1.0, rtol=1e-5)
    state2, out2 = particle.track_frame(run.stage1, run.refiner, variables, state, jnp.array([[10.0, 0, 0.1]] * b),
                                        inputs, jax.random.PRNGKey(1), sampler, cfg, 0.02)
    alive = np.asarray(particle.in_free_space(jnp.asarray(free), state2.particles))
    w = np.exp(np.asarray(state2.log_weights))
    assert np.all(w[~alive] < 1e-6)
    assert np.all(np.isfinite(np.asarray(out2.pose))) and np.all((np.asarray(out2.confidence) >= 0) & (np.asarray(out2.confidence) <= 1 + 1e-6))
    # The photo's image grid computed once outside (shared with the depth head) gives the same frame.
    image = jnp.asarray(np.random.default_rng(0).normal(size=(b, *run.config.data.image_size, 3)).astype(np.float32))
    grid = run.stage1.apply(run.stage1_vars, image, method=Stage1Model.image_grid)
    args = (variables, state, jnp.array([[10.0, 0, 0.1]] * b))
    _, own = particle.track_frame(run.stage1, run.refiner, *args, inputs._replace(image=image), jax.random.PRNGKey(1),
                                  sampler, cfg, 0.02)
    _, shared = particle.track_frame(run.stage1, run.refiner, *args, inputs._replace(image=image, image_grid=grid),
                                     jax.random.PRNGKey(1), sampler, cfg, 0.02)
    np.testing.assert_allclose(np.asarray(shared.pose), np.asarray(own.pose), rtol=1e-5, atol=1e-4)


def test_raymatch_likelihood_at_a_corner_is_the_volumes_entry():
    rc = raymatch.RayMatchConfig()
    rng = np.random.default_rng(0)
    table = rng.uniform(0.5, 5.0, (1, 6, 7, rc.orientations)).astype(np.float32)
    grids = histogram.Grids(jnp.asarray(table), jnp.ones((1, 6, 7), bool), jnp.full((1,), 2.0), jnp.full((1,), 1.0),
                            jnp.full((1,), 5.0))
    rays = jnp.asarray(rng.uniform(0.5, 5.0, (1, rc.num_rays)), jnp.float32)
    vol = np.asarray(raymatch.loglik_volume(jnp.asarray(table[0]), rays, raymatch.ray_offsets(rc), rc.likelihood_scale))[0]
    r, c, o = 3, 4, 11
    pose = jnp.array([[[(2.0 + c) * 5.0 + 1.0, (1.0 + r) * 5.0 - 1.0, o * 2 * math.pi / rc.orientations + 0.02]]])
    ll = particle.raymatch_log_likelihood(pose, rays, grids, rc, 1.0)
    assert float(ll[0, 0]) == pytest.approx(float(vol[r, c, o]), rel=1e-5)


def _evaluate(argv):
    from cf2loc_jax import evaluate

    evaluate.main(argv)


def test_evaluate_sequences_end_to_end(walks, trained_refiner, tmp_path):
    """All three outputs, every method on every frame; the true-depth filter, which needs no
    training, finds the walks it tracks (a wrong motion or observation convention would not)."""
    import json

    out = tmp_path / "eval"
    _evaluate(["--sequences", str(walks), "--checkpoint", str(trained_refiner[0]), "--split", "test", "--out", str(out),
               "--methods", "cf2loc,histogram_raymatch_oracle", "--config.tracking.likelihood=kde",
               "--config.tracking.num_particles=16", "--config.tracking.num_proposals=8", "--no-progress"])
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["methods"]) == {"cf2loc", "histogram_raymatch_oracle"}
    assert summary["settings"]["thresholds"].keys() == {"cf2loc", "histogram_raymatch_oracle"}
    lines = (out / "tracks.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 2 * 5  # methods x the test house's walks x frames
    oracle = summary["methods"]["histogram_raymatch_oracle"]
    walked = oracle["all"]
    assert walked["sequences"] + oracle["kidnapped"].get("sequences", 0) == 2
    assert walked["curve"]["1m"][-1]["percent"] >= 50.0
    assert (out / "recall_vs_frame.png").stat().st_size > 1000
    assert "frame 1" in (out / "results.md").read_text()


def test_track_one_walk_writes_poses_and_pictures(walks, trained_refiner, tmp_path):
    import json

    from PIL import Image

    from cf2loc_jax import track

    seq = next(p for p in sorted(walks.iterdir()) if p.is_dir())
    out = tmp_path / "track"
    track.main([str(seq), "--checkpoint", str(trained_refiner[0]), "--out", str(out), "--no-progress",
                "--config.tracking.likelihood=elbo", "--config.tracking.num_particles=16",
                "--config.tracking.num_proposals=8", "--config.tracking.elbo_timesteps=[50]"])
    recs = [json.loads(x) for x in (out / "poses.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in recs] == list(range(5))
    assert all(0.0 <= r["confidence"] <= 1.0 + 1e-6 and r["num_modes"] >= 1 and "xy_error_m" in r for r in recs)
    with Image.open(out / "particles.gif") as gif:
        assert gif.n_frames == 5
    assert (out / "trajectory.png").stat().st_size > 1000


def test_tracking_bad_inputs_are_one_line(walks, trained_refiner, tmp_path, capsys):
    """A run without a depth head cannot give the ray-matching likelihood; a short odometry file."""
    import shutil

    from cf2loc_jax import track

    seq = next(p for p in sorted(walks.iterdir()) if p.is_dir())
    with pytest.raises(SystemExit) as e:
        track.main([str(seq), "--checkpoint", str(trained_refiner[0]), "--out", str(tmp_path / "a"), "--no-progress"])
    assert e.value.code == 2 and "depth head" in capsys.readouterr().err
    bad = tmp_path / "walk"
    shutil.copytree(seq, bad)
    odo = bad / "odometry.txt"
    odo.write_text("\n".join(odo.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(SystemExit) as e:
        track.main([str(bad), "--checkpoint", str(trained_refiner[0]), "--out", str(tmp_path / "b"), "--no-progress",
                    "--config.tracking.likelihood=kde"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "odometry.txt" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "b" / "poses.jsonl").exists()


def _one_line_error(capsys, main, argv) -> str:
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


@pytest.mark.parametrize("flags, needle", [
    (["--methods", ","], "--methods names no method"),
    (["--methods", "cf2loc,bogus"], "unknown method(s) bogus"),
    (["--batch-size", "0"], "--batch-size"),
    (["--batch-size", "-1"], "--batch-size"),
    (["--split", "bogus"], "bogus"),
    (["--calibrate-on", "bogus"], "bogus"),
    (["--calibrate-on", "test"], "is the split being scored"),
    (["--raymatch-cache", "A_FILE"], "--raymatch-cache exists and is a file"),
    (["--config.tracking.init_uniform=-5"], "tracking.init_uniform must be an integer >= 0"),
])
def test_evaluate_sequences_checks_its_arguments_before_any_work(walks, tmp_path, capsys, flags, needle):
    """One line, exit 2, before a checkpoint is read (the one given does not exist) or a walk tracked."""
    (tmp_path / "a_file").write_text("x")
    flags = [str(tmp_path / "a_file") if f == "A_FILE" else f for f in flags]
    err = _one_line_error(capsys, _evaluate, ["--sequences", str(walks), "--checkpoint", str(tmp_path / "no_run"),
                                              "--out", str(tmp_path / "ev"), "--no-progress", *flags])
    assert needle in err and "no_run" not in err, err
    assert not (tmp_path / "ev").exists()


def _walk_copy(walks, tmp_path, name="walk"):
    import shutil

    seq = next(p for p in sorted(walks.iterdir()) if p.is_dir())
    dst = tmp_path / name
    shutil.copytree(seq, dst)
    return dst


@pytest.mark.parametrize("summary, needle", [
    ({"settings": {"thresholds": {"cf2loc": "0.5"}}}, "got '0.5'"),
    ({"settings": {"thresholds": {"cf2loc": [0.5]}}}, "got [0.5]"),
    ({"settings": {"thresholds": {"cf2loc": True}}}, "got True"),
    ({"settings": {"thresholds": {"cf2loc": 7}}}, "got 7"),
    ({"settings": {"thresholds": {"cf2loc": -1}}}, "got -1"),
    ('{"settings": {"thresholds": {"cf2loc": NaN}}}', "got nan"),
])
def test_track_refuses_a_bad_calibration_threshold(walks, tmp_path, capsys, summary, needle):
    import json

    from cf2loc_jax import track

    cal = tmp_path / "summary.json"
    cal.write_text(summary if isinstance(summary, str) else json.dumps(summary))
    err = _one_line_error(capsys, track.main, [str(_walk_copy(walks, tmp_path)), "--checkpoint", str(tmp_path / "no_run"),
                                               "--out", str(tmp_path / "t"), "--calibration", str(cal), "--no-progress"])
    assert "summary.json" in err and "confidence in [0, 1]" in err and needle in err, err


def test_track_refuses_bad_walks_and_flags_before_loading(walks, tmp_path, capsys):
    import json

    from cf2loc_jax import track

    def run(seq, *flags):
        return _one_line_error(capsys, track.main, [str(seq), "--checkpoint", str(tmp_path / "no_run"),
                                                    "--out", str(tmp_path / "t"), "--no-progress", *flags])

    assert "not a walk folder" in run(walks)  # a root of many walks: not silently its first test walk
    walk = _walk_copy(walks, tmp_path)
    assert "--picture-px must be at most" in run(walk, "--picture-px", "40000")
    assert "tracking.init_uniform must be an integer >= 0" in run(walk, "--config.tracking.init_uniform=-5")
    assert "tracking.sigma_m must be a finite number > 0" in run(walk, "--config.tracking.sigma_m=0")
    scene = walk / "scene.json"
    scene.write_text(json.dumps({**json.loads(scene.read_text()), "symmetry": "mirror"}))
    err = run(walk)
    assert "scene.json" in err and "symmetry must be" in err
    assert not (tmp_path / "t").exists()


def test_walks_of_different_lengths_and_without_truth_evaluate(walks, trained_run, tmp_path, monkeypatch):
    """Valid input: a 3-frame walk beside 5-frame ones is scored on its own frames; a walk without
    ground truth is tracked, listed apart and left out of every recall (no NaN in tracks.jsonl).
    A rerun into the folder that is stopped while writing never leaves files of two runs."""
    import json
    import shutil

    import yaml

    from cf2loc_jax.tracking import evaluate as tev

    root = tmp_path / "seqs"
    root.mkdir()
    test = yaml.safe_load((walks / "split.yaml").read_text())["test"]
    for name in test:
        shutil.copytree(walks / name, root / name)
    short, blind = root / "short", root / "blind"
    shutil.copytree(walks / test[0], short)
    shutil.copytree(walks / test[0], blind)
    for f in sorted((short / "imgs").iterdir())[3:]:
        f.unlink()
    for name, keep in (("poses_map.txt", 3), ("depth40.txt", 3), ("semantic40.txt", 3)):
        lines = (short / name).read_text().splitlines(keepends=True)
        (short / name).write_text("".join(lines[:keep]))
    odo = (short / "odometry.txt").read_text().splitlines(keepends=True)
    (short / "odometry.txt").write_text("".join([odo[0]] + odo[1:3]))
    meta = json.loads((short / "sequence.json").read_text())
    (short / "sequence.json").write_text(json.dumps({**meta, "frames": 3, "kidnap_frame": None}))
    for f in ("poses_map.txt", "depth40.txt", "semantic40.txt", "sequence.json"):
        (blind / f).unlink()
    (root / "split.yaml").write_text(yaml.safe_dump({"test": [*test, "short", "blind"]}))
    out = tmp_path / "ev"
    args = ["--sequences", str(root), "--checkpoint", str(trained_run[0]), "--out", str(out), "--calibrate-on", "",
            "--methods", "histogram_raymatch_oracle", "--no-progress"]
    _evaluate(args)

    def reject(c):
        raise ValueError(f"not JSON: {c}")

    lines = [json.loads(x, parse_constant=reject) for x in (out / "tracks.jsonl").read_text().splitlines()]
    per_walk = {n: sum(r["sequence"] == n for r in lines) for n in [*test, "short", "blind"]}
    assert per_walk == {**{n: 5 for n in test}, "short": 3, "blind": 5}
    assert all(r["true_px"] is None for r in lines if r["sequence"] == "blind")
    summary = json.loads((out / "summary.json").read_text())
    s = summary["methods"]["histogram_raymatch_oracle"]
    assert s["without_truth"] == {"sequences": 1, "names": ["blind"]}
    scored = s["all"].get("sequences", 0) + s["kidnapped"].get("sequences", 0)
    assert scored == len(test) + 1  # the blind walk is in no group
    group = s["all"] if s["all"].get("sequences") else s["kidnapped"]
    assert [c["n"] for c in group["curve"]["1m"]][-1] < [c["n"] for c in group["curve"]["1m"]][0]  # frames 4-5: no short
    assert "without ground truth" in (out / "results.md").read_text()
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    # A rerun that fails while computing its outputs leaves the previous evaluation whole ...
    monkeypatch.setattr(tev, "results_markdown", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(SystemExit) as e:
        _evaluate(args)
    assert e.value.code == 130
    assert {p.name: p.read_bytes() for p in out.iterdir() if not p.name.endswith(".part")} == before
    monkeypatch.undo()
    # ... and one stopped while renaming has none of the old report beside its new files.
    real, calls = os.replace, []

    def replace(a, b):
        if os.path.dirname(b) == str(out) and os.path.basename(b) in tev.OUTPUTS:
            calls.append(b)
            if len(calls) == 2:  # after the new tracks.jsonl, before the new figure
                raise KeyboardInterrupt()
        real(a, b)

    monkeypatch.setattr(tev.os, "replace", replace)
    with pytest.raises(SystemExit):
        _evaluate(args)
    monkeypatch.undo()
    left = {p.name for p in out.iterdir() if not p.name.endswith(".part")}
    assert left == {"tracks.jsonl"} and (out / "tracks.jsonl").read_bytes() != b""


def test_a_root_without_val_walks_is_scored_without_a_threshold(walks, trained_run, tmp_path, capsys):
    """A user's own test set (no val split, or an empty one): scored after a one-line warning, and
    results.md and summary.json say that no threshold was fitted; a val split named on purpose
    must hold walks (one line, exit 2, before the run is read)."""
    import json
    import shutil

    import yaml

    from cf2loc_jax.tracking import evaluate as tev

    root = tmp_path / "seqs"
    root.mkdir()
    test = yaml.safe_load((walks / "split.yaml").read_text())["test"]
    for name in test:
        shutil.copytree(walks / name, root / name)
    out = tmp_path / "ev"
    for splits in ({"test": test}, {"test": test, "val": []}):
        (root / "split.yaml").write_text(yaml.safe_dump(splits))
        err = _one_line_error(capsys, _evaluate, ["--sequences", str(root), "--checkpoint", str(tmp_path / "no_run"),
                                                  "--out", str(out), "--calibrate-on", "val", "--no-progress"])
        assert "'val'" in err and "no_run" not in err, err
        assert tev.calibration_split(str(root), "test", None) is None
        warning = capsys.readouterr().err
        assert warning.startswith("warning: ") and len(warning.splitlines()) == 1 and "--calibrate-on ''" in warning
    _evaluate(["--sequences", str(root), "--checkpoint", str(trained_run[0]), "--out", str(out),
               "--methods", "histogram_raymatch_oracle", "--no-progress"])
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 1 and "scored without a confidence threshold" in warnings[0], warnings
    settings = json.loads((out / "summary.json").read_text())["settings"]
    assert settings["calibrated_on"] is None and settings["thresholds"] == {}
    assert "No confidence calibration" in (out / "results.md").read_text()
    assert tev.calibration_split(str(root), "test", "") is None and not capsys.readouterr().err  # '' silences it
