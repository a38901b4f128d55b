"""Input pipeline: batch shapes, normalisation, rot90 augmentation consistency, stage-2 jitter and
targets, deterministic shuffles, resumable iterator state (with and without worker processes)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import chex
import numpy as np
import pytest
from PIL import Image

from cf2loc_jax.floorplan import plan as F
from cf2loc_jax.core import geometry as G
from cf2loc_jax.data import open_dataset
from cf2loc_jax.data import transforms as T
from cf2loc_jax.data.config import IMAGENET_MEAN, IMAGENET_STD, DataConfig
from cf2loc_jax.data.pipeline import BatchLoader, batch_spec, stage1_loader, stage2_loader
from cf2loc_jax.core.errors import InputError
from test_data_layouts import demo_scene, write_demo_dataset

SMALL = dict(image_size=(24, 40), floorplan_size=(32, 48), refiner_crop_out_size=32, batch_size=4, num_workers=0)
N_SCENES, N_FRAMES = 3, 6


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    scenes = {f"scene_{i:05d}": demo_scene(N_FRAMES, seed=10 + i) for i in range(N_SCENES)}
    names = list(scenes)
    return write_demo_dataset(tmp_path_factory.mktemp("s3d"), "s3d", scenes, {"train": names[:2], "val": names[2:]})


@pytest.fixture(scope="module")
def train(root):
    return open_dataset(root, "s3d", "train")


@pytest.fixture(scope="module")
def val(root):
    return open_dataset(root, "s3d", "val")


def take(loader: BatchLoader, n: int) -> list[dict]:
    with loader:
        return [next(loader) for _ in range(n)]


def assert_batches_equal(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# --------------------------------------------------------------------------- shapes, values


@pytest.mark.parametrize("stage, rep, pad", [(1, "gray", 0), (1, "onehot", 14), (2, "gray", 0), (2, "onehot", 0)])
def test_batch_shapes_and_dtypes(train, stage, rep, pad):
    cfg = DataConfig(**SMALL, pad_to_multiple=pad, floorplan_representation=rep, refiner_representation=rep)
    (batch,) = take(BatchLoader(train, cfg, stage), 1)
    spec = batch_spec(cfg, stage, 40)
    assert set(batch) == set(spec)
    for key, (shape, dtype) in spec.items():
        chex.assert_shape(batch[key], (4, *shape))
        chex.assert_type(batch[key], dtype)
    assert batch["image"].shape[1:3] == ((28, 42) if pad else (24, 40))
    maps = batch["floorplan" if stage == 1 else "local_map"]
    assert maps.shape[-1] == (1 if rep == "gray" else 5)
    if rep == "onehot":
        np.testing.assert_array_equal(maps.sum(-1), 1.0)
    else:
        assert 0.0 <= maps.min() and maps.max() <= 1.0 and maps.min() < 0.95  # 1-px walls, faint once shrunk
    if pad:
        assert (batch["image"][:, 24:] == 0).all() and (batch["image"][:, :, 40:] == 0).all()


def test_normalisation_is_official_imagenet(val):
    assert IMAGENET_MEAN == (0.485, 0.456, 0.406) and IMAGENET_STD == (0.229, 0.224, 0.225)
    px = np.array([[[0, 128, 255]]], np.uint8)
    out = T.normalize_image(px, IMAGENET_MEAN, IMAGENET_STD)
    np.testing.assert_allclose(out[0, 0], [-0.485 / 0.229, (128 / 255 - 0.456) / 0.224, (1 - 0.406) / 0.225], rtol=1e-6)
    (batch,) = take(stage1_loader(val, DataConfig(**SMALL)), 1)  # evaluation: frame 0 first
    raw = val.read_image(0).astype(np.float64) / 255.0
    np.testing.assert_allclose(batch["image"][0], (raw - IMAGENET_MEAN) / IMAGENET_STD, atol=1e-5)


def test_images_of_another_size_are_resized(train):
    (batch,) = take(stage1_loader(train, DataConfig(**{**SMALL, "image_size": (36, 60)})), 1)
    assert batch["image"].shape == (4, 36, 60, 3)


def test_floorplan_input_is_the_official_recipe(train):
    """gray: PIL (default = bicubic) resize of the RGB-converted map, ToTensor, channel mean;
    onehot: labels resized nearest (``disco_dataset._load_floorplan``)."""
    gray = train.maps(0, "file")
    official = np.asarray(Image.fromarray(gray).convert("RGB").resize((48, 32))).astype(np.float32) / 255.0
    np.testing.assert_allclose(T.floorplan_input(gray, (32, 48), "gray")[..., 0], official.mean(-1), atol=1e-6)
    sem = train.maps(0, "semantic")
    off_rgb = np.asarray(Image.fromarray(sem).resize((48, 32))).astype(np.float32) / 255.0
    np.testing.assert_allclose(T.floorplan_input(sem, (32, 48), "gray")[..., 0], off_rgb.mean(-1), atol=1e-6)
    labels = F.semantic_labels(sem)
    near = np.asarray(Image.fromarray(labels).resize((48, 32), Image.Resampling.NEAREST))
    np.testing.assert_array_equal(T.floorplan_input(labels, (32, 48), "onehot").argmax(-1), near)


# --------------------------------------------------------------------------- augmentation


@pytest.mark.parametrize("k", [1, 2, 3])
def test_rot90_keeps_each_pose_on_the_same_map_content(train, k):
    """The crop around a pose, oriented by its heading, is the same before and after the joint
    map-pose rotation (so the image still matches the map), and so is the pixel under it."""
    gray = train.maps(0, "file")
    labels = train.maps(0, "labels")
    for pose in train.scenes[0].poses:
        rot, rpose = T._rotated(gray, pose, k)
        a = F.crop_oriented(gray, pose, 0.02, out_size=64)
        b = F.crop_oriented(rot, rpose, 0.02, out_size=64)
        np.testing.assert_allclose(a.astype(float), b.astype(float), atol=1.0)
        rl, rp = T._rotated(labels, pose, k)
        r, c = np.rint(pose[1]).astype(int), np.rint(pose[0]).astype(int)
        assert labels[r, c] == rl[np.rint(rp[1]).astype(int), np.rint(rp[0]).astype(int)]


def test_training_samples_rotate_map_and_pose_together(train):
    cfg = DataConfig(**{**SMALL, "floorplan_size": (32, 32), "batch_size": 12})
    (batch,) = take(stage1_loader(train, cfg), 1)
    ks = batch["rot_k"]
    assert set(ks) > {0} and (ks == 0).any(), ks  # p = 0.5 over k in {1, 2, 3}
    plain = T.floorplan_input(train.maps(0, "file"), (32, 32), "gray")
    w, h = train.scenes[0].map_wh
    for i in np.nonzero(batch["frame_id"] < N_FRAMES)[0]:  # frames of scene 0
        k = int(ks[i])
        np.testing.assert_allclose(batch["floorplan"][i], np.rot90(plain, k), atol=2.5 / 255)  # PIL rounds to uint8 after each 1-D pass
        expect = G.rot90_pose(train.pose(int(batch["frame_id"][i])), np.array([w, h], float), k)
        np.testing.assert_allclose(batch["pose"][i], expect, atol=1e-4)
        np.testing.assert_array_equal(batch["wh"][i], [w, h] if k % 2 == 0 else [h, w])


def test_evaluation_stream_is_one_ordered_pass_without_augmentation(val):
    loader = stage1_loader(val, DataConfig(**SMALL))
    assert not loader.training and loader.steps_per_epoch == 2
    batches = list(loader)
    loader.close()
    assert [len(b["frame_id"]) for b in batches] == [4, 2]
    np.testing.assert_array_equal(np.concatenate([b["frame_id"] for b in batches]), np.arange(N_FRAMES))
    assert all((b["rot_k"] == 0).all() for b in batches)


# --------------------------------------------------------------------------- stage 2


def test_stage2_targets_undo_the_jitter(train):
    cfg = DataConfig(**{**SMALL, "batch_size": 12})
    (b,) = take(stage2_loader(train, cfg), 1)
    res = b["resolution"][:, None]
    residual = np.concatenate([b["target_dxy_m"] / res, b["target_dtheta"][:, None]], 1)
    back = G.compose(b["candidate"].astype(np.float64), residual.astype(np.float64))
    np.testing.assert_allclose(back[:, :2], b["pose"][:, :2], atol=1e-3)
    np.testing.assert_allclose(np.abs(G.angle_diff(back[:, 2], b["pose"][:, 2].astype(np.float64))), 0, atol=1e-5)
    dist = np.linalg.norm(b["target_dxy_m"], axis=1)
    assert dist.max() <= 1.5 + 1e-4 and np.abs(b["target_dtheta"]).max() <= math.radians(45) + 1e-6
    score = np.exp(-0.5 * (dist / 0.5) ** 2 - 0.5 * (b["target_dtheta"] / math.radians(20)) ** 2)
    np.testing.assert_allclose(b["score_target"], score, rtol=1e-4)


def test_stage2_crop_is_the_official_crop_at_the_candidate(val):
    (b,) = take(stage2_loader(val, DataConfig(**SMALL)), 1)
    for i in range(4):
        crop = F.crop_oriented(val.maps(0, "file"), b["candidate"][i], 0.02, 5.0, 32)
        np.testing.assert_allclose(b["local_map"][i, ..., 0], crop / 255.0, atol=1e-6)


def test_jitter_mixture_components():
    rng = np.random.default_rng(0)
    pose, wh = np.array([5000.0, 5000.0, 1.0]), (10000, 10000)

    def draw(weights, n=4000):
        cfg = DataConfig(jitter_weights=weights)
        c = np.stack([T.sample_candidate(pose, wh, 0.01, rng, cfg) for _ in range(n)])
        return (c[:, :2] - pose[:2]) * 0.01, G.angle_diff(c[:, 2], pose[2])

    d, th = draw((1.0, 0.0, 0.0))  # N(0.3 m, 10 deg)
    np.testing.assert_allclose(d.std(0), 0.3, rtol=0.06)
    np.testing.assert_allclose(th.std(), math.radians(10), rtol=0.06)
    d, th = draw((0.0, 0.0, 1.0))  # uniform in the 1.5 m disc and +-45 deg
    r = np.linalg.norm(d, axis=1)
    assert r.max() <= 1.5 + 1e-9 and abs((r < 0.75).mean() - 0.25) < 0.03  # uniform in area
    assert np.abs(th).max() <= math.radians(45) and abs(np.abs(th).mean() - math.radians(22.5)) < 0.02
    d, th = draw((0.5, 0.3, 0.2))
    assert np.linalg.norm(d, axis=1).max() <= 1.5 + 1e-9 and np.abs(th).max() <= math.radians(45) + 1e-12


def test_stage2_evaluation_candidates_are_fixed_by_the_eval_seed(val):
    a = take(stage2_loader(val, DataConfig(**SMALL)), 1)[0]["candidate"]
    b = take(stage2_loader(val, DataConfig(**SMALL)), 1)[0]["candidate"]
    c = take(stage2_loader(val, DataConfig(**SMALL, refiner_eval_seed=7)), 1)[0]["candidate"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_stage2_evaluation_candidate_of_a_frame_is_the_same_in_any_subset(train):
    """Keyed by frame id, not stream position: a process's share of a split (or a validation
    subset) sees the candidates the whole split sees, and its rows only depend on the frame."""
    (whole,) = take(stage2_loader(train, DataConfig(**{**SMALL, "batch_size": len(train)}), training=False), 1)
    frames = np.array([9, 2, 5])
    (part,) = take(stage2_loader(train, DataConfig(**{**SMALL, "batch_size": 3}), training=False, frames=frames), 1)
    np.testing.assert_array_equal(part["frame_id"], frames)
    for key in ("candidate", "local_map", "target_dxy_m", "score_target"):
        np.testing.assert_array_equal(part[key], whole[key][frames], err_msg=key)
    assert len(np.unique(whole["candidate"][:, 0])) == len(train)  # each frame its own draw


# --------------------------------------------------------------------------- order and state


def _epoch_orders(ds, seed, epochs=2):
    cfg = DataConfig(**{**SMALL, "batch_size": 3, "seed": seed})
    ids = np.concatenate([b["frame_id"] for b in take(stage1_loader(ds, cfg), epochs * len(ds) // 3)])
    return ids.reshape(epochs, len(ds))


def test_shuffles_differ_across_epochs_and_agree_across_runs(train):
    first = _epoch_orders(train, seed=5)
    for order in first:
        assert sorted(order) == list(range(len(train)))  # each epoch sees every frame once
    assert not np.array_equal(first[0], first[1])
    np.testing.assert_array_equal(first, _epoch_orders(train, seed=5))
    assert not np.array_equal(first, _epoch_orders(train, seed=6))


@pytest.mark.parametrize("stage", [1, 2])
def test_resumed_iterator_continues_with_the_identical_next_batch(train, stage):
    cfg = DataConfig(**SMALL)
    loader = BatchLoader(train, cfg, stage)
    with loader:
        for _ in range(4):  # crosses the first epoch boundary (12 frames, batch 4)
            next(loader)
        state = json.loads(json.dumps(loader.get_state()))
        expected = [next(loader) for _ in range(2)]
    assert state["next_batch"] == 4 and state["epoch"] == 1
    resumed = BatchLoader(train, cfg, stage, state=state)
    got = take(resumed, 2)
    for e, g in zip(expected, got):
        assert_batches_equal(e, g)
    assert resumed.get_state()["next_batch"] == 6


def test_worker_processes_give_the_same_stream_and_resume(train):
    """Two worker processes produce the single-process stream, and a single-process loader
    resumes a two-worker one (the state does not depend on the worker count)."""
    cfg0 = DataConfig(**SMALL)
    reference = take(stage1_loader(train, cfg0), 5)
    cfg2 = DataConfig(**{**SMALL, "num_workers": 2})
    with stage1_loader(train, cfg2) as loader:
        got = [next(loader) for _ in range(3)]
        state = loader.get_state()
    for e, g in zip(reference, got):
        assert_batches_equal(e, g)
    for e, g in zip(reference[3:], take(stage1_loader(train, cfg0, state=state), 2)):
        assert_batches_equal(e, g)


def test_worker_errors_reach_the_caller_as_one_line_input_error(tmp_path):
    root = write_demo_dataset(tmp_path, "s3d", {"scene_00000": demo_scene(4, seed=3)}, {"train": ["scene_00000"]})
    (root / "scene_00000" / "imgs" / "002.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    ds = open_dataset(root, "s3d", "train")
    cfg = DataConfig(**{**SMALL, "num_workers": 1, "batch_size": 4})
    with pytest.raises(InputError, match=r"imgs/002.png: cannot decode image"):
        take(stage1_loader(ds, cfg), 1)


# --------------------------------------------------------------------------- bad input


def test_bad_config_and_state(train, tmp_path):
    with pytest.raises(InputError, match=r"data.rot90_p must lie in \[0, 1\]"):
        DataConfig(rot90_p=1.5)
    with pytest.raises(InputError, match="data.jitter_weights must be >= 0 and sum to 1"):
        DataConfig(jitter_weights=(0.5, 0.3, 0.3))
    with pytest.raises(InputError, match="unknown data config keys: image_szie"):
        DataConfig.from_mapping({"image_szie": [1, 2]})
    assert DataConfig.from_mapping({"image_size": [36, 64]}).image_size == (36, 64)
    state = stage1_loader(train, DataConfig(**SMALL)).get_state()
    with pytest.raises(InputError, match="different data stream .*seed: saved 42, now 1"):
        stage1_loader(train, DataConfig(**{**SMALL, "seed": 1}), state=state)
    with pytest.raises(InputError, match="not a cf2loc-data-iterator v1 state"):
        stage1_loader(train, DataConfig(**SMALL), state={"next_batch": 3})
    gib = write_demo_dataset(tmp_path, "gibson", {"scene_0": demo_scene(4)}, {"train": ["scene_0"]})
    with pytest.raises(InputError, match="onehot representation needs a semantic map"):
        take(stage1_loader(open_dataset(gib, "gibson"), DataConfig(**SMALL, floorplan_representation="onehot")), 1)


def test_loaders_and_check_import_no_jax():
    code = ("import sys, cf2loc_jax.data.check, cf2loc_jax.data.transforms, cf2loc_jax.data.writer; "
            "sys.exit(int('jax' in sys.modules))")
    repo = Path(__file__).resolve().parents[1]
    assert subprocess.run([sys.executable, "-c", code], cwd=repo, timeout=60).returncode == 0


def test_frames_restrict_the_stream_to_a_subset(tiny_dataset):
    from cf2loc_jax.models import experiment
    from conftest import tiny_config

    c = tiny_config(tiny_dataset, **{"dataset.val_subset_fraction": 0.5})
    ds = experiment.open_split(c, "train", progress=False)
    frames = experiment.validation_frames(c, ds)
    assert len(frames) == round(len(ds) * 0.5) and np.all(np.diff(frames) > 0)
    np.testing.assert_array_equal(experiment.validation_frames(c, ds), frames)  # fixed by the seed
    with stage1_loader(ds, experiment.data_config(c), training=False, frames=frames) as loader:
        got = np.concatenate([b["frame_id"] for b in loader])
    np.testing.assert_array_equal(got, frames)
    full = tiny_config(tiny_dataset)
    assert experiment.validation_frames(full, ds) is None
