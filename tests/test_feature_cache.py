"""The feature cache of the frozen image path: the store, exact equivalence of the cached training
steps and runs (stage 1 with a frozen ViT, the refiner), and the refusals."""

from __future__ import annotations

import errno
import json
import os

import jax
import numpy as np
import pytest

from cf2loc_jax.core.errors import InputError
from cf2loc_jax.data import feature_cache
from cf2loc_jax.data.feature_cache import FeatureStore, StoreWriter
from cf2loc_jax.data.pipeline import stage1_loader, stage2_loader
from cf2loc_jax.models import experiment
from cf2loc_jax.training import cache, train
from cf2loc_jax.training import init as train_init
from cf2loc_jax.weights import checkpoints
from conftest import softmax_invariant, tiny_config, tiny_refiner_config

FP = {"kind": "test", "weights_sha256": "abc"}


def frozen_config(root, **overrides):
    """The tiny stage-1 config with the official frozen ViT (one narrow block)."""
    return tiny_config(root, **{"model.image_backbone": "dinov2_vits14", "model.freeze_image_backbone": True,
                                "model.vit.depth": 1, "model.vit.embed_dim": 24, "model.vit.num_heads": 2,
                                **overrides})


def _store(tmp_path, n=10, shard=4, dtype="float32", shape=(2, 3)):
    feats = np.random.default_rng(0).normal(size=(n, *shape)).astype(np.float32)
    w = StoreWriter(str(tmp_path / "c"), FP, shape, dtype, shard)
    for s in w.begin("train", n, "frames"):
        w.write_shard("train", s, feats[s * shard:(s + 1) * shard])
    return str(tmp_path / "c"), feats


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_store_reads_back_every_frame(tmp_path, dtype):
    root, feats = _store(tmp_path, dtype=dtype)
    store = FeatureStore.open(root)
    store.require(dict(FP))
    split = store.split("train", 10, "frames")
    got = np.stack([split[i] for i in range(10)])
    if dtype == "float32":
        np.testing.assert_array_equal(got, feats)
    else:  # bf16 keeps 8 bits of mantissa
        np.testing.assert_allclose(got, feats, rtol=2 ** -8, atol=0)
        assert not np.array_equal(got, feats)
    assert len(store.manifest["splits"]["train"]["shards"]) == 3
    assert store.verify() == []
    with pytest.raises(InputError, match="frame 10 is not in"):
        split[10]


def test_store_refuses_what_it_was_not_built_for(tmp_path):
    root, _ = _store(tmp_path)
    store = FeatureStore.open(root)
    with pytest.raises(InputError, match="weights_sha256: cache 'abc', now 'xyz'"):
        store.require({**FP, "weights_sha256": "xyz"})
    with pytest.raises(InputError, match="has 10 frames, the dataset 11"):
        store.split("train", 11)
    with pytest.raises(InputError, match="built from other frames"):
        store.split("train", 10, "other")
    with pytest.raises(InputError, match="no val split"):
        store.split("val")
    with pytest.raises(InputError, match="holds a feature cache of something else"):
        StoreWriter(root, {**FP, "kind": "x"}, (2, 3), "float32", 4)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "f.txt").write_text("x")
    with pytest.raises(InputError, match="non-empty folder that is not a feature cache"):
        StoreWriter(str(tmp_path / "other"), FP, (2, 3), "float32", 4)
    with pytest.raises(InputError, match="no cache.json"):
        FeatureStore.open(str(tmp_path / "other"))


def test_truncated_shard_and_missing_fingerprint_are_errors(tmp_path):
    root, _ = _store(tmp_path)
    shard = os.path.join(root, "train", feature_cache.shard_name(1))
    with open(shard, "rb+") as f:
        f.truncate(os.path.getsize(shard) - 10)
    with pytest.raises(InputError, match="truncated or changed cache shard"):
        FeatureStore.open(root)
    manifest = os.path.join(root, feature_cache.MANIFEST)
    m = json.load(open(manifest))
    m["fingerprint"] = {}
    json.dump(m, open(manifest, "w"))
    with pytest.raises(InputError, match="no fingerprint"):
        FeatureStore.open(root)


def test_a_full_disk_keeps_the_finished_shards_and_the_build_resumes(tmp_path, monkeypatch):
    from array_record.python import array_record_module

    feats = np.arange(10 * 6, dtype=np.float32).reshape(10, 2, 3)
    w = StoreWriter(str(tmp_path / "c"), FP, (2, 3), "float32", 4)
    assert w.begin("train", 10, "frames") == [0, 1, 2]
    w.write_shard("train", 0, feats[:4])
    real = array_record_module.ArrayRecordWriter

    class Full:
        def __init__(self, *a):
            self._w = real(*a)

        def write(self, _):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(array_record_module, "ArrayRecordWriter", Full)
    with pytest.raises(InputError, match="No space left on device.*rerun the build to resume"):
        w.write_shard("train", 1, feats[4:8])
    monkeypatch.setattr(array_record_module, "ArrayRecordWriter", real)
    assert sorted(os.listdir(tmp_path / "c" / "train")) == [feature_cache.shard_name(0)]  # no half shard
    with pytest.raises(InputError, match="incomplete"):
        FeatureStore.open(str(tmp_path / "c"))
    w2 = StoreWriter(str(tmp_path / "c"), FP, (2, 3), "float32", 4)
    todo = w2.begin("train", 10, "frames")
    assert todo == [1, 2]
    for s in todo:
        w2.write_shard("train", s, feats[s * 4:(s + 1) * 4])
    split = FeatureStore.open(str(tmp_path / "c")).split("train", 10)
    np.testing.assert_array_equal(np.stack([split[i] for i in range(10)]), feats)


def test_a_rerun_rewrites_a_lost_shard_and_shapes_are_checked(tmp_path):
    root, feats = _store(tmp_path)
    os.remove(os.path.join(root, "train", feature_cache.shard_name(1)))
    with pytest.raises(InputError, match="missing cache shard"):
        FeatureStore.open(root)
    w = StoreWriter(root, FP, (2, 3), "float32", 4)
    assert w.begin("train", 10, "frames") == [1, 2]  # shard 1 is gone: it and those after it are redone
    with pytest.raises(ValueError, match=r"needs features of shape \(4, 2, 3\)"):
        w.write_shard("train", 1, feats[4:7])
    for s in (1, 2):
        w.write_shard("train", s, feats[s * 4:(s + 1) * 4])
    split = FeatureStore.open(root).split("train", 10)
    np.testing.assert_array_equal(np.stack([split[i] for i in range(10)]), feats)


def _grads(loss_fn, state, batch, frozen=None):
    key = jax.random.PRNGKey(7)
    (loss, (_, stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"], state["batch_stats"],
                                                                          batch, key, frozen)
    return loss, grads, stats


def _assert_trees_close(a, b, rtol=1e-5, atol=1e-6):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    checked = 0
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol,
                                   err_msg=jax.tree_util.keystr(path))
        checked += 1
    assert checked > 10


def _assert_runs_agree(cached, plain, initial, rel: float = 0.01):
    """Per parameter tensor: ``|(cached - initial) - (plain - initial)| <= rel |plain - initial|``
    without the softmax-invariant elements (conftest). A wrong feature differs by about the whole
    update; elementwise, a gradient that is itself near its rounding is magnified by AdamW."""
    assert jax.tree.structure(cached) == jax.tree.structure(plain) == jax.tree.structure(initial)
    checked = 0
    for (path, c), p, i in zip(jax.tree_util.tree_flatten_with_path(cached)[0], jax.tree.leaves(plain),
                               jax.tree.leaves(initial)):
        name = jax.tree_util.keystr(path)
        c, p, i = (np.asarray(v, np.float64).reshape(-1) for v in (c, p, i))
        keep = ~softmax_invariant(name, c.size)
        if not keep.any():
            continue
        moved = np.linalg.norm((p - i)[keep])
        if moved == 0:  # frozen (the backbone): must stay exactly
            np.testing.assert_array_equal(c, p, err_msg=name)
            continue
        assert np.linalg.norm((c - p)[keep]) <= rel * moved, name
        checked += 1
    assert checked > 10


def test_cached_stage1_step_equals_the_uncached_one(tiny_dataset):
    c = frozen_config(tiny_dataset)
    model = experiment.build_model(c)
    variables, _ = train_init.initial_variables(model, c, jax.random.PRNGKey(c.seed))
    ds = experiment.open_split(c, "train", progress=False)
    with stage1_loader(ds, experiment.data_config(c), training=True) as loader:
        batch = next(loader)
    path = cache.frozen_path(c, variables=variables)
    grid = np.asarray(path.fn(batch["image"]))
    assert grid.shape == (4, *path.shape) == (4, 2, 6, 24)
    cached = {k: v for k, v in batch.items() if k != "image"} | {feature_cache.FIELDS[1]: grid}
    loss_fn = train.stage1_loss_fn(model, c)
    loss, grads, stats = _grads(loss_fn, variables, batch)
    loss_c, grads_c, stats_c = _grads(loss_fn, variables, cached)
    np.testing.assert_allclose(float(loss_c), float(loss), rtol=1e-6)
    trained = {k: v for k, v in grads["image_encoder"].items() if k != "backbone"}
    assert float(np.abs(np.asarray(jax.tree.leaves(trained)[0])).max()) > 0  # the check has teeth
    _assert_trees_close({**grads_c, "image_encoder": {k: v for k, v in grads_c["image_encoder"].items()
                                                      if k != "backbone"}},
                        {**grads, "image_encoder": trained})
    _assert_trees_close(stats_c, stats)


def test_cached_refiner_step_equals_the_uncached_one(trained_run):
    c, stage1 = train_init.with_stage1(tiny_refiner_config(trained_run[0]), str(trained_run[0]))
    task = train.make_task(c, stage1)
    variables, _ = train_init.initial_variables(task.model, c, jax.random.PRNGKey(c.seed))
    ds = experiment.open_split(c, "train", progress=False)
    with stage2_loader(ds, experiment.data_config(c), training=True) as loader:
        batch = next(loader)
    path = cache.frozen_path(c, stage1)
    cached = {k: v for k, v in batch.items() if k != "image"} | {feature_cache.FIELDS[2]: np.asarray(path.fn(batch["image"]))}
    loss, grads, stats = _grads(task.loss_fn, variables, batch, task.frozen)
    loss_c, grads_c, stats_c = _grads(task.loss_fn, variables, cached, task.frozen)
    np.testing.assert_allclose(float(loss_c), float(loss), rtol=1e-6)
    _assert_trees_close(grads_c, grads)
    _assert_trees_close(stats_c, stats)


def _config_file(tmp_path, call: str) -> str:
    """A config file whose ``get_config()`` returns ``call`` of this module's (or conftest's) helpers."""
    path = tmp_path / "config.py"
    path.write_text(f"import sys\nsys.path.insert(0, {os.path.dirname(__file__)!r})\n"
                    "from test_feature_cache import frozen_config, tiny_refiner_config\n\n\n"
                    f"def get_config():\n    return {call}\n")
    return str(path)


def _final_params(run):
    _, variables, _ = checkpoints.RunCheckpoints(str(run)).restore_model("latest")
    return variables["params"]


def test_a_cached_run_ends_where_the_uncached_one_does(tiny_dataset, tmp_path, capsys):
    steps = {"train.max_steps": 3, "train.eval_every_steps": 3, "train.checkpoint_every_steps": 3}
    plain = train.train_and_evaluate(frozen_config(tiny_dataset, **steps), str(tmp_path / "plain"), progress=False)
    capsys.readouterr()
    cache.main(["build", "--config", _config_file(tmp_path, f"frozen_config({str(tiny_dataset)!r})"),
                "--out", str(tmp_path / "cache"), "--no-progress", "--batch-size", "3", "--shard-size", "5"])
    report = json.loads(capsys.readouterr().out)
    ds = experiment.open_split(frozen_config(tiny_dataset), "train", progress=False)
    assert report["written"] == {"train": len(ds)} and report["bytes_per_photo"] > 2 * 6 * 24 * 4
    c = frozen_config(tiny_dataset, **steps, **{"data.feature_cache": str(tmp_path / "cache")})
    cached = train.train_and_evaluate(c, str(tmp_path / "cached"), progress=False)
    assert cached["step"] == plain["step"] == 3
    c0 = frozen_config(tiny_dataset)
    initial, _ = train_init.initial_variables(experiment.build_model(c0), c0, jax.random.PRNGKey(c0.seed))
    _assert_runs_agree(_final_params(tmp_path / "cached"), _final_params(tmp_path / "plain"), initial["params"])
    # Another seed draws other backbone weights: the cache is refused before the first step.
    other = frozen_config(tiny_dataset, **steps, **{"data.feature_cache": str(tmp_path / "cache"), "seed": 5})
    with pytest.raises(InputError, match="built for something else .*weights_sha256"):
        train.train_and_evaluate(other, str(tmp_path / "other"), progress=False)
    assert not list((tmp_path / "other").glob("checkpoints/*/[0-9]*"))  # no step was saved


def _features(root, split="train"):
    s = FeatureStore.open(str(root)).split(split)
    return np.stack([s[i] for i in range(len(s))])


def test_a_refiner_cache_from_the_stage1_cache_is_the_one_from_the_photos(tiny_dataset, trained_run, tmp_path,
                                                                          capsys):
    """``cache build --from``: the refiner's tokens from the stage-1 run's cached image grid equal
    those computed from the photos (same fingerprint: training accepts either); a stage-1 run whose
    photo path is trained has no such cache (one line)."""
    steps = {"train.max_steps": 1, "train.eval_every_steps": 1, "train.checkpoint_every_steps": 1}
    run = tmp_path / "frozen"
    train.train_and_evaluate(frozen_config(tiny_dataset, **steps), str(run), progress=False)
    cache.main(["build", "--config", _config_file(tmp_path, f"frozen_config({str(tiny_dataset)!r})"),
                "--out", str(tmp_path / "grid"), "--no-progress"])
    refiner = _config_file(tmp_path, f"tiny_refiner_config({str(run)!r})")
    cache.main(["build", "--config", refiner, "--out", str(tmp_path / "photos"), "--no-progress"])
    cache.main(["build", "--config", refiner, "--out", str(tmp_path / "from"), "--no-progress",
                "--from", str(tmp_path / "grid")])
    assert FeatureStore.open(str(tmp_path / "from")).fingerprint == FeatureStore.open(str(tmp_path / "photos")).fingerprint
    got, want = _features(tmp_path / "from"), _features(tmp_path / "photos")
    assert got.shape == want.shape and float(np.abs(want).max()) > 0
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    cnn_refiner = tmp_path / "cnn"
    cnn_refiner.mkdir()
    err = _cli_error(capsys, cache.main, ["build", "--config", _config_file(cnn_refiner, f"tiny_refiner_config({str(trained_run[0])!r})"),
                                          "--out", str(tmp_path / "x"), "--from", str(tmp_path / "grid")])
    assert "frozen image backbone" in err and not (tmp_path / "x").exists()


def test_a_config_that_trains_the_photo_path_is_refused(tiny_dataset, tmp_path):
    c = tiny_config(tiny_dataset, **{"data.feature_cache": str(tmp_path / "x"), "train.max_steps": 1})
    with pytest.raises(InputError, match="freeze_image_backbone is False"):
        train.train_and_evaluate(c, str(tmp_path / "run"), progress=False)


def test_refiner_cache_cli_build_check_and_train(trained_run, trained_refiner, tmp_path, capsys):
    out = str(tmp_path / "cache")
    capsys.readouterr()
    cache.main(["build", "--config", _config_file(tmp_path, f"tiny_refiner_config({str(trained_run[0])!r})"),
                "--out", out, "--no-progress", "--split", "train,val"])
    report = json.loads(capsys.readouterr().out)
    assert set(report["written"]) == {"train", "val"}
    cache.main(["check", out])
    assert json.loads(capsys.readouterr().out)["ok"]
    c = tiny_refiner_config(trained_run[0], **{"train.max_steps": 4, "train.eval_every_steps": 2,
                                                "data.feature_cache": out})
    train.train_and_evaluate(c, str(tmp_path / "cached"), progress=False)
    c, _ = train_init.with_stage1(c, str(tmp_path / "cached"))
    initial, _ = train_init.initial_variables(experiment.build_model(c), c, jax.random.PRNGKey(c.seed))
    _assert_runs_agree(_final_params(tmp_path / "cached"), _final_params(trained_refiner[0]), initial["params"])
    shard = os.path.join(out, "val", feature_cache.shard_name(0))
    with open(shard, "rb+") as f:
        f.seek(100)
        f.write(b"\x00" * 8 if f.read(8) != b"\x00" * 8 else b"\x01" * 8)
    with pytest.raises(SystemExit) as e:
        cache.main(["check", out])
    err = capsys.readouterr().err  # the record read at opening may already find it (riegeli's hash)
    assert e.value.code == 2 and shard in err and ("sha256 differs" in err or "unreadable cache shard" in err)


def _cli_error(capsys, main, argv) -> str:
    """``main(argv)`` exits 2 with one ``error:`` line; returns it."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert "Traceback" not in err
    return err


def _edit_manifest(root, edit) -> None:
    path = os.path.join(root, feature_cache.MANIFEST)
    m = json.load(open(path))
    edit(m)
    json.dump(m, open(path, "w"))


@pytest.mark.parametrize("edit, needle", [
    (lambda m: m["splits"]["train"].pop("shards"), "no list of shards"),
    (lambda m: m.update(splits=[1, 2]), "bad splits"),
    (lambda m: m["splits"].update(train=7), "not an object"),
    (lambda m: m["splits"]["train"].update(num_frames="10"), "num_frames must be"),
    (lambda m: m["splits"]["train"].update(shard_size=0), "shard_size must be"),
    (lambda m: m["splits"]["train"]["shards"].__setitem__(1, "x"), "shard 1 must be an entry"),
    (lambda m: m["splits"]["train"]["shards"][0].pop("sha256"), "needs bytes"),
    (lambda m: m["splits"]["train"]["shards"].pop(), "marked complete with 2 of 3"),
    (lambda m: m.update(shape=[3, 3]), "the manifest does not describe these features"),
    (lambda m: m.update(shape=[6]), None),  # same record size: accepted (the loader reads 6 values)
    (lambda m: m.update(shape=[2, "3"]), "bad dtype or shape"),
])
def test_cache_check_refuses_odd_manifests_in_one_line(tmp_path, capsys, edit, needle):
    root, _ = _store(tmp_path)
    _edit_manifest(root, edit)
    if needle is None:
        cache.main(["check", root])
        assert json.loads(capsys.readouterr().out)["ok"]
        return
    err = _cli_error(capsys, cache.main, ["check", root])
    assert needle in err and feature_cache.MANIFEST in err or "array_record" in err, err


def _fake_train_cache(tiny_dataset, tmp_path, shape=(2, 6, 24)):
    """A cache of random features with the tiny train split's frames (what the loader checks)."""
    ds = experiment.open_split(frozen_config(tiny_dataset), "train", progress=False)
    feats = np.random.default_rng(1).normal(size=(len(ds), *shape)).astype(np.float32)
    out = str(tmp_path / "fake_cache")
    w = StoreWriter(out, FP, shape, "float32", 3)
    for s in w.begin("train", len(ds), feature_cache.frames_sha256(ds)):
        w.write_shard("train", s, feats[s * 3:(s + 1) * 3])
    return out, ds


def _swap(a, b):
    tmp = a + ".swap"
    os.replace(a, tmp)
    os.replace(b, a)
    os.replace(tmp, b)


def _flip_byte(path, at=100):
    with open(path, "rb+") as f:
        f.seek(at)
        old = f.read(1)
        f.seek(at)
        f.write(bytes([old[0] ^ 0xFF]))


@pytest.mark.parametrize("damage", ["swap", "flip"])
def test_training_refuses_a_swapped_or_altered_shard_before_the_first_step(tiny_dataset, tmp_path, damage):
    out, ds = _fake_train_cache(tiny_dataset, tmp_path)
    shards = [os.path.join(out, "train", feature_cache.shard_name(k)) for k in range(2)]
    assert os.path.getsize(shards[0]) == os.path.getsize(shards[1])  # sizes and record counts agree
    FeatureStore.open(out)  # what opening alone checks passes
    _swap(*shards) if damage == "swap" else _flip_byte(shards[1], 2000)
    FeatureStore.open(out)  # still passes: inside a later record, sizes and counts unchanged
    c = frozen_config(tiny_dataset, **{"data.feature_cache": out, "train.max_steps": 12})
    with pytest.raises(InputError, match=r"features-0000[01]\.array_record: sha256 differs.*rerun the same"):
        train.train_and_evaluate(c, str(tmp_path / "run"), progress=False)
    assert not list((tmp_path / "run").glob("checkpoints/*/[0-9]*"))  # no step was taken
    with pytest.raises(InputError, match="sha256 differs"):
        stage1_loader(ds, experiment.data_config(c), training=True)


def test_a_rebuild_repairs_a_damaged_cache(tmp_path, capsys):
    root, feats = _store(tmp_path)
    shards = [os.path.join(root, "train", feature_cache.shard_name(k)) for k in range(3)]
    _swap(shards[0], shards[1])
    w = StoreWriter(root, FP, (2, 3), "float32", 4)
    assert w.begin("train", 10, "frames") == [0, 1, 2]  # from the first shard whose sha256 differs
    for s in range(3):
        w.write_shard("train", s, feats[s * 4:(s + 1) * 4])
    assert FeatureStore.open(root).verify() == []
    # An unreadable manifest over a cache's own files: built anew (with a warning), not refused forever.
    open(os.path.join(root, feature_cache.MANIFEST), "w").write("{trunc")
    capsys.readouterr()
    w = StoreWriter(root, FP, (2, 3), "float32", 4)
    assert "unreadable cache manifest" in capsys.readouterr().err
    assert w.begin("train", 10, "frames") == [0, 1, 2]
    for s in range(3):
        w.write_shard("train", s, feats[s * 4:(s + 1) * 4])
    split = FeatureStore.open(root).split("train", 10, verify=True)
    np.testing.assert_array_equal(np.stack([split[i] for i in range(10)]), feats)
    # ... but a damaged manifest beside files that are not the cache's is still refused.
    open(os.path.join(root, "notes.txt"), "w").write("mine")
    open(os.path.join(root, feature_cache.MANIFEST), "w").write("{trunc")
    with pytest.raises(InputError, match="unreadable cache manifest"):
        StoreWriter(root, FP, (2, 3), "float32", 4)


def test_a_shard_altered_after_opening_is_one_line(tmp_path):
    root, _ = _store(tmp_path)
    split = FeatureStore.open(root).split("train", 10, verify=True)
    path = os.path.join(root, "train", feature_cache.shard_name(1))
    size = os.path.getsize(path)
    with open(path, "rb+") as f:
        f.seek(size // 3)
        f.write(b"\x55" * (size // 3))
    with pytest.raises(InputError, match="features-00001.array_record"):
        split[5]


@pytest.mark.parametrize("value", [",", "train,", " "])
def test_cache_build_empty_split_names_is_one_line_and_makes_nothing(tmp_path, capsys, value):
    out = tmp_path / "never"
    err = _cli_error(capsys, cache.main, ["build", "--config", "configs/synthetic.py", "--out", str(out),
                                          "--split", value])
    assert "--split" in err and not out.exists()
