"""``cf2loc_jax.diagnose``: attention and photo-sensitivity statistics of a stage-1 run."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cf2loc_jax.core import geometry
from cf2loc_jax.models import experiment
from cf2loc_jax.studies import diagnose
from cf2loc_jax.training import init as train_init
from cf2loc_jax.models.encoders.map_encoder import METRIC_CONVENTION
from tests.conftest import tiny_config


def test_entropy_ratio_and_total_variation_identities():
    n = 7
    uniform = np.full((2, n), 1.0 / n)
    one_hot = np.eye(n)[:2]
    np.testing.assert_allclose(diagnose.entropy_ratio(uniform), 1.0)
    np.testing.assert_allclose(diagnose.entropy_ratio(one_hot), 0.0, atol=1e-12)
    np.testing.assert_allclose(diagnose.total_variation(uniform, uniform), 0.0)
    np.testing.assert_allclose(diagnose.total_variation(one_hot, np.eye(n)[2:4]), 1.0)
    mixed = np.array([[0.5, 0.5] + [0.0] * (n - 2)])
    np.testing.assert_allclose(diagnose.entropy_ratio(mixed), np.log(2) / np.log(n))


def test_token_distance_is_metric_and_ignores_the_heading():
    """A 10 m x 6 m map (500 x 300 px at 0.02 m/px): the particle at the centre is 5 m from the
    token on the right edge and 3 m from the one on the bottom edge, whatever its heading."""
    coords = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], np.float32)
    state = np.array([[[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]]], np.float32)
    d = diagnose.token_distance_m(state, coords, np.array([[500.0, 300.0]]), np.array([0.02]))
    np.testing.assert_allclose(d[0], [[5.0, 3.0, 0.0]] * 2, atol=1e-6)


def test_probe_sees_every_attention_and_measures_locality(tiny_dataset):
    """The sown attention maps come out of the probe with their shapes, rows summing to one.
    PyTorch's init attends almost uniformly over the map; a relative bias set to ``-20 dist^2``
    (the MLP's first hidden unit passes ``dist^2``) makes every head attend to the nearest tokens,
    and the probe's entropy and distance show it."""
    config = tiny_config(tiny_dataset, **{"model.coordinate_convention": METRIC_CONVENTION})
    model = experiment.build_model(config)
    variables = train_init.init_variables(model, config, jax.random.key(0))
    b = experiment.example_batch(config, 2)
    wh = jnp.asarray([[800.0, 800.0], [800.0, 800.0]])  # 16 m x 16 m maps
    res = jnp.asarray([0.02, 0.02])
    pose = jnp.asarray([[430.0, 380.0, 0.3], [300.0, 500.0, -2.0]])  # one nearest token each
    state = jnp.repeat(geometry.pose_to_state(pose, wh)[:, None], 3, 1)
    t = jnp.zeros((2, 3), jnp.int32)
    probe = diagnose.probe_fn(model)
    _, coords, inter = probe(variables, b["image"], b["floorplan"], state, t, wh, res)
    maps = diagnose.attention_maps(inter)
    cross = maps["denoiser/blocks_0/cross_attn"]
    n = coords.shape[0]
    assert cross.shape == (2, config.model.num_heads, 3, n)
    assert maps["map_encoder/image_attn"].shape[:3] == (2, config.model.num_heads, n)
    np.testing.assert_allclose(cross.sum(-1), 1.0, rtol=1e-5)
    assert diagnose.entropy_ratio(cross).mean() > 0.95

    params = jax.tree.map(lambda x: x, variables["params"])  # a copy to edit
    bias = params["denoiser"]["blocks_0"]["cross_attn"]["relative_bias"]
    bias["fc1"]["kernel"] = jnp.zeros_like(bias["fc1"]["kernel"]).at[3, 0].set(1.0)  # unit 0 = (dist/5)^2
    bias["fc1"]["bias"] = jnp.zeros_like(bias["fc1"]["bias"]).at[0].set(3.0)  # GELU ~ linear there
    bias["fc2"]["kernel"] = jnp.zeros_like(bias["fc2"]["kernel"]).at[0].set(-20.0)
    _, _, inter = probe({**variables, "params": params}, b["image"], b["floorplan"], state, t, wh, res)
    local = diagnose.attention_maps(inter)["denoiser/blocks_0/cross_attn"]
    assert diagnose.entropy_ratio(local).mean() < 0.7
    dist = diagnose.token_distance_m(np.asarray(state), np.asarray(coords), np.asarray(wh), np.asarray(res))
    attended = np.sum(local * dist[:, None], -1)  # [B, heads, P]
    assert np.all(attended < 0.5 * dist.mean(-1)[:, None])
    nearest = np.argmin(dist, -1)  # [B, P]
    assert np.all(np.argmax(local, -1) == nearest[:, None])


def test_diagnose_cli_writes_its_table(trained_run, tmp_path):
    run = str(trained_run[0])
    out = tmp_path / "diag"
    cmd = [sys.executable, "-m", "cf2loc_jax.diagnose", "--checkpoint", run, "--split", "train",
           "--queries", "6", "--t", "0,500", "--out", str(out), "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["queries"] == 6 and set(summary["t"]) == {"0", "500"}
    for s in summary["t"].values():
        for block in ("blocks_0", "blocks_1"):
            assert 0.0 < s[f"pose_map/{block}/entropy"] <= 1.0 + 1e-9
            assert 0.0 <= s[f"pose_map/{block}/photo_tv"] <= 1.0
        assert s["map_image/photo_tv"] > 0.0  # the map tokens' attention reads the photo
        assert s["eps_mse_own"] != s["eps_mse_other_photo"]
    late, early = summary["t"]["500"], summary["t"]["0"]
    assert late["noise_sigma_m"] > early["noise_sigma_m"]
    text = (out / "diagnose.md").read_text()
    assert "| 500 |" in text and "(attention.png)" in text and summary["picture_t"] == 500
    picture = cv2.imread(str(out / "attention.png"))
    assert picture is not None and picture.shape[0] > picture.shape[1] // 2  # 3 queries x 2 blocks


@pytest.mark.parametrize("args, message", [
    (["--t", "0,5000"], "beyond the model's 1000 diffusion steps"),
    (["--t", "a,b"], "comma-separated list of diffusion steps"),
    (["--queries", "1"], "--queries must be an integer >= 2"),
    (["--split", "test"], "at least two scenes"),
])
def test_diagnose_bad_input_is_one_line(trained_run, tmp_path, args, message):
    cmd = [sys.executable, "-m", "cf2loc_jax.diagnose", "--checkpoint", str(trained_run[0]), "--out",
           str(tmp_path / "d"), "--no-progress", "--split", "train", "--queries", "4"] + args
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
