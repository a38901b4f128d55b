"""Camera walks of the synthetic world, the sequence layout, its reader and its checks."""

import dataclasses
import filecmp
import json
import math
import os
import shutil

import numpy as np
import pytest
import yaml

from cf2loc_jax.core import geometry
from cf2loc_jax.data import check as C
from cf2loc_jax.data import sequences as S
from cf2loc_jax.data.layouts import open_dataset, read_map_file
from cf2loc_jax.floorplan import plan as F
from cf2loc_jax.floorplan.geometry import polygon_mask
from cf2loc_jax.synthetic import __main__ as synth_cli
from cf2loc_jax.synthetic import houses as H
from cf2loc_jax.synthetic import render as R
from cf2loc_jax.synthetic import trajectories as T
from cf2loc_jax.synthetic import writer as W

CAMERA = R.Camera(height_px=24, width_px=40)
NO_NOISE = T.OdometryNoise(trans_rel=0.0, trans_abs_m=0.0, rot_rel=0.0, rot_per_m=0.0, rot_abs_rad=0.0)
FRAMES = 6


def _spec(**traj):
    cfg = dict(walks=2, frames=FRAMES, splits=T.SPLITS, odometry=NO_NOISE)
    cfg.update(traj)
    return W.DatasetSpec(scenes=2, views_per_scene=1, seed=5, camera=CAMERA, house=H.PRESETS["small"],
                         val_fraction=0.5, test_fraction=0.0, trajectories=T.TrajectoryConfig(**cfg))


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """Two houses (one train, one val), two noise-free walks of six frames each."""
    out = tmp_path_factory.mktemp("walks") / "ds"
    W.write_dataset(out, _spec(), progress=False)
    return out


@pytest.fixture(scope="module")
def kidnapped(tmp_path_factory):
    out = tmp_path_factory.mktemp("kidnap") / "ds"
    W.write_dataset(out, _spec(kidnap_share=1.0, walks=1), progress=False)
    return out


def _walks(root):
    seq = root / "sequences"
    return sorted(p for p in os.listdir(seq) if (seq / p).is_dir())


def _poses(folder):
    return np.loadtxt(folder / "poses_map.txt")[:, :3]


def _odometry(folder):
    return np.loadtxt(folder / "odometry.txt", comments="#").reshape(-1, 3)


def _crosses_wall(gray, a, b):
    n = int(math.ceil(float(np.hypot(*(b - a)))) * 4) + 2
    pts = a + np.linspace(0, 1, n)[:, None] * (b - a)
    return bool(np.any(gray[pts[:, 1].astype(int), pts[:, 0].astype(int)] < 128))


# --------------------------------------------------------------------------- the walks


def test_layout_split_and_sequence_json(clean):
    walks = _walks(clean)
    assert walks == ["scene_00000_t00", "scene_00000_t01", "scene_00001_t00", "scene_00001_t01"]
    splits = yaml.safe_load((clean / "sequences" / "split.yaml").read_text())
    houses = yaml.safe_load((clean / "split.yaml").read_text())
    for split, names in splits.items():
        assert all(n.rsplit("_t", 1)[0] in houses[split] for n in names)
    assert sorted(sum(splits.values(), [])) == walks
    for w in walks:
        d = clean / "sequences" / w
        meta = json.loads((d / "sequence.json").read_text())
        assert meta["scene"] == w.rsplit("_t", 1)[0] and meta["frames"] == FRAMES and meta["kidnap_frame"] is None
        assert meta["step_m"] == [0.2, 0.5] and meta["odometry_noise"]["trans_rel"] == 0.0
        assert meta["camera"] == {"hfov_deg": CAMERA.fov_deg}  # the renderer's, for track (docs/cameras.md)
        assert sorted(os.listdir(d / "imgs")) == [f"{i:03d}.png" for i in range(FRAMES)]
        for name in ("poses_map.txt", "depth40.txt", "semantic40.txt"):
            assert len((d / name).read_text().splitlines()) == FRAMES
        lines = (d / "odometry.txt").read_text().splitlines()
        assert lines[0].startswith("# dx_m dy_m dtheta_rad") and len(lines) == FRAMES
        assert filecmp.cmp(d / "map.png", clean / meta["scene"] / "map.png", shallow=False)


def test_steps_free_space_and_walls(clean):
    """Every step 0.2-0.5 m in a straight line, every frame in the rooms or door passages, clear
    of furniture, and no straight step through a wall pixel."""
    for w in _walks(clean):
        d = clean / "sequences" / w
        poses = _poses(d)
        gray = read_map_file(d / "map.png")
        house = H.House.from_dict(json.loads((d / "scene.json").read_text()))
        fp = house.floorplan
        free = F.room_free_space(fp, gray)
        furniture = polygon_mask(list(house.furniture), fp.resolution, *gray.shape)
        steps = np.hypot(*np.diff(poses[:, :2], axis=0).T) * fp.resolution
        assert np.all((steps >= 0.2 - 1e-6) & (steps <= 0.5 + 1e-6)), steps
        cols, rows = poses[:, 0].astype(int), poses[:, 1].astype(int)
        assert free[rows, cols].all() and not furniture[rows, cols].any()
        for a, b in zip(poses[:-1, :2], poses[1:, :2]):
            assert not _crosses_wall(gray, a, b)


def test_headings_follow_the_path_and_look_around():
    """Without the look-around term the camera faces where it walks; the term (same walk, same
    draws) turns the heading by a bounded, varying offset."""
    cfg = T.TrajectoryConfig(frames=24)
    still = dataclasses.replace(cfg, look_amplitude_deg=(0.0, 0.0))
    off, look, grid = [], [], []
    for i in range(4):
        space = T.WalkSpace(H.generate_house(W.scene_rng(1, i), H.PRESETS["small"]), cfg)
        a = T.sample_walk(space, still, False, np.random.default_rng(i)).poses
        b = T.sample_walk(space, cfg, False, np.random.default_rng(i)).poses
        assert np.array_equal(a[:, :2], b[:, :2])
        travel = np.arctan2(*np.diff(a[:, :2], axis=0).T[::-1])
        off.append(np.abs(geometry.angle_diff(a[:-1, 2], travel)))
        look.append(geometry.angle_diff(b[:, 2], a[:, 2]))
        grid.append(np.abs(np.mod(a[:, 2] + math.pi / 8, math.pi / 4) - math.pi / 8) < math.radians(1))
    off, look = np.concatenate(off), np.concatenate(look)
    assert np.median(off) < math.radians(10) and np.mean(off < math.radians(45)) > 0.9
    # Smoothed routes: headings are not stuck to the planner grid's 45-degree moves.
    assert np.mean(np.concatenate(grid)) < 0.4
    bound = math.radians(cfg.look_amplitude_deg[1] * cfg.look_components)
    assert np.all(np.abs(look) <= bound + 1e-9) and np.std(look) > math.radians(2)


def test_noise_free_odometry_composes_back_to_the_poses(clean):
    for w in _walks(clean):
        d = clean / "sequences" / w
        poses, odo = _poses(d), _odometry(d)
        assert odo.shape == (FRAMES - 1, 3)
        step = S.odometry_px(odo, 0.02)
        pose = poses[0]
        for k in range(FRAMES - 1):
            pose = geometry.compose(pose, step[k])
            assert np.allclose(pose[:2], poses[k + 1, :2], atol=1e-5)
            assert abs(geometry.angle_diff(pose[2], poses[k + 1, 2])) < 1e-7
        assert np.all(np.abs(odo[:, 2]) <= math.pi)


def test_odometry_noise_scales_as_configured():
    """Normalised by the configured sigmas, the errors are standard normal around the bias."""
    rng = np.random.default_rng(0)
    n = 20000
    steps = np.stack([rng.uniform(0.1, 0.5, n), rng.uniform(-0.1, 0.1, n), rng.uniform(-0.6, 0.6, n)], 1)
    noise = T.OdometryNoise(trans_rel=0.1, trans_abs_m=0.02, rot_rel=0.2, rot_per_m=0.05,
                            rot_abs_rad=math.radians(2), bias=(0.01, -0.02, 0.003))
    err = noise.apply(steps, np.random.default_rng(1)) - steps
    err[:, 2] = geometry.wrap_to_pi(err[:, 2])
    s_t, s_r = noise.sigmas(steps)
    d = np.hypot(steps[:, 0], steps[:, 1])
    assert np.allclose(s_t, 0.1 * d + 0.02) and np.allclose(s_r, 0.2 * np.abs(steps[:, 2]) + 0.05 * d + math.radians(2))
    z = (err - np.asarray(noise.bias)) / np.stack([s_t, s_t, s_r], 1)
    assert np.allclose(z.mean(0), 0.0, atol=0.03) and np.allclose(z.std(0), 1.0, atol=0.03)
    assert np.allclose(err.mean(0), noise.bias, atol=0.003)
    # Big steps get bigger errors: the proportional term is there.
    big = d > 0.4
    assert np.abs(err[big, 0]).mean() > 1.3 * np.abs(err[d < 0.15, 0]).mean()


def test_written_noisy_odometry_matches_its_sigmas(tmp_path, clean):
    """Same walks with the default noise (the noise stream is separate): the written odometry
    differs from the noise-free one by errors of the configured size."""
    out = tmp_path / "noisy"
    W.write_dataset(out, _spec(odometry=T.OdometryNoise()), progress=False)
    z = []
    for w in _walks(clean):
        exact, noisy = _odometry(clean / "sequences" / w), _odometry(out / "sequences" / w)
        assert filecmp.cmp(clean / "sequences" / w / "poses_map.txt", out / "sequences" / w / "poses_map.txt", shallow=False)
        s_t, s_r = T.OdometryNoise().sigmas(exact)
        err = noisy - exact
        err[:, 2] = geometry.wrap_to_pi(err[:, 2])
        z.append(err / np.stack([s_t, s_t, s_r], 1))
    z = np.concatenate(z)
    assert np.all(np.abs(z) < 6) and 0.3 < z.std() < 2.0


def test_kidnapped_walks_jump_to_another_room(kidnapped):
    cfg = _spec(kidnap_share=1.0).trajectories
    for w in _walks(kidnapped):
        d = kidnapped / "sequences" / w
        meta = json.loads((d / "sequence.json").read_text())
        k = meta["kidnap_frame"]
        lo, hi = cfg.kidnap_window
        assert isinstance(k, int) and round(lo * (FRAMES - 1)) <= k <= round(hi * (FRAMES - 1))
        poses, odo = _poses(d), _odometry(d)
        house = H.House.from_dict(json.loads((d / "scene.json").read_text()))
        space = T.WalkSpace(house, cfg)
        xy_m = poses[:, :2] * 0.02
        assert space.room_at(xy_m[k]) >= 0 and space.room_at(xy_m[k]) != space.room_at(xy_m[k - 1])
        # The odometry of the jump is a normal step, and it does not lead to the new pose.
        assert 0.2 - 1e-6 <= np.hypot(*odo[k - 1, :2]) <= 0.5 + 1e-6
        believed = geometry.compose(poses[k - 1], S.odometry_px(odo[k - 1], 0.02))
        assert np.hypot(*(believed[:2] - poses[k, :2])) * 0.02 > 0.5
        # Every other step composes exactly.
        for j in range(FRAMES - 1):
            if j != k - 1:
                nxt = geometry.compose(poses[j], S.odometry_px(odo[j], 0.02))
                assert np.allclose(nxt[:2], poses[j + 1, :2], atol=1e-5)
    assert S.open_sequences(kidnapped / "sequences", "val").sequences[0].kidnap_frame is not None
    assert C.check_dataset(kidnapped / "sequences", "s3d", progress=False).clean


def test_kidnap_share_is_exact_and_spread():
    cfg = T.TrajectoryConfig(kidnap_share=0.25)
    flags = [cfg.kidnapped(n) for n in range(40)]
    assert sum(flags) == 10 and all(sum(flags[i:i + 4]) == 1 for i in range(0, 40, 4))
    assert not any(T.TrajectoryConfig().kidnapped(n) for n in range(40))


def test_walks_are_deterministic_for_any_worker_count(tmp_path, clean):
    out = tmp_path / "w2"
    W.write_dataset(out, _spec(), workers=2, progress=False)
    cmp = filecmp.dircmp(clean, out)
    assert not cmp.diff_files and not cmp.left_only and not cmp.right_only
    for w in _walks(clean):
        a, b = clean / "sequences" / w, out / "sequences" / w
        names = ["imgs/" + f for f in os.listdir(a / "imgs")] + [f for f in os.listdir(a) if f != "imgs"]
        match, mismatch, errors = filecmp.cmpfiles(a, b, names, shallow=False)
        assert not mismatch and not errors


def test_views_are_unchanged_by_walks(tmp_path, clean):
    plain = tmp_path / "plain"
    spec = dataclasses.replace(_spec(), trajectories=T.TrajectoryConfig())
    W.write_dataset(plain, spec, progress=False)
    assert not (plain / "sequences").exists()
    assert "trajectories" not in json.loads((plain / "generator.json").read_text())["spec"]
    for scene in ("scene_00000", "scene_00001"):
        files = ["imgs/000.png", "poses_map.txt", "depth40.txt", "semantic40.txt", "map.png", "scene.json"]
        _, mismatch, errors = filecmp.cmpfiles(plain / scene, clean / scene, files, shallow=False)
        assert not mismatch and not errors
    assert (plain / "split.yaml").read_bytes() == (clean / "split.yaml").read_bytes()


def test_walks_in_user_floorplans(tmp_path):
    plan = tmp_path / "plan.json"
    house = H.generate_house(np.random.default_rng(2), H.PRESETS["small"])
    house.floorplan.to_json(plan)
    out = tmp_path / "user"
    rc = synth_cli.main(["--out", str(out), "--views-per-scene", "1", "--floorplan", str(plan), "--image-size", "24",
                         "40", "--val-fraction", "0", "--test-fraction", "1", "--trajectories", "1", "--frames", "4",
                         "--no-progress"])
    assert rc == 0
    ds = S.open_sequences(out / "sequences", "test")
    assert [s.name for s in ds.sequences] == ["scene_00000_t00"] and len(ds.frames) == 4
    assert C.check_dataset(out / "sequences", "s3d", progress=False).clean


# --------------------------------------------------------------------------- the reader


def test_open_sequences_round_trip(clean):
    root = clean / "sequences"
    for split in ("train", "val"):
        ds = S.open_sequences(root, split)
        names = yaml.safe_load((root / "split.yaml").read_text())[split]
        assert [s.name for s in ds.sequences] == names
        assert len(ds.frames) == FRAMES * len(names)
        for seq in ds.sequences:
            d = root / seq.name
            assert ds.frames.scenes[seq.scene_index].name == seq.name
            assert np.array_equal(seq.true_poses, np.stack([ds.frames.pose(int(i)) for i in seq.frame_ids]))
            assert np.allclose(seq.true_poses[:, :2], _poses(d)[:, :2])
            assert np.array_equal(seq.odometry, _odometry(d))
            assert seq.resolution == 0.02 and seq.kidnap_frame is None and seq.house == seq.name[:-4]
            sample = ds.frames[int(seq.frame_ids[3])]
            assert sample.scene == seq.name and sample.frame == 3 and sample.image.shape == (24, 40, 3)
        # The plain S3D reader sees the same frames.
        plain = open_dataset(root, "s3d", split)
        assert [s.name for s in plain.scenes] == names and len(plain) == len(ds.frames)
    one = S.open_sequences(root / "scene_00001_t01")
    assert [s.name for s in one.sequences] == ["scene_00001_t01"] and np.array_equal(one.sequences[0].frame_ids, np.arange(FRAMES))
    assert C.check_dataset(root, "s3d", progress=False).clean


def _copy(clean, tmp_path, name="scene_00000_t00"):
    root = tmp_path / "seqs"
    shutil.copytree(clean / "sequences", root)
    return root, root / name


def test_a_users_sequence_without_ground_truth(clean, tmp_path):
    root, d = _copy(clean, tmp_path)
    gray = read_map_file(d / "map.png")
    for f in ("poses_map.txt", "depth40.txt", "semantic40.txt", "sequence.json"):
        os.remove(d / f)
    seq = S.open_sequences(d).sequences[0]
    assert np.isnan(seq.true_poses).all() and seq.house == "" and seq.kidnap_frame is None
    assert seq.odometry.shape == (FRAMES - 1, 3)
    # A floorplan JSON instead of map.png.
    F.Floorplan.from_json(d / "scene.json").to_json(d / "floorplan.json")
    for f in ("map.png", "scene.json", "floorplan_semantic.png"):
        os.remove(d / f)
    ds = S.open_sequences(d)
    assert np.array_equal(ds.frames.maps(0, "gray"), gray) and ds.frames[2].image.shape == (24, 40, 3)
    assert C.check_dataset(root, "s3d", progress=False).clean
    assert "no ground truth" in S.describe(ds.sequences[0])


# --------------------------------------------------------------------------- bad input


def _edit_lines(path, fn):
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(fn(lines)))


BAD = {
    "short odometry": (lambda d: _edit_lines(d / "odometry.txt", lambda ls: ls[:-1]), "odometry.txt", "4 odometry steps for 6 frames"),
    "long odometry": (lambda d: _edit_lines(d / "odometry.txt", lambda ls: ls + ["0.3 0 0\n"]), "odometry.txt", "6 odometry steps"),
    "NaN odometry": (lambda d: _edit_lines(d / "odometry.txt", lambda ls: ls[:2] + ["0.3 nan 0\n"] + ls[3:]), "odometry.txt", "line 3"),
    "unparsable odometry": (lambda d: _edit_lines(d / "odometry.txt", lambda ls: ls[:4] + ["0.3 zero 0\n"] + ls[5:]), "odometry.txt", "line 5"),
    "two-column odometry": (lambda d: _edit_lines(d / "odometry.txt", lambda ls: ls[:1] + ["0.3 0\n"] + ls[2:]), "odometry.txt", "line 2"),
    "no odometry": (lambda d: os.remove(d / "odometry.txt") or (d / "odometry.txt").mkdir(), "odometry.txt", "odometry"),
    "no map": (lambda d: os.remove(d / "map.png"), "map.png", "map file missing"),
    "pose off the map": (lambda d: _edit_lines(d / "poses_map.txt", lambda ls: ls[:2] + ["99999 10 0 0 0\n"] + ls[3:]), "poses_map.txt", "line 3"),
    "bad kidnap frame": (lambda d: (d / "sequence.json").write_text(json.dumps({"kidnap_frame": 9})), "sequence.json", "kidnap_frame"),
    "camera hfov 0": (lambda d: _edit_json(d / "sequence.json", camera={"hfov_deg": 0}), "sequence.json", "camera.hfov_deg must be positive"),
    "camera hfov a string": (lambda d: _edit_json(d / "sequence.json", camera={"hfov_deg": "80"}), "sequence.json", "camera.hfov_deg must be a number"),
    "camera pitch 90": (lambda d: _edit_json(d / "sequence.json", camera={"hfov_deg": 80, "pitch_deg": 90}), "sequence.json", "camera.pitch_deg"),
    "camera intrinsics short": (lambda d: _edit_json(d / "sequence.json", camera={"intrinsics": [20, 20]}), "sequence.json", "camera.intrinsics"),
    "symmetry a string": (lambda d: _edit_json(d / "scene.json", symmetry="mirror"), "scene.json", "symmetry must be"),
    "symmetry a list": (lambda d: _edit_json(d / "scene.json", symmetry=["rot180"]), "scene.json", "symmetry must be"),
    "scene.json not JSON": (lambda d: (d / "scene.json").write_text("{"), "scene.json", "not valid JSON"),
}


def _edit_json(path, **changes):
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_sequences_are_one_line_exit_2(clean, tmp_path, capsys, case):
    break_it, needle_file, needle = BAD[case]
    root, d = _copy(clean, tmp_path)
    break_it(d)
    for target in (root, d):  # a root with a split.yaml, and the folder itself
        with pytest.raises(SystemExit) as e:
            S.main([str(target), "--split", "train"])
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and err[0].startswith("error: "), err
        assert needle_file in err[0] and needle in err[0], err[0]
    # data.check finds it too.
    report = C.check_dataset(root, "s3d", progress=False)
    assert any(needle_file in p.path for _, p in report.rows), report.table()


def test_bad_photo_names_the_frame(clean, tmp_path, capsys):
    root, d = _copy(clean, tmp_path)
    good = (d / "imgs" / "004.png").read_bytes()
    (d / "imgs" / "004.png").write_bytes(good[: len(good) // 3])
    with pytest.raises(SystemExit) as e:
        S.main([str(root), "--split", "train"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "004.png" in err[0] and "frame 4" in err[0]
    report = C.check_dataset(root, "s3d", progress=False)
    assert [p.path for _, p in report.rows] == [str(d / "imgs" / "004.png")]


def test_no_floorplan_at_all(clean, tmp_path, capsys):
    root, d = _copy(clean, tmp_path)
    for f in ("map.png", "poses_map.txt", "scene.json"):
        os.remove(d / f)
    with pytest.raises(SystemExit) as e:
        S.main([str(d)])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "no floorplan" in err[0] and str(d) in err[0]


def test_check_finds_frames_off_the_free_space_and_steps_through_walls(clean, tmp_path):
    root, d = _copy(clean, tmp_path)
    gray = read_map_file(d / "map.png")
    house = H.House.from_dict(json.loads((d / "scene.json").read_text()))
    fp = house.floorplan
    free = F.room_free_space(fp, gray)
    poses = _poses(d)
    # A white pixel outside the free space (the margin around the house) for frame 2 ...
    rows, cols = np.nonzero((gray == 255) & ~free)
    outside = (cols[0] + 0.5, rows[0] + 0.5)
    # ... and frame 4 moved 0.3 m beyond the wall nearest to frame 3, so the step 3 -> 4 crosses it.
    wr, wc = np.nonzero(gray < 128)
    k = int(np.argmin(np.hypot(wc - poses[3, 0], wr - poses[3, 1])))
    wall = np.array([wc[k] + 0.5, wr[k] + 0.5])
    across = wall + 15 * (wall - poses[3, :2]) / np.hypot(*(wall - poses[3, :2]))
    moved = {2: outside, 4: tuple(across)}
    _edit_lines(d / "poses_map.txt", lambda ls: [f"{moved[i][0]} {moved[i][1]} 0 0 0\n" if i in moved else line
                                                for i, line in enumerate(ls)])
    report = C.check_dataset(root, "s3d", progress=False)
    found = {(p.line, p.message.split(" (")[0]) for _, p in report.rows if p.path.endswith("poses_map.txt")}
    assert (3, "frame 2") in found, found
    assert any("step from frame 3 to frame 4 crosses a wall" in p.message for _, p in report.rows), report.table()
    assert not report.clean


@pytest.mark.parametrize("args, message", [
    (["--frames", "1"], "--frames"),
    (["--step-m", "0.5", "0.2"], "--step-m"),
    (["--kidnap-share", "1.5"], "--kidnap-share"),
    (["--trajectory-splits", "val,holdout"], "--trajectory-splits"),
    (["--trajectories", "-1"], "--trajectories"),
    (["--odometry-translation-noise", "-0.1", "0"], "trans_rel"),
    (["--odometry-rotation-noise", "0", "0", "nan"], "rot_abs_rad"),
    (["--trajectory-splits", "train", "--val-fraction", "0.5", "--test-fraction", "0.5"], "hold no scene"),
])
def test_cli_bad_walk_settings(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        synth_cli.main(["--out", str(tmp_path / "x"), "--scenes", "3", "--views-per-scene", "1",
                        "--trajectories", "1", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "x").exists()


def test_check_flags_an_odometry_step_longer_than_the_floorplan(clean, tmp_path):
    """A 1e6 m step: data.check names the step (with or without the truth); reading the walk still works."""
    root, d = _copy(clean, tmp_path)
    _edit_lines(d / "odometry.txt", lambda ls: [ls[0]] + ["1000000 0 0\n" if i == 2 else line
                                                          for i, line in enumerate(ls[1:])])
    report = C.check_dataset(root, "s3d", progress=False)
    found = [p.message for _, p in report.rows if p.path.endswith("odometry.txt")]
    assert len(found) == 1 and "step 2 (frame 2 to 3) moves 1e+06 m" in found[0], report.table()
    for f in ("poses_map.txt", "depth40.txt", "semantic40.txt"):
        os.remove(d / f)
    report = C.check_dataset(root, "s3d", progress=False)
    assert any("moves 1e+06 m" in p.message for _, p in report.rows), report.table()
    clean_report = C.check_dataset(clean / "sequences", "s3d", progress=False)
    assert not any("moves" in p.message for _, p in clean_report.rows)


def test_a_rerun_removes_the_temporary_folder_of_a_killed_build(tmp_path):
    """A build killed with SIGKILL leaves ``.OUT.tmp-PID-*``; the next build of OUT removes it (its
    process is gone) and keeps a running build's own."""
    import subprocess
    import sys

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".out.tmp-{dead.pid}-abcd"
    (stale / "sequences").mkdir(parents=True)
    running = tmp_path / f".out.tmp-{os.getpid()}-efgh"
    running.mkdir()
    other = tmp_path / ".other.tmp-1-x"  # another output's: not ours to remove
    other.mkdir()
    spec = dataclasses.replace(_spec(), scenes=1, val_fraction=0.0, trajectories=T.TrajectoryConfig())
    W.write_dataset(tmp_path / "out", spec, progress=False)
    assert not stale.exists() and running.exists() and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([running.name, other.name, "out"])
