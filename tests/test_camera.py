"""Photos from any camera (issue 30): the run's camera record, the homography to the model's
camera, the EXIF reader, the camera flags' bad values (one line, exit 2), and a walk's camera in its
sequence.json (track reads it, the flags win). No model runs here: the flags are checked before one
is loaded (the folder mode's test is in test_commands.py)."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from conftest import tiny_config
from PIL import Image

from cf2loc_jax import localize
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.data import camera as record
from cf2loc_jax.data.camera import Intrinsics, ModelCamera
from cf2loc_jax.data.layouts import read_photo
from cf2loc_jax.floorplan.plan import Floorplan
from cf2loc_jax.localization import camera
from cf2loc_jax.synthetic import render
from cf2loc_jax.weights import checkpoints

MODEL = ModelCamera(Intrinsics.from_hfov(224, 120, 80.0), True, "test")
INPUT_HW = (120, 224)


# --------------------------------------------------------------------------- the run's camera


def test_dataset_cameras_follow_the_datasets(tiny_dataset):
    """Synthetic: the renderer's camera from generator.json; S3D 80 deg square pixels; ZInD's
    official cut with its non-square pixels; an unknown layout is refused."""
    synthetic = record.dataset_camera(tiny_config(tiny_dataset))
    assert (synthetic.intrinsics.width_px, synthetic.intrinsics.height_px) == (48, 32)
    assert synthetic.intrinsics.hfov_deg == pytest.approx(render.Camera().fov_deg)
    s3d = record.dataset_camera(tiny_config("/nonexistent")).intrinsics
    assert (s3d.width_px, s3d.height_px, round(s3d.hfov_deg, 6)) == (640, 360, 80.0) and s3d.fx == s3d.fy
    c = tiny_config("/nonexistent")
    c.dataset.layout = "zind"
    z = record.dataset_camera(c).intrinsics
    assert z.fx == pytest.approx(380.77, abs=0.01) and z.fy == pytest.approx(433.35, abs=0.01)
    c.dataset.layout = "nope"
    with pytest.raises(InputError, match="nope"):
        record.dataset_camera(c)


def test_camera_record_round_trips_and_old_runs_derive_it(tiny_dataset, tmp_path):
    config = tiny_config(tiny_dataset)
    checkpoints.write_config(str(tmp_path), config)
    assert record.read_camera(str(tmp_path), config) == record.dataset_camera(config)  # no camera.json yet
    moved = ModelCamera(Intrinsics(100, 50, 60.0, 61.0, 49.0, 20.0), False, "moved")
    record.write_camera(str(tmp_path), moved)
    assert json.loads((tmp_path / record.CAMERA_FILE).read_text())["hfov_deg"] == pytest.approx(
        moved.intrinsics.hfov_deg, abs=1e-3)
    assert record.read_camera(str(tmp_path), config) == moved  # the record wins over the config
    (tmp_path / record.CAMERA_FILE).write_text("{}")
    with pytest.raises(InputError, match="camera record"):
        record.read_camera(str(tmp_path), config)


def test_convert_writes_the_dataset_camera_into_the_run(tmp_path):
    """A converted official checkpoint records its dataset's camera (ZInD's cut here)."""
    from cf2loc_jax.models import experiment
    from cf2loc_jax.weights import convert

    c = experiment.stage1_base()
    c.dataset.layout, c.dataset.root = "zind", ""
    convert.write_run_dir(str(tmp_path / "run"), c, {"params": {"w": np.zeros(2, np.float32)}}, {})
    assert record.read_camera(str(tmp_path / "run"), c) == record.dataset_camera(c)
    assert json.loads((tmp_path / "run" / record.CAMERA_FILE).read_text())["fy"] == pytest.approx(433.35, abs=0.01)


# --------------------------------------------------------------------------- the homography


def test_the_model_camera_maps_to_itself():
    k = MODEL.intrinsics
    conv = camera.conversion(k, MODEL, INPUT_HW, camera.NO_CAMERA)
    np.testing.assert_allclose(conv.homography, np.eye(3), atol=1e-12)
    assert conv.padded == 0.0 and conv.cropped == 0.0
    rgb = np.random.default_rng(0).integers(0, 256, (120, 224, 3), dtype=np.uint8)
    np.testing.assert_array_equal(camera.resample(rgb, conv), rgb)


def test_a_pitch_moves_the_horizon_row_by_f_tan_pitch():
    """A photo pitched down by p has the horizon f tan(p) rows above its centre; the conversion
    puts that row on the model's centre row (the level horizon), and the centre column stays."""
    k = Intrinsics.from_hfov(400, 300, 70.0)
    for pitch in (10.0, -10.0):
        conv = camera.conversion(k, MODEL, INPUT_HW, camera.UserCamera(pitch_deg=pitch))
        horizon = np.array([k.cx, k.cy - k.fy * math.tan(math.radians(pitch)), 1.0])
        p = conv.homography @ horizon
        kin = MODEL.intrinsics.resized(INPUT_HW[1], INPUT_HW[0])
        np.testing.assert_allclose(p[:2] / p[2], [kin.cx, kin.cy], atol=1e-9)


def test_rectifying_a_rendered_tilt_gives_the_level_photo():
    """The sign convention against the renderer: a pitched (rolled) render, converted with the same
    --pitch (--roll), matches the level render where it covers it; the opposite sign does not."""
    fp = Floorplan.from_json("examples/studio.json")
    geo = render.SceneGeometry(render.house_from_floorplan(fp))
    cam = render.Camera(120, 224, 80.0)
    pose = np.array([fp.width_px * 0.5, fp.height_px * 0.5, 0.3])
    level = render.render_view(geo, pose, cam).rgb.astype(np.float64)
    k = Intrinsics.from_hfov(224, 120, 80.0)
    for pitch, roll in ((10.0, 0.0), (0.0, 5.0)):
        tilted = render.render_view(geo, pose, cam, render.ViewConditions(pitch=math.radians(pitch),
                                                                          roll=math.radians(roll))).rgb
        errors = []
        for sign in (1.0, -1.0):
            conv = camera.conversion(k, MODEL, INPUT_HW, camera.UserCamera(pitch_deg=sign * pitch, roll_deg=sign * roll))
            fixed = camera.resample(tilted, conv).astype(np.float64)
            errors.append(np.abs(fixed - level)[conv.covered].mean())
        assert errors[0] < 6.0 < errors[1], (pitch, roll, errors)


@pytest.mark.parametrize("hfov, padded, cropped", [
    (100.0, 0.0, 1 - (math.tan(math.radians(40)) / math.tan(math.radians(50))) ** 2),
    (60.0, 1 - (math.tan(math.radians(30)) / math.tan(math.radians(40))) ** 2, 0.0),
])
def test_other_fields_of_view_crop_or_pad_by_the_tangent_ratio(hfov, padded, cropped):
    """Same aspect as the model: a wider photo loses 1 - r^2 of its area, a narrower one leaves
    1 - r^2 of the model's view padded, r = tan(model hfov / 2) / tan(photo hfov / 2) or its inverse."""
    conv = camera.conversion(Intrinsics.from_hfov(448, 240, hfov), MODEL, INPUT_HW, camera.NO_CAMERA)
    assert conv.padded == pytest.approx(padded, abs=0.02) and conv.cropped == pytest.approx(cropped, abs=0.02)
    line = conv.describe(Intrinsics.from_hfov(448, 240, hfov), "--hfov", MODEL, camera.NO_CAMERA)
    assert ("padded" in line) == (padded > 0) and ("cropped" in line) == (cropped > 0) and "\n" not in line


def test_35mm_equivalent_focal_length_is_over_the_diagonal():
    k = camera.focal35_intrinsics(4000, 3000, 26.0)  # a phone's main camera
    assert k.hfov_deg == pytest.approx(2 * math.degrees(math.atan(0.4 * math.hypot(36, 24) / 26.0)), abs=0.02)
    assert 65 < k.hfov_deg < 70


# --------------------------------------------------------------------------- EXIF


def exif_app1(order: str, orientation: int | None = None, focal_35mm: int | None = None) -> bytes:
    """An EXIF APP1 payload in byte order ``order`` ("II" little, "MM" big endian): IFD0 with the
    orientation and the Exif IFD pointer, the Exif IFD with FocalLengthIn35mmFilm."""
    e = "<" if order == "II" else ">"
    ifd0 = [(0x0112, 3, orientation)] if orientation is not None else []
    sub = [(0xA405, 3, focal_35mm)] if focal_35mm is not None else []
    ifd0_size = 2 + 12 * (len(ifd0) + 1) + 4
    entries = [*ifd0, (0x8769, 4, 8 + ifd0_size)]

    def ifd(items) -> bytes:
        out = struct.pack(e + "H", len(items))
        for tag, kind, value in items:
            out += struct.pack(e + "HHI", tag, kind, 1)
            out += struct.pack(e + "HH", value, 0) if kind == 3 else struct.pack(e + "I", value)
        return out + struct.pack(e + "I", 0)

    return b"Exif\x00\x00" + order.encode() + struct.pack(e + "HI", 42, 8) + ifd(entries) + ifd(sub)


def write_jpeg(path, rgb: np.ndarray, exif: bytes = b"") -> None:
    Image.fromarray(rgb).save(path, "JPEG", quality=100, subsampling=0, exif=exif)


# Stored pixels for each orientation: the upright picture turned the way a camera stores it.
STORED = {1: lambda a: a, 3: lambda a: np.rot90(a, 2), 6: lambda a: np.rot90(a, 1), 8: lambda a: np.rot90(a, -1)}


def _picture() -> np.ndarray:
    y, x = np.mgrid[0:48, 0:64]
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = x * 4
    rgb[..., 1] = y * 5
    rgb[:12, :20, 2] = 255  # a blue corner: top left when upright
    return rgb


@pytest.mark.parametrize("order", ["II", "MM"])
def test_exif_orientation_and_focal_length_in_both_byte_orders(order, tmp_path):
    upright = _picture().astype(np.int16)
    for orientation, store in STORED.items():
        path = tmp_path / f"o{orientation}.jpg"
        write_jpeg(path, np.ascontiguousarray(store(_picture())), exif_app1(order, orientation, 28))
        photo = read_photo(path)
        assert photo.orientation == orientation and photo.focal_35mm == 28.0 and not photo.warnings
        assert photo.rgb.shape == upright.shape
        assert np.abs(photo.rgb - upright).mean() < 2.0, orientation
        if orientation != 1:  # read as stored, it would be another picture
            assert np.abs(np.asarray(Image.open(path).convert("RGB"), np.int16)[:48, :48] - upright[:48, :48]).mean() > 20


@pytest.mark.parametrize("exif, warning", [
    (exif_app1("II", 9), "orientation 9"),
    (exif_app1("MM", 1, 5000), "5000"),
    (b"Exif\x00\x00II*\x00\x08\x00\x00\x00\x05", "unreadable EXIF"),  # IFD0 cut short
])
def test_absurd_or_broken_exif_warns_and_reads_as_stored(exif, warning, tmp_path):
    path = tmp_path / "odd.jpg"
    write_jpeg(path, _picture(), exif)
    photo = read_photo(path)
    assert photo.orientation == 1 and photo.focal_35mm is None and photo.rgb.shape == (48, 64, 3)
    assert len(photo.warnings) == 1 and warning in photo.warnings[0]


# --------------------------------------------------------------------------- bad flags


@pytest.fixture(scope="module")
def stub_run(tiny_dataset, tmp_path_factory):
    """A run directory with a config and no weights: the camera flags are refused before a model loads."""
    d = tmp_path_factory.mktemp("camera_stub")
    checkpoints.write_config(str(d / "run"), tiny_config(tiny_dataset))
    photo = d / "photo.png"
    Image.fromarray(_picture()).save(photo)
    plan = d / "plan.png"
    Image.fromarray(np.pad(np.full((60, 60), 255, np.uint8), 2)).save(plan)
    return d / "run", photo, plan


@pytest.mark.parametrize("flags, needle", [
    (["--hfov", "0"], "--hfov"), (["--hfov", "-30"], "--hfov"), (["--hfov", "180"], "--hfov"),
    (["--hfov", "nan"], "--hfov"), (["--hfov", "200"], "--hfov"),
    (["--intrinsics", "50", "50", "70", "20"], "principal point"),  # cx beyond the 64 px photo
    (["--intrinsics", "50", "50", "30", "-1"], "principal point"),
    (["--intrinsics", "0", "50", "30", "20"], "--intrinsics"), (["--intrinsics", "50", "inf", "30", "20"], "--intrinsics"),
    (["--hfov", "60", "--intrinsics", "50", "50", "30", "20"], "not allowed with"),
    (["--pitch", "95"], "--pitch"), (["--pitch", "nan"], "--pitch"), (["--roll", "200"], "--roll"),
    (["--hfov", "30", "--pitch", "40"], "cannot be rectified"),  # the horizon ahead is above the photo
])
def test_bad_camera_flags_are_one_line_exit_2(stub_run, tmp_path, flags, needle, capsys):
    run, photo, plan = stub_run
    with pytest.raises(SystemExit) as e:
        localize.main([str(photo), str(plan), "--checkpoint", str(run), "--resolution", "0.02",
                       "--out", str(tmp_path / "x.png"), *flags])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and needle in err[0], err


def test_track_takes_the_camera_flags_and_refuses_bad_ones(tmp_path, capsys):
    from cf2loc_jax import track

    with pytest.raises(SystemExit) as e:
        track.main([str(tmp_path / "walk"), "--checkpoint", str(tmp_path / "run"), "--hfov", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "--hfov" in err[0]


def test_a_photo_without_camera_facts_is_resized_with_a_warning(stub_run):
    run, photo, _ = stub_run
    from cf2loc_jax.localization.localize import PhotoConverter

    convert = PhotoConverter.for_run(str(run))
    plain = convert(str(photo))
    assert len(plain.notes) == 1 and plain.notes[0].startswith("warning: no camera information")
    assert plain.image.shape[:2] == tuple(convert.data.image_size) and plain.camera["converted"] is False
    told = PhotoConverter.for_run(str(run), user=camera.UserCamera(hfov_deg=60.0))(str(photo))
    assert told.camera["converted"] and told.camera["padded"] > 0.3 and "padded" in told.notes[0]
    assert not (told.image == plain.image).all()


def test_the_study_covers_the_issue_cameras_and_stores_its_jpeg_the_camera_way(tmp_path):
    """studies/cameras.py: its conditions, and its EXIF-rotated JPEG is read back upright."""
    from cf2loc_jax.studies import cameras as study

    names = [c.name for c in study.conditions(MODEL)]
    assert names[0] == "own camera" and len(names) == 13
    assert {c.hfov_deg for c in study.conditions(MODEL)} >= {60.0, 70.0, 90.0, 100.0}
    path = tmp_path / "stored.jpg"
    Image.fromarray(np.ascontiguousarray(study.stored_for_orientation(_picture(), study.EXIF_ROTATED))).save(
        path, "JPEG", quality=100, subsampling=0, exif=study.exif_orientation_bytes(study.EXIF_ROTATED))
    photo = read_photo(path)
    assert photo.orientation == 6 and np.abs(photo.rgb.astype(int) - _picture()).mean() < 2.0


# --------------------------------------------------------------------------- a walk's camera (sequence.json)


def _walk(root, camera_: render.Camera):
    """One three-frame walk of a small house rendered by ``camera_`` (the writer records its hfov)."""
    from cf2loc_jax.synthetic import trajectories, writer
    from cf2loc_jax.synthetic.houses import PRESETS

    spec = writer.DatasetSpec(scenes=1, views_per_scene=1, seed=4, camera=camera_, house=PRESETS["small"],
                              val_fraction=0.0, test_fraction=1.0,
                              trajectories=trajectories.TrajectoryConfig(walks=1, frames=3, splits=("test",)))
    writer.write_dataset(root, spec, progress=False)
    return root / "sequences" / writer.sequence_name(0, 0)


@pytest.fixture(scope="module")
def walk60(tmp_path_factory):
    """A walk photographed at 60 deg across (the stub run's model: 80 deg, 48 x 32)."""
    return _walk(tmp_path_factory.mktemp("walk60") / "data", render.Camera(32, 48, fov_deg=60.0))


def _first_photo(ds) -> str:
    return ds.frames.scenes[ds.sequences[0].scene_index].image_paths[0]


def test_the_synthetic_writer_records_the_walks_camera(walk60):
    meta = json.loads((walk60 / "sequence.json").read_text())
    assert meta["camera"] == {"hfov_deg": 60.0}
    from cf2loc_jax.data.sequences import open_sequences

    assert open_sequences(walk60).sequences[0].camera.hfov_deg == 60.0


def test_track_converts_by_the_walks_camera_and_the_flags_win(stub_run, walk60):
    from cf2loc_jax.data.sequences import open_sequences
    from cf2loc_jax.localization.localize import PhotoConverter
    from cf2loc_jax.tracking import track

    run = str(stub_run[0])
    ds = open_sequences(walk60)
    photo = _first_photo(ds)
    by_json = track.walk_converter(run, ds, None)(photo)
    by_flag = PhotoConverter.for_run(run, user=camera.UserCamera(hfov_deg=60.0))(photo)
    np.testing.assert_array_equal(by_json.image, by_flag.image)
    assert by_json.camera["padded"] > 0.3 and by_json.camera["hfov_deg"] == pytest.approx(60.0)
    assert len(by_json.notes) == 1 and "(sequence.json camera.hfov_deg)" in by_json.notes[0], by_json.notes
    flags = camera.check_user_camera(70.0, None, 0.0, 0.0)
    over = track.walk_converter(run, ds, flags)(photo)
    np.testing.assert_array_equal(over.image, PhotoConverter.for_run(run, user=flags)(photo).image)
    assert not np.array_equal(over.image, by_json.image)
    assert len(over.notes) == 1 and "(--hfov, not sequence.json's camera)" in over.notes[0], over.notes


@pytest.mark.parametrize("argv, flagged", [([], False), (["--pitch", "3"], True), (["--hfov", "70"], True)])
def test_track_hands_the_flags_on_only_when_given(walk60, tmp_path, monkeypatch, argv, flagged):
    from cf2loc_jax.tracking import track

    seen = []
    monkeypatch.setattr(track, "track_folder", lambda *a: seen.append(a[-1]) or [{"frame": 0}])
    track.main([str(walk60), "--checkpoint", "run", "--out", str(tmp_path / "out"), *argv])
    assert (seen[0] is not None) == flagged and (not flagged or seen[0].told == record.FLAGS)


def test_the_models_own_camera_is_the_pipelines_resize(stub_run, tmp_path):
    """A walk at the model's camera (80 deg) and another size: converted exactly as the pipeline resizes
    (what evaluate --sequences and training see), no warning; the warp would differ."""
    from cf2loc_jax.data.sequences import open_sequences
    from cf2loc_jax.data.transforms import prepare_image
    from cf2loc_jax.tracking import track

    ds = open_sequences(_walk(tmp_path / "data", render.Camera(40, 60)))
    convert = track.walk_converter(str(stub_run[0]), ds, None)
    rgb = read_photo(_first_photo(ds)).rgb
    made = convert(_first_photo(ds))
    np.testing.assert_array_equal(made.image, prepare_image(rgb, convert.data))
    assert len(made.notes) == 1 and "is the model's own camera" in made.notes[0], made.notes  # and no warning
    in_hw = tuple(convert.data.image_size)
    conv = camera.conversion(Intrinsics.from_hfov(60, 40, 80.0), convert.model_camera, in_hw, camera.NO_CAMERA)
    assert conv.resize_only and not np.array_equal(prepare_image(camera.resample(rgb, conv), convert.data), made.image)
    assert not camera.conversion(Intrinsics.from_hfov(60, 40, 80.5), convert.model_camera, in_hw,
                                 camera.NO_CAMERA).resize_only


@pytest.mark.parametrize("cam, needle", [
    ({"hfov_deg": 180}, "camera.hfov_deg must be below 180"), ({"hfov_deg": "wide"}, "camera.hfov_deg must be a number"),
    ({"hfov_deg": True}, "camera.hfov_deg must be a number"), ({"roll_deg": float("nan")}, "camera.roll_deg"),
    ({"intrinsics": [40, 40, 24]}, "camera.intrinsics must be a list of 4"),
    ({"intrinsics": [40, 40, 70, 10]}, "camera.intrinsics: the principal point"),  # cx beyond the 48 px photos
    ({"hfov_deg": 60, "intrinsics": [40, 40, 24, 16]}, "give camera.hfov_deg or camera.intrinsics"),
    ({"hfov_deg": 30, "pitch_deg": 40}, "cannot be rectified"), ({"fov": 60}, "camera has no key 'fov'"),
    ([60], "camera must be an object"),
])
def test_a_bad_walk_camera_is_one_line_exit_2(stub_run, walk60, tmp_path, capsys, cam, needle):
    import shutil

    from cf2loc_jax.tracking import track

    walk = tmp_path / walk60.name
    shutil.copytree(walk60, walk)
    meta = json.loads((walk / "sequence.json").read_text())
    (walk / "sequence.json").write_text(json.dumps({**meta, "camera": cam}))
    with pytest.raises(SystemExit) as e:
        track.main([str(walk), "--checkpoint", str(stub_run[0]), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith(f"error: {walk / 'sequence.json'}: "), err
    assert needle in err[0], err
