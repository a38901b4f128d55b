"""``convert official --stage1 ... --refiner ...``: official two-stage checkpoints -> one run directory.

The tiny official refiner of tests/fixtures/refiner.npz (with its stage 1) is written as
Lightning checkpoints (tests/torchsave.py), converted, loaded back with ``inference.load_run`` and
rerun on the official crops: the outputs are the official ones.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.localization import inference
from cf2loc_jax.weights import convert
from cf2loc_jax.core.errors import InputError
from cf2loc_jax.models.stage1 import Stage1Model
from test_convert import lightning_checkpoint, official_config, run_main, with_schedule, write_yaml
from test_parity import assert_close, unpack_state, vit_config

FIXTURES = Path(__file__).parent / "fixtures"
IMAGE_PREFIXES = ("condition_encoder.image_encoder.", "condition_encoder.image_norm.", "condition_encoder.image_mixer.")


@pytest.fixture(scope="module")
def fx():
    return np.load(FIXTURES / "refiner.npz")


def _files(fx, root: Path, perturb_copy: float = 0.0) -> dict[str, Path]:
    cfg = json.loads(str(fx["config_json"]))
    cfg["diffusion_coordinate_convention"] = "metric_cell_center_v1"
    stage1_keys = {k: v for k, v in cfg.items() if not k.startswith("refiner_") and k != "datasets"}
    s1_cfg = official_config(stage1_keys, map_res=cfg["datasets"]["map_res"])
    s1_state = unpack_state(fx, "stage1_")
    refiner_state = {"refiner." + k: v for k, v in unpack_state(fx, "refiner_").items()}
    for k, v in s1_state.items():  # the refiner's frozen copy of the image branch
        if k.startswith(IMAGE_PREFIXES):
            refiner_state["refiner." + k.removeprefix("condition_encoder.")] = v + perturb_copy
    r_cfg = dict(s1_cfg, **{k: v for k, v in cfg.items() if k.startswith("refiner_")})
    return {
        "stage1": lightning_checkpoint(root / "s1.ckpt", with_schedule(s1_state), s1_cfg),
        "yaml": write_yaml(root / "s1.yaml", s1_cfg),
        "refiner": lightning_checkpoint(root / "ref.ckpt", refiner_state, {"config": r_cfg}),
        "refiner_yaml": write_yaml(root / "ref.yaml", r_cfg),
    }


def _convert(fx, root: Path, **kwargs):
    files = _files(fx, root, kwargs.pop("perturb_copy", 0.0))
    out = root / "run"
    meta = convert.convert_official(str(files["stage1"]), str(files["yaml"]), str(out),
                                    vit=vit_config(json.loads(str(fx["vit_json"]))), refiner=str(files["refiner"]),
                                    **kwargs)
    return out, meta, files


def test_two_stage_run_reproduces_the_official_refiner(fx, tmp_path):
    out, meta, _ = _convert(fx, tmp_path)
    assert (out / "config.json").is_file() and (out / "stage1" / "config.json").is_file()
    assert meta["image_branch"].startswith("shared") and meta["image_branch_max_abs_diff"] == 0.0
    ignored = set(meta["ignored_keys"])
    assert "refiner.query_token" in ignored and any(k.startswith("refiner.delta_head.") for k in ignored)
    assert meta["stats"]["mapped_keys"] + meta["stats"]["ignored_keys"] == meta["stats"]["state_dict_keys"]
    run = inference.load_run(str(out))
    assert run.two_stage and not run.refiner.config.own_image_branch
    tokens = run.stage1.apply(run.stage1_vars, jnp.asarray(fx["image"], jnp.float32), method=Stage1Model.encode_image)
    assert_close(tokens, fx["image_tokens"])
    local = jnp.asarray(fx["crop/oriented_5m_64"][..., None], jnp.float32) / 255.0
    res = run.refiner.apply(run.refiner_vars, local, jnp.asarray(fx["candidates"]), jnp.asarray(fx["wh"]), tokens)
    for name in ("dxy_m", "dtheta", "score_logit", "heatmap_logits"):
        assert_close(getattr(res, name), fx[name])
    assert run.refiner_config.model.crop_out_size == 64 and run.refiner_config.stage1_run == "stage1"


def test_a_differing_image_copy_is_kept_and_run(fx, tmp_path):
    out, meta, _ = _convert(fx, tmp_path, perturb_copy=0.01, refiner_config=None)
    assert meta["image_branch"].startswith("own copy") and meta["image_branch_max_abs_diff"] == pytest.approx(0.01, rel=1e-3)
    run = inference.load_run(str(out))
    assert run.refiner.config.own_image_branch
    image = jnp.asarray(fx["image"], jnp.float32)
    own = run.refiner.apply(run.refiner_vars, image, method=type(run.refiner).encode_image)
    shared = run.stage1.apply(run.stage1_vars, image, method=Stage1Model.encode_image)
    assert float(jnp.max(jnp.abs(own - shared))) > 1e-3
    coarse = inference.load_run(str(out), coarse_only=True)
    assert not coarse.two_stage
    jax.tree.map(np.testing.assert_array_equal, coarse.stage1_vars, run.stage1_vars)


def test_refiner_config_from_the_yaml_or_the_header(fx, tmp_path):
    (tmp_path / "a").mkdir()
    _, _, files = _convert(fx, tmp_path / "a", refiner_config=str(_files(fx, tmp_path / "a")["refiner_yaml"]))
    (tmp_path / "b").mkdir()
    cfg = json.loads(str(fx["config_json"]))
    bad = dict(cfg, diffusion_coordinate_convention="legacy_normalized_v0")
    with pytest.raises(InputError, match="trained on a stage 1 with diffusion_coordinate_convention"):
        _convert(fx, tmp_path / "b", refiner_config=str(write_yaml(tmp_path / "b" / "bad.yaml", bad)))
    assert not (tmp_path / "b" / "run").exists()


def test_cli_refuses_swapped_files(fx, tmp_path, capsys):
    files = _files(fx, tmp_path)
    code, err, _ = run_main(["official", "--stage1", str(files["refiner"]), "--official-config", str(files["yaml"]),
                             "--out", str(tmp_path / "o1")], capsys)
    assert code == 2 and len(err) == 1 and "refiner checkpoint" in err[0]
    code, err, _ = run_main(["official", "--stage1", str(files["stage1"]), "--official-config", str(files["yaml"]),
                             "--refiner", str(files["stage1"]), "--out", str(tmp_path / "o2")], capsys)
    assert code == 2 and len(err) == 1 and "not a refiner checkpoint" in err[0]
    code, err, _ = run_main(["official", "--stage1", str(files["stage1"]), "--official-config",
                             str(files["refiner_yaml"]), "--out", str(tmp_path / "o3")], capsys)
    assert code == 2 and "refiner (stage-2) config" in err[0]
    assert not any((tmp_path / n).exists() for n in ("o1", "o2", "o3"))
