"""Read PyTorch ``torch.save`` files (zip format) into NumPy, without PyTorch.

A checkpoint is a zip archive holding ``<name>/data.pkl`` and one raw little-endian storage per
tensor under ``<name>/data/<key>``. The pickle is unpickled with an allow-list (the same kinds of
objects ``torch.load(weights_only=True)`` accepts); tensors become ``np.ndarray`` views of their
storages with the saved size, stride and offset. Anything else in the pickle is refused with a
clear error, so a malicious file cannot run code.
"""

from __future__ import annotations

import collections
import os
import pickle
import zipfile
from typing import Any

import numpy as np

from cf2loc_jax.errors import InputError

_STORAGE_DTYPES = {
    "DoubleStorage": np.float64,
    "FloatStorage": np.float32,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}


class _StorageType:
    def __init__(self, name: str):
        if name == "BFloat16Storage":
            raise pickle.UnpicklingError("bfloat16 tensors are not supported")
        self.dtype = np.dtype(_STORAGE_DTYPES[name])


def _rebuild_tensor_v2(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    itemsize = storage.dtype.itemsize
    if not size:
        return np.array(storage[offset], dtype=storage.dtype)
    return np.lib.stride_tricks.as_strided(
        storage[offset:], shape=tuple(size), strides=tuple(s * itemsize for s in stride), writeable=False
    ).copy()


def _rebuild_parameter(data, requires_grad=False, hooks=None, *args):
    return data


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("collections", "defaultdict"): collections.defaultdict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "slice"): slice,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch", "Size"): tuple,
}


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, archive: zipfile.ZipFile, prefix: str):
        super().__init__(file)
        self._archive = archive
        self._prefix = prefix
        self._storages: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if module == "torch" and name == "BFloat16Storage":
            raise pickle.UnpicklingError("bfloat16 tensors are not supported")
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} (not a plain weights file)")

    def persistent_load(self, pid: Any):
        if not (isinstance(pid, tuple) and pid and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")
        _, storage_type, key, _location, numel = pid
        if key not in self._storages:
            raw = self._archive.read(f"{self._prefix}data/{key}")
            arr = np.frombuffer(raw, dtype=storage_type.dtype.newbyteorder("<"))
            self._storages[key] = arr[:numel]
        return self._storages[key]


def load(path: str | os.PathLike) -> Any:
    """Load a ``torch.save`` zip file; tensors become NumPy arrays. Errors are InputError."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError("no such file", path)
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise InputError("not a PyTorch zip checkpoint (legacy pre-1.6 format is not supported)", path)
    with archive:
        pkl = [n for n in archive.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
        if not pkl:
            raise InputError("zip archive has no data.pkl: not a PyTorch checkpoint", path)
        prefix = pkl[0][: -len("data.pkl")]
        if archive.namelist().count(f"{prefix}byteorder") and archive.read(f"{prefix}byteorder") != b"little":
            raise InputError("big-endian checkpoints are not supported", path)
        try:
            with archive.open(pkl[0]) as f:
                return _Unpickler(f, archive, prefix).load()
        except (pickle.UnpicklingError, KeyError, EOFError, ValueError) as e:
            raise InputError(f"cannot read checkpoint: {e}", path)


def flat_state_dict(obj: Any, path: str | os.PathLike = "checkpoint") -> dict[str, np.ndarray]:
    """The ``state_dict`` of a Lightning checkpoint, or the object itself if it is one."""
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict) or not all(isinstance(v, np.ndarray) for v in sd.values()):
        raise InputError("no state_dict of tensors found", path)
    return dict(sd)
