"""The torch-free checkpoint reader against files written by torch.save."""

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cf2loc_jax import torch_checkpoint
from cf2loc_jax.errors import InputError

FIXTURE = Path(__file__).parent / "fixtures" / "tiny_torch.ckpt"


def test_reads_committed_torch_file():
    # Written once by torch 2.13 (see the test below for the recipe).
    ck = torch_checkpoint.load(FIXTURE)
    assert ck["epoch"] == 7
    assert ck["hyper_parameters"] == {"lr": 1e-4, "dims": [1, 2], "name": "x", "flag": None}
    sd = torch_checkpoint.flat_state_dict(ck)
    w = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(sd["w"], w)
    np.testing.assert_array_equal(sd["wt"], w.T)
    np.testing.assert_array_equal(sd["row"], w[2])
    np.testing.assert_array_equal(sd["p"], np.arange(6, dtype=np.float64).reshape(2, 3) / 8)
    assert sd["p"].dtype == np.float64 and sd["i"].dtype == np.int64
    np.testing.assert_array_equal(sd["h"], np.array([0.5, -2.0], np.float16))
    np.testing.assert_array_equal(sd["b"], [True, False, True])
    assert sd["s"].shape == () and float(sd["s"]) == 3.25


def test_matches_torch_on_random_tensors(tmp_path):
    torch = pytest.importorskip("torch")
    g = torch.Generator().manual_seed(1)
    sd = {
        "a": torch.randn(7, 5, generator=g),
        "b": torch.randn(4, 3, 2, generator=g).permute(2, 0, 1),
        "c": torch.randint(-9, 9, (6,), generator=g, dtype=torch.int32),
    }
    sd["d"] = sd["a"][2:5, 1:4]
    torch.save({"state_dict": sd}, tmp_path / "r.ckpt")
    ours = torch_checkpoint.flat_state_dict(torch_checkpoint.load(tmp_path / "r.ckpt"))
    assert set(ours) == set(sd)
    for k, v in sd.items():
        np.testing.assert_array_equal(ours[k], v.numpy())


def _zip_with_pickle(path, payload: bytes):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("x/data.pkl", payload)
        z.writestr("x/byteorder", "little")


def test_refuses_code_in_pickle(tmp_path):
    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("echo pwned",))

    _zip_with_pickle(tmp_path / "evil.ckpt", pickle.dumps(Evil(), protocol=2))
    with pytest.raises(InputError, match="refusing to load"):
        torch_checkpoint.load(tmp_path / "evil.ckpt")


def test_bad_files_give_input_errors(tmp_path):
    (tmp_path / "junk.ckpt").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a PyTorch zip"):
        torch_checkpoint.load(tmp_path / "junk.ckpt")
    with pytest.raises(InputError, match="no such file"):
        torch_checkpoint.load(tmp_path / "missing.ckpt")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("a.txt", "hi")
    (tmp_path / "nopkl.ckpt").write_bytes(buf.getvalue())
    with pytest.raises(InputError, match="no data.pkl"):
        torch_checkpoint.load(tmp_path / "nopkl.ckpt")
    _zip_with_pickle(tmp_path / "plain.ckpt", pickle.dumps({"x": 1}, protocol=2))
    with pytest.raises(InputError, match="no state_dict"):
        torch_checkpoint.flat_state_dict(torch_checkpoint.load(tmp_path / "plain.ckpt"))
