"""Write ``torch.save`` zip files without PyTorch (a test helper: fake released checkpoints).

The format torch 2.x writes: a zip archive (entries stored, not compressed; tensor data
aligned to 64 bytes) with ``<name>/data.pkl`` (pickle protocol 2), one raw little-endian
storage per tensor under ``<name>/data/<key>``, and ``<name>/version``, ``<name>/byteorder``,
``<name>/.format_version``, ``<name>/.storage_alignment``. A tensor pickles as
``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)`` where
``storage`` is the persistent id ``('storage', torch.<Type>Storage, key, 'cpu', numel)``.

NumPy arrays anywhere in ``obj`` become tensors; ``test_torchsave_matches_torch_load`` checks
that ``torch.load`` reads the result back identically.

Hostile files for the reader's tests: :class:`Call` pickles as a call of any global (``os.system``,
``builtins.eval``, ...), :class:`RawTensor` as a tensor with any offset, size, stride and declared
storage size, ``save(..., entries=...)`` adds arbitrary zip entries (``../`` names), and
:func:`set_declared_size` rewrites an entry's declared size in the zip's directory.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import struct
import zipfile
from typing import Any, ClassVar

import numpy as np

_STORAGE_TYPES = {
    np.dtype(np.float64): "DoubleStorage",
    np.dtype(np.float32): "FloatStorage",
    np.dtype(np.float16): "HalfStorage",
    np.dtype(np.int64): "LongStorage",
    np.dtype(np.int32): "IntStorage",
    np.dtype(np.int16): "ShortStorage",
    np.dtype(np.int8): "CharStorage",
    np.dtype(np.uint8): "ByteStorage",
    np.dtype(np.bool_): "BoolStorage",
}
ALIGNMENT = 64


class _Global:
    """A ``module.name`` reference written as a pickle GLOBAL without importing it."""

    def __init__(self, module: str, name: str):
        self.module, self.name = module, name

    def __call__(self, *args):  # pickle requires reduce callables to be callable
        raise TypeError("a stand-in for a torch global; never called")


class _Storage:
    def __init__(self, key: str, array: np.ndarray, numel: int | None = None):
        self.key, self.array = key, array
        self.numel = array.size if numel is None else numel  # what the pickle declares


class Call:
    """Pickles as ``module.name(*args)`` without importing ``module``: a hostile payload."""

    def __init__(self, module: str, name: str, *args: Any):
        self.module, self.name, self.args = module, name, args

    def __reduce__(self):
        return _Global(self.module, self.name), self.args


class RawTensor:
    """A tensor with a chosen ``offset``/``size``/``stride`` over the flat storage ``data``, whose
    persistent id declares ``numel`` elements (default: what ``data`` holds)."""

    def __init__(self, data: np.ndarray, offset: int, size: tuple, stride: tuple, numel: int | None = None):
        self.data, self.offset, self.size, self.stride, self.numel = data, offset, size, stride, numel


class _Tensor:
    def __init__(self, storage: _Storage):
        self.storage = storage

    def __reduce__(self):
        a = self.storage.array
        stride = tuple(int(s) // a.itemsize for s in a.strides)
        hooks = collections.OrderedDict()
        return _Global("torch._utils", "_rebuild_tensor_v2"), (self.storage, 0, a.shape, stride, False, hooks)


class _Writer(pickle._Pickler):  # the pure-Python pickler lets GLOBAL be written for absent modules
    dispatch: ClassVar[dict] = dict(pickle._Pickler.dispatch)

    def _save_global_ref(self, obj: _Global) -> None:
        self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode("ascii"))
        self.memoize(obj)

    dispatch[_Global] = _save_global_ref

    def persistent_id(self, obj):
        if isinstance(obj, _Storage):
            return ("storage", _Global("torch", _STORAGE_TYPES[obj.array.dtype]), obj.key, "cpu", obj.numel)
        return None


def _tensors(obj: Any, storages: list[_Storage]) -> Any:
    """``obj`` with every NumPy array replaced by a :class:`_Tensor` over a new storage."""
    if isinstance(obj, np.ndarray):
        storage = _Storage(str(len(storages)), np.array(obj, dtype=obj.dtype.newbyteorder("<"), order="C"))
        storages.append(storage)
        return _Tensor(storage)
    if isinstance(obj, RawTensor):
        storage = _Storage(str(len(storages)), np.ascontiguousarray(obj.data).ravel(), obj.numel)
        storages.append(storage)
        hooks = collections.OrderedDict()
        return Call("torch._utils", "_rebuild_tensor_v2", storage, obj.offset, obj.size, obj.stride, False, hooks)
    if isinstance(obj, dict):
        return type(obj)((k, _tensors(v, storages)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(_tensors(v, storages) for v in obj)
    return obj


def _write_aligned(archive: zipfile.ZipFile, name: str, data: bytes) -> None:
    """A stored entry whose data starts on a multiple of ALIGNMENT (padding in the extra field)."""
    info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_STORED
    offset = archive.fp.tell() + 30 + len(name.encode()) + 4
    pad = -offset % ALIGNMENT
    info.extra = struct.pack("<HH", 0x4246, pad) + b"Z" * pad  # "FB", as torch's writer uses
    archive.writestr(info, data)


def save(obj: Any, path: str | os.PathLike, entries: dict[str, bytes] | None = None) -> None:
    """``torch.save(obj, path)`` for plain containers, numbers, strings and NumPy arrays
    (and :class:`Call` / :class:`RawTensor`); ``entries``: extra raw zip entries."""
    path = os.fspath(path)
    name = os.path.splitext(os.path.basename(path))[0] or "archive"
    storages: list[_Storage] = []
    converted = _tensors(obj, storages)
    buf = io.BytesIO()
    _Writer(buf, protocol=2).dump(converted)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        _write_aligned(archive, f"{name}/data.pkl", buf.getvalue())
        _write_aligned(archive, f"{name}/.format_version", b"1")
        _write_aligned(archive, f"{name}/.storage_alignment", str(ALIGNMENT).encode())
        _write_aligned(archive, f"{name}/byteorder", b"little")
        for s in storages:
            _write_aligned(archive, f"{name}/data/{s.key}", s.array.tobytes())
        _write_aligned(archive, f"{name}/version", b"3\n")
        for entry, data in (entries or {}).items():
            _write_aligned(archive, entry, data)


def set_declared_size(path: str | os.PathLike, entry: str, size: int) -> None:
    """Rewrite the uncompressed size that the zip's central directory declares for ``entry``."""
    with open(path, "rb") as f:
        raw = bytearray(f.read())
    name = entry.encode()
    at = raw.find(b"PK\x01\x02")  # the first central directory header
    while at >= 0:
        name_len = struct.unpack_from("<H", raw, at + 28)[0]
        if raw[at + 46:at + 46 + name_len] == name:
            struct.pack_into("<I", raw, at + 24, size)
            with open(path, "wb") as f:
                f.write(bytes(raw))
            return
        at = raw.find(b"PK\x01\x02", at + 4)
    raise KeyError(entry)
