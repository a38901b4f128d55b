"""``python -m cf2loc_jax.convert official``: released stage-1 checkpoints -> run directories.

Checkpoints are written in the ``torch.save`` format by tests/torchsave.py (no torch needed);
one test checks that helper against torch itself. The full-size test uses every official key
name and shape (tests/fixtures/official_keys.json); the parity test converts the tiny official
model of tests/fixtures/stage1.npz and reruns it from the run directory.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from cf2loc_jax.localization import inference
from cf2loc_jax.models import diffusion, experiment
from cf2loc_jax.weights import checkpoints, convert, keys as weights, torch_checkpoint
from cf2loc_jax.models.stage1 import Stage1Config, Stage1Model

# test helpers beside this file
import torchsave  # noqa: I001
from test_parity import s1_config, unpack_state, vit_config

FIXTURES = Path(__file__).parent / "fixtures"
KEYS = json.loads((FIXTURES / "official_keys.json").read_text())
TOL = 1e-4
LEGACY, METRIC = "legacy_normalized_v0", "metric_cell_center_v1"


def official_config(model: dict, **datasets) -> dict:
    """An official-style flat stage-1 config around ``model`` (the diffusion_*/image_* keys)."""
    d = {"dataset_type": "s3d", "map_res": 0.02, "data_folder": "data/s3d", "data_splits": "data/s3d/split.yaml",
         "val_split": "val", "floorplan_img_size": [256, 256], "floorplan_representation": "rgb",
         "map_pose_rot_aug": {"enable": True, "p": 0.5, "angles": [90, 180, 270]}, "hard_negative": {"mode": "none"}}
    d.update(datasets)
    return {**model, "seed": 42, "epochs": 30, "batch_size": 8, "val_batch_size": 4, "gradient_clip_val": 1.0,
            "lr": 1e-4, "min_lr": 1e-5, "weight_decay": 1e-4, "precision": "32-true", "run_name": "test",
            "datasets": d}


def with_schedule(state_dict: dict) -> dict:
    schedule = diffusion.cosine_schedule()
    return dict(state_dict, **{k: np.asarray(getattr(schedule, f)) for k, f in convert.SCHEDULE_NAMES.items()})


def full_state_dict(name: str) -> dict[str, np.ndarray]:
    """Every official key at full size; a distinct constant per tensor so mix-ups show."""
    out = {}
    for i, (key, shape) in enumerate(sorted(KEYS[name].items())):
        if key in convert.SCHEDULE_NAMES:
            continue
        out[key] = np.zeros(shape, np.int64) if key.endswith("num_batches_tracked") else np.full(shape, i, np.float32)
    return with_schedule(out)


def lightning_checkpoint(path: Path, state_dict: dict, header: dict | None) -> Path:
    obj = {"epoch": 29, "global_step": 1234, "pytorch-lightning_version": "2.1.0", "state_dict": state_dict,
           "loops": {}, "callbacks": {}, "optimizer_states": [], "lr_schedulers": []}
    if header is not None:
        obj.update(hparams_name="config", hyper_parameters=header)
    torchsave.save(obj, path)
    return path


def write_yaml(path: Path, cfg: dict) -> Path:
    path.write_text(yaml.safe_dump(cfg))
    return path


def run_main(argv: list[str], capsys) -> tuple[int, list[str], str]:
    with pytest.raises(SystemExit) as e:
        convert.main(argv)
    captured = capsys.readouterr()
    return e.value.code, captured.err.strip().splitlines(), captured.out


def leaves(tree) -> dict[str, tuple[int, ...]]:
    return {jax.tree_util.keystr(p): tuple(np.shape(v)) for p, v in jax.tree_util.tree_leaves_with_path(tree)}


# --------------------------------------------------------------------------- the torch.save writer


@pytest.mark.torch
def test_torchsave_matches_torch_load(tmp_path):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    sd = collections.OrderedDict(
        w=rng.standard_normal((3, 5)).astype(np.float32), d=rng.standard_normal(4), i=np.arange(6, dtype=np.int64),
        scalar=np.array(7, np.int64), empty=np.zeros((0, 2), np.float32), b=np.array([True, False]),
        h=np.array([0.5, -2.0], np.float16), t=rng.standard_normal((2, 3, 4)).astype(np.float32).transpose(2, 0, 1),
    )
    header = {"lr": 1e-4, "grid": [6, 40], "datasets": {"map_res": 0.02, "angles": (90, 180)}, "none": None,
              "flag": True, "name": "x", "big": 2**40}
    path = lightning_checkpoint(tmp_path / "helper.ckpt", sd, header)
    theirs = torch.load(path, weights_only=True)
    assert theirs["hyper_parameters"] == header and theirs["hparams_name"] == "config" and theirs["epoch"] == 29
    assert list(theirs["state_dict"]) == list(sd)
    for k, v in sd.items():
        t = theirs["state_dict"][k]
        assert tuple(t.shape) == v.shape and str(t.dtype).removeprefix("torch.") == str(v.dtype)
        np.testing.assert_array_equal(t.numpy(), v)
    # Our reader sees the helper's file and torch's own file of the same object alike.
    torch.save(theirs, tmp_path / "torch.ckpt")
    ours_helper, ours_torch = (torch_checkpoint.load(tmp_path / n) for n in ("helper.ckpt", "torch.ckpt"))
    assert ours_helper["hyper_parameters"] == ours_torch["hyper_parameters"] == header
    for k, v in sd.items():
        np.testing.assert_array_equal(ours_helper["state_dict"][k], v)
        np.testing.assert_array_equal(ours_torch["state_dict"][k], v)


# --------------------------------------------------------------------------- the mapping table


def test_rules_cover_every_model_field_and_official_key():
    fields = {f.name for f in dataclasses.fields(Stage1Config)} - {"vit", "cnn_channels", "map_resnet_widths", "depth_head", "depth_columns",
                                                                "relative_bias"}  # ours only
    model_rules = [r for r in convert.RULES if r.kind == convert.MODEL]
    assert sorted(r.ours[0].removeprefix("model.") for r in model_rules) == sorted(fields)
    officials = [r.official for r in convert.RULES]
    assert len(officials) == len(set(officials))
    base = experiment.stage1_base()
    for rule in convert.RULES:
        if rule.kind in (convert.MODEL, convert.VALUE):
            for key in rule.ours:
                section, _, leaf = key.rpartition(".")
                assert leaf in (base[section] if section else base), key
    for name in ("stage1_s3d_config", "stage1_semantic_config"):
        assert convert.unknown_keys(official_config(KEYS[name])) == []
    assert convert.unknown_keys({"datasets": {"new_thing": 1}, "x": 2}) == ["datasets.new_thing", "x"]


def test_derive_config_maps_official_values():
    semantic = official_config(
        KEYS["stage1_semantic_config"], dataset_type="SemRayLoc", map_res=0.01, data_folder="sem/processed",
        data_splits="sem/split.yaml", floorplan_img_size=[320, 256], floorplan_representation="semantic_onehot",
        map_pose_rot_aug={"enable": True, "p": 0.25, "angles": [90, 270, 360]}, val_subset_fraction=0.1,
        val_subset_seed=7, pose_file="poses.txt", pose_in_meters=True, pose_theta_sign=-1.0,
        map_file="floorplan_semantic.png")
    semantic.update(diffusion_val_particles=32, diffusion_sample_steps=20, epochs=60, gradient_clip_val=0.5)
    d = convert.derive_config(semantic, semantic, "x.yaml", "x.ckpt")
    c = d.config
    assert (c.model.map_input_mode, c.model.coordinate_convention) == ("semantic_onehot", METRIC)
    assert c.data.floorplan_representation == "onehot" and tuple(c.data.floorplan_size) == (256, 320)  # (H, W)
    assert c.data.rot90_p == 0.25 and tuple(c.data.rot90_ks) == (1, 3, 0)
    assert (c.dataset.layout, c.dataset.resolution, c.dataset.root) == ("semrayloc", 0.01, "sem/processed")
    assert c.dataset.split_file == "sem/split.yaml" and c.dataset.val_subset_fraction == 0.1
    assert (c.diffusion.sample_particles, c.diffusion.sample_steps, c.train.epochs) == (32, 20, 60)
    assert c.optim.grad_clip == 0.5 and c.modes.sigma_m == 0.75 and c.data.batch_size == 8
    assert d.warnings == [] and d.differences == [] and "precision" in d.unused
    assert experiment.model_config(c) == Stage1Config.from_official(semantic)

    gray = official_config(KEYS["stage1_s3d_config"], map_pose_rot_aug={"enable": False, "p": 0.5},
                           pose_theta_offset=0.3)
    d = convert.derive_config(gray, None, "x.yaml", "x.ckpt")
    c = d.config
    assert c.model.coordinate_convention == LEGACY and c.model.map_input_mode == "gray"  # convention absent = legacy
    assert c.data.floorplan_representation == "gray" and c.data.rot90_p == 0.0
    assert c.dataset.split_file == ""  # data_folder/split.yaml: ROOT/split.yaml, so evaluate --root works
    assert len(d.warnings) == 1 and "pose_theta_offset" in d.warnings[0]


# --------------------------------------------------------------------------- full size, through the CLI


@pytest.fixture(scope="module")
def full_s3d(tmp_path_factory):
    root = tmp_path_factory.mktemp("full")
    sd = full_state_dict("stage1_s3d")
    cfg = official_config(KEYS["stage1_s3d_config"])
    return dict(root=root, sd=sd, cfg=cfg, ckpt=lightning_checkpoint(root / "s3d.ckpt", sd, cfg),
                yaml=write_yaml(root / "PoseQueryDiffusion_S3D.yaml", cfg))


def test_full_size_checkpoint_converts_completely(full_s3d, tmp_path, capsys):
    out = tmp_path / "run"
    convert.main(["official", "--stage1", str(full_s3d["ckpt"]), "--official-config", str(full_s3d["yaml"]),
                  "--out", str(out)])
    printed = capsys.readouterr().out
    assert "336 of 351 mapped" in printed and "legacy_normalized_v0" in printed and "gray" in printed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing half-written beside it

    config, _, variables, meta = inference.load_stage1(str(out))
    model_cfg = experiment.model_config(config)
    assert model_cfg == Stage1Config.from_official(KEYS["stage1_s3d_config"])
    expected = weights.stage1_variable_shapes(model_cfg)
    assert leaves(variables) == leaves({"params": expected["params"], "batch_stats": expected["batch_stats"]})
    # Every value arrived where the in-memory conversion puts it (no mix-ups on the file path).
    direct = weights.convert_stage1(full_s3d["sd"], model_cfg).variables
    got = dict(jax.tree_util.tree_leaves_with_path(variables))
    for path, want in jax.tree_util.tree_leaves_with_path(direct):
        np.testing.assert_array_equal(np.asarray(got[path]), want, err_msg=jax.tree_util.keystr(path))

    shapes = KEYS["stage1_s3d"]
    stats = meta["stats"]
    mapped = {e.key for e in weights.stage1_entries(model_cfg)}
    assert stats["mapped_keys"] == len(mapped) == 336 and stats["state_dict_keys"] == len(shapes)
    assert mapped | set(meta["ignored_keys"]) | set(convert.SCHEDULE_NAMES) == set(shapes)  # no key left over
    n_official = sum(int(np.prod(s)) for k, s in shapes.items() if k not in meta["ignored_keys"]
                     and k not in convert.SCHEDULE_NAMES and "running_" not in k)
    assert stats["parameters"] == n_official and stats["schedule_max_abs_diff"] <= 1e-7
    assert meta["source"]["stage1_sha256"] == hashlib.sha256(full_s3d["ckpt"].read_bytes()).hexdigest()
    assert meta["official_config"]["name"] == "PoseQueryDiffusion_S3D.yaml" and meta["epoch"] == 29
    assert (config.dataset.layout, config.dataset.root, config.data.batch_size) == ("s3d", "data/s3d", 8)


# --------------------------------------------------------------------------- parity from the run directory


@pytest.fixture(scope="module")
def s1():
    return np.load(FIXTURES / "stage1.npz")


def tiny_official(s1, convention: str | None) -> dict:
    cfg = json.loads(str(s1["config_json"]))
    if convention:
        cfg["diffusion_coordinate_convention"] = convention
    return official_config({k: v for k, v in cfg.items() if k != "datasets"}, map_res=cfg["datasets"]["map_res"])


def tiny_convert(s1, root: Path, convention: str | None, **kwargs) -> tuple[Path, dict]:
    cfg = tiny_official(s1, convention)
    ckpt = lightning_checkpoint(root / "tiny.ckpt", unpack_state(s1), kwargs.pop("header", cfg))
    yml = write_yaml(root / "tiny.yaml", kwargs.pop("yaml_cfg", cfg))
    out = root / "run"
    meta = convert.convert_official(str(ckpt), str(yml), str(out), vit=vit_config(json.loads(str(s1["vit_json"]))),
                                    **kwargs)
    return out, meta


def _ddim_from_noise(model, sampler, variables, image, floorplan, wh, res, noise):
    enc = model.apply(variables, image, floorplan, method=Stage1Model.encode)
    ctx = model.apply(variables, enc, wh, res, method=Stage1Model.context)
    return inference.sample_particles(model, variables, ctx, noise, sampler)


@pytest.mark.slow
def test_converted_tiny_official_model_reproduces_official_ddim(s1, tmp_path):
    """Header and YAML without a convention (= legacy), as the released S3D gray model."""
    out, _ = tiny_convert(s1, tmp_path, None)
    config, model, variables, meta = inference.load_stage1(str(out))
    assert config.model.coordinate_convention == LEGACY and meta["step"] == 0
    assert (config.diffusion.sample_steps, config.diffusion.train_steps) == (10, 1000)
    sampler = inference.SamplerConfig.from_config(config)
    run = jax.jit(functools.partial(_ddim_from_noise, model, sampler))
    state = run(variables, s1["image"].astype(np.float32), s1["floorplan"].astype(np.float32) / 255.0, s1["wh"],
                jnp.full((2,), config.dataset.resolution), s1["ddim_noise"])
    err = float(np.max(np.abs(np.asarray(state) - s1["legacy/ddim_state"])))
    assert err <= TOL, f"max |JAX - official| = {err:.3g} after 10 DDIM steps"


def test_converted_metric_model_is_the_parity_tested_one(s1, tmp_path):
    """The metric convention arrives intact: the same model and variables that test_parity
    checks against the official outputs (a full rerun here would only repeat its compile)."""
    out, _ = tiny_convert(s1, tmp_path, METRIC)
    config, _, variables, _ = inference.load_stage1(str(out))
    want = s1_config(s1, METRIC)
    assert experiment.model_config(config) == want
    direct = weights.convert_stage1(unpack_state(s1), want).variables
    jax.tree.map(np.testing.assert_array_equal, variables, direct)


def test_prefer_header_and_overwrite(s1, tmp_path):
    header = tiny_official(s1, None)  # trained as legacy ...
    wrong = tiny_official(s1, METRIC)  # ... but the YAML says metric
    with pytest.raises(convert.InputError, match="diffusion_coordinate_convention.*--prefer-header"):
        tiny_convert(s1, tmp_path, None, header=header, yaml_cfg=wrong)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.ckpt", "tiny.yaml"]
    out, meta = tiny_convert(s1, tmp_path, None, header=header, yaml_cfg=wrong, prefer_header=True)
    assert checkpoints.read_config(str(out)).model.coordinate_convention == LEGACY
    assert len(meta["header_differences_taken"]) == 1
    with pytest.raises(convert.InputError, match="not empty"):
        tiny_convert(s1, tmp_path, METRIC)
    tiny_convert(s1, tmp_path, METRIC, overwrite=True)
    assert checkpoints.read_config(str(out)).model.coordinate_convention == METRIC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "tiny.ckpt", "tiny.yaml"]


def test_dav2_supplies_a_missing_backbone(s1, tmp_path):
    sd = unpack_state(s1)
    prefix = weights.STAGE1_BACKBONE
    dav2 = {"pretrained." + k[len(prefix):]: v + 1.0 for k, v in sd.items() if k.startswith(prefix)}
    dav2["depth_head.scratch.output_conv.weight"] = np.zeros((1, 2, 3, 3), np.float32)
    torchsave.save(dav2, tmp_path / "depth_anything_v2_vits.pth")
    vit = vit_config(json.loads(str(s1["vit_json"])))
    backbone = weights.convert_dav2(dav2, vit)
    cfg = tiny_official(s1, None)
    headless = {k: v for k, v in sd.items() if not k.startswith(prefix)}
    ckpt = lightning_checkpoint(tmp_path / "headless.ckpt", headless, cfg)
    yml = write_yaml(tmp_path / "tiny.yaml", cfg)
    for name, path, extra in (("a", ckpt, {}), ("b", lightning_checkpoint(tmp_path / "full.ckpt", sd, cfg),
                                                {"dav2_overrides": True})):
        meta = convert.convert_official(str(path), str(yml), str(tmp_path / name), dav2=str(tmp_path / "depth_anything_v2_vits.pth"),
                                        vit=vit, **extra)
        assert meta["source"]["backbone"] == "dav2"
        _, _, variables, _ = inference.load_stage1(str(tmp_path / name))
        jax.tree.map(np.testing.assert_array_equal, variables["params"]["image_encoder"]["backbone"], backbone)
    assert meta["source"]["backbone_max_abs_diff_to_dav2"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- bad input


def _small_state_dict() -> dict:
    """A few stage-1 keys: enough for every check that runs before the weights are converted."""
    return with_schedule({weights.STAGE1_BACKBONE + "cls_token": np.zeros((1, 1, 384), np.float32),
                          "denoiser.output.3.bias": np.zeros(4, np.float32)})


def _bad_cases(tmp: Path, full: dict) -> dict:
    cfg = official_config(KEYS["stage1_s3d_config"])
    good_yaml = write_yaml(tmp / "s3d.yaml", cfg)
    ckpt = lightning_checkpoint(tmp / "small.ckpt", _small_state_dict(), cfg)
    (tmp / "junk.ckpt").write_bytes(b"not a zip")
    refiner = lightning_checkpoint(tmp / "refiner.ckpt", {"refiner.map_norm.weight": np.ones(128, np.float32)}, None)
    torchsave.save({"pretrained.cls_token": np.zeros((1, 1, 384), np.float32)}, tmp / "dav2.pth")
    torchsave.save({"weights": [1, 2]}, tmp / "plain.ckpt")
    no_folder = dict(cfg, datasets={k: v for k, v in cfg["datasets"].items() if k != "data_folder"})
    no_mode = {k: v for k, v in cfg.items() if k != "diffusion_map_input_mode"}
    metric = dict(cfg, diffusion_coordinate_convention=METRIC)
    (tmp / "taken").mkdir()
    (tmp / "taken" / "x").write_text("x")
    sched = dict(_small_state_dict(), betas=np.asarray(diffusion.cosine_schedule().betas) * 1.01)
    missing = {k: v for k, v in full["sd"].items() if k != "denoiser.blocks.1.ffn.3.bias"}
    missing["denoiser.extra.weight"] = np.zeros(3, np.float32)
    headless = {k: v for k, v in _small_state_dict().items() if not k.startswith(weights.STAGE1_BACKBONE)}

    def args(stage1, yml=good_yaml, out=tmp / "out", *extra):
        return ["official", "--stage1", str(stage1), "--official-config", str(yml), "--out", str(out), *extra]

    return {
        "refiner checkpoint": (args(refiner), "refiner.ckpt: this is a stage-2 refiner checkpoint"),
        "dav2 as stage1": (args(tmp / "dav2.pth"), "dav2.pth: this is a Depth Anything V2 weights file"),
        "no state_dict": (args(tmp / "plain.ckpt"), "plain.ckpt: no state_dict"),
        "not a zip": (args(tmp / "junk.ckpt"), "junk.ckpt: not a PyTorch zip"),
        "missing checkpoint": (args(tmp / "nope.ckpt"), "nope.ckpt: no such file"),
        "wrong convention": (args(ckpt, write_yaml(tmp / "metric.yaml", metric)),
                             "metric.yaml: the official config and the checkpoint's hyper_parameters disagree on "
                             "diffusion_coordinate_convention"),
        "missing data_folder": (args(ckpt, write_yaml(tmp / "nf.yaml", no_folder)),
                                "nf.yaml: official config lacks datasets.data_folder"),
        "missing map mode": (args(ckpt, write_yaml(tmp / "nm.yaml", no_mode)),
                             "nm.yaml: official config lacks diffusion_map_input_mode"),
        "yaml not a mapping": (args(ckpt, write_yaml(tmp / "list.yaml", [1, 2])), "list.yaml: an official config must"),
        "refiner yaml": (args(ckpt, write_yaml(tmp / "ref.yaml", dict(cfg, refiner_feature_dim=128))),
                         "ref.yaml: this is a refiner (stage-2) config"),
        "existing dir": (args(ckpt, good_yaml, tmp / "taken"), "taken: exists and is not empty"),
        "schedule": (args(lightning_checkpoint(tmp / "sched.ckpt", sched, cfg)),
                     "sched.ckpt: diffusion schedule buffers differ"),
        "both backbones": (args(ckpt, good_yaml, tmp / "out", "--dav2", str(tmp / "dav2.pth")),
                           "small.ckpt: the checkpoint carries its own image backbone"),
        "no backbone": (args(lightning_checkpoint(tmp / "headless.ckpt", headless, cfg)),
                        "headless.ckpt: the checkpoint has no image backbone"),
        "wrong key set": (args(lightning_checkpoint(tmp / "keys.ckpt", missing, cfg)),
                          "keys.ckpt: state dict does not match the model: 1 unexpected keys: denoiser.extra.weight; "
                          "1 missing keys: denoiser.blocks.1.ffn.3.bias"),
        "unknown subcommand": (["theirs"], "invalid choice"),
    }


def test_bad_input_is_one_line_and_exit_2(full_s3d, tmp_path, capsys):
    for name, (argv, message) in _bad_cases(tmp_path, full_s3d).items():
        code, err, _ = run_main(argv, capsys)
        assert code == 2, name
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], (name, err)
        assert not (tmp_path / "out").exists(), name
        assert not list(tmp_path.glob("*.tmp-*")), name
    assert (tmp_path / "taken" / "x").read_text() == "x"
