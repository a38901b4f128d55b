"""The torch-free checkpoint reader against files written by torch.save."""

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cf2loc_jax.weights import torch_checkpoint
from cf2loc_jax.core.errors import InputError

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


# --------------------------------------------------------------------------- hostile files

from tests import torchsave  # noqa: E402


def _payloads(marker: str) -> dict[str, bytes | object]:
    """Pickled objects (or raw pickle bytes) that create ``marker`` if anything of them runs."""
    code = f"open({marker!r}, 'w').close()"
    return {
        "os.system": torchsave.Call("os", "system", f"touch {marker}"),
        "posix.system": torchsave.Call("posix", "system", f"touch {marker}"),
        "builtins.eval": torchsave.Call("builtins", "eval", code),
        "builtins.exec": torchsave.Call("builtins", "exec", code),
        "builtins.open": torchsave.Call("builtins", "open", marker, "w"),
        "subprocess.Popen": torchsave.Call("subprocess", "Popen", ["touch", marker]),
        "subprocess.check_call": torchsave.Call("subprocess", "check_call", ["touch", marker]),
        "numpy.save": torchsave.Call("numpy", "save", marker, [1]),
        "builtins.getattr": torchsave.Call("builtins", "getattr", torchsave.Call("builtins", "__import__", "os"),
                                           "system"),
        "nested in state_dict": {"state_dict": {"w": np.zeros(2, np.float32),
                                                "x": torchsave.Call("os", "system", f"touch {marker}")}},
        # Protocol 0 INST and protocol 4 STACK_GLOBAL reach find_class by other opcodes.
        "INST opcode": f"(S'touch {marker}'\nios\nsystem\n.".encode(),
        "STACK_GLOBAL": (b"\x80\x04\x8c\x02os\x94\x8c\x06system\x94\x93\x94\x8c" + bytes([len(f"touch {marker}")])
                         + f"touch {marker}".encode() + b"\x94\x85\x94R\x94."),
        # BUILD with a dict state on a storage type would swap its dtype for anything.
        "BUILD on a storage type": b"\x80\x02ctorch\nFloatStorage\n}U\x05dtypeU\x01xsb.",
    }


@pytest.mark.parametrize("kind", list(_payloads("m")))
def test_hostile_pickles_are_refused_and_nothing_runs(tmp_path, kind):
    marker = str(tmp_path / "pwned")
    payload = _payloads(marker)[kind]
    path = tmp_path / "evil.ckpt"
    if isinstance(payload, bytes):
        _zip_with_pickle(path, payload)
    else:
        torchsave.save(payload, path)
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(InputError) as e:
        torch_checkpoint.load(path)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(path)) and "cannot read checkpoint: refusing" in msg
    assert not (tmp_path / "pwned").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def _geometry_case(tmp_path, data, offset, size, stride, numel=None):
    path = tmp_path / "t.ckpt"
    torchsave.save({"state_dict": {"w": torchsave.RawTensor(data, offset, size, stride, numel)}}, path)
    return path


@pytest.mark.parametrize("offset,size,stride,numel,needle", [
    (0, (4, 4), (4, 1), None, "reaches element 15"),  # 16 elements over 12 (today: a segfault or garbage)
    (0, (3, 5), (1, 3), None, "reaches element 14"),  # a transposed view one column too wide
    (11, (2,), (1,), None, "reaches element 12"),  # offset near the end
    (0, (2, 2 ** 40), (1, 2 ** 40), None, "reaches element"),  # astronomically large, no overflow
    (13, (), (), None, "reaches element 13"),  # a scalar past the end
    (20, (0,), (1,), None, "offset 20 lies past"),
    (-1, (2,), (1,), None, "non-negative"),
    (0, (2, -3), (1, 1), None, "non-negative"),
    (0, (2, 3), (3, -1), None, "non-negative"),
    (0, (2, 3), (3,), None, "do not match"),
    (0, (3,), (1,), 64, "holds 48 bytes, its tensor needs 256"),  # storage shorter than declared
])
def test_tensor_geometry_is_checked_before_viewing(tmp_path, offset, size, stride, numel, needle):
    path = _geometry_case(tmp_path, np.arange(12, dtype=np.float32), offset, size, stride, numel)
    with pytest.raises(InputError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        torch_checkpoint.load(path)


def test_valid_views_at_the_storage_edge_are_read(tmp_path):
    # The check is exact: the last element of the storage is reachable, one more is not.
    data = np.arange(12, dtype=np.float32)
    path = _geometry_case(tmp_path, data, 2, (2, 5), (5, 1))
    np.testing.assert_array_equal(torch_checkpoint.load(path)["state_dict"]["w"], data[2:12].reshape(2, 5))
    path = _geometry_case(tmp_path, data, 11, (), ())
    assert float(torch_checkpoint.load(path)["state_dict"]["w"]) == 11.0
    path = _geometry_case(tmp_path, data, 12, (0, 3), (3, 1))
    assert torch_checkpoint.load(path)["state_dict"]["w"].shape == (0, 3)


def test_zip_path_traversal_and_huge_sizes_are_refused(tmp_path):
    w = {"state_dict": {"w": np.ones(3, np.float32)}}
    for name in ("../escape.txt", "/abs/data", "a/../../b", "c:\\windows\\x", "x\\..\\y"):
        path = tmp_path / "trav.ckpt"
        torchsave.save(w, path, entries={name: b"boo"})
        with pytest.raises(InputError, match="path traversal"):
            torch_checkpoint.load(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trav.ckpt"]  # nothing extracted
    path = tmp_path / "huge.ckpt"
    torchsave.save(w, path)
    torchsave.set_declared_size(path, "huge/data/0", 0xFFFFFFF0)
    with pytest.raises(InputError, match="declares 4294967280 bytes but stores 12"):
        torch_checkpoint.load(path)
    # A deflated entry that would expand more than MAX_COMPRESSION_RATIO times: a zip bomb.
    bomb = tmp_path / "bomb.ckpt"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("bomb/data.pkl", pickle.dumps({"a": 1}, protocol=2))
        z.writestr("bomb/data/0", bytes(8 << 20))
    with pytest.raises(InputError, match="zip bomb"):
        torch_checkpoint.load(bomb)


def test_damaged_archives_give_one_line(tmp_path):
    w = {"state_dict": {"w": np.arange(64, dtype=np.float32)}}
    good = tmp_path / "good.ckpt"
    torchsave.save(w, good)
    raw = good.read_bytes()
    cases = {"truncated": raw[: len(raw) // 2], "zeroed": bytes(len(raw)), "empty": b"",
             "pickle cut": raw.replace(b"\x80\x02", b"\x80\x02\x8a\x09", 1)}
    import random

    rnd = random.Random(0)
    for i in range(20):  # random byte flips anywhere in the file
        flipped = bytearray(raw)
        for _ in range(4):
            flipped[rnd.randrange(len(raw))] ^= 0xFF
        cases[f"flip{i}"] = bytes(flipped)
    for name, data in cases.items():
        path = tmp_path / f"{name}.ckpt"
        path.write_bytes(data)
        try:
            torch_checkpoint.flat_state_dict(torch_checkpoint.load(path), path)
        except InputError as e:
            assert "\n" not in str(e) and str(path) in str(e), name
