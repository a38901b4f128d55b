"""Read PyTorch ``torch.save`` files (zip format) into NumPy, without PyTorch.

A checkpoint is a zip archive holding ``<name>/data.pkl`` and one raw little-endian storage per
tensor under ``<name>/data/<key>``. This reader is the door through which strangers' files come
in, so it trusts nothing in them:

* the zip: every entry name must be a plain relative path (no ``..``, no absolute or drive
  paths, no backslashes); every entry's declared size is bounded (``MAX_ENTRY_BYTES``) and may
  not exceed ``MAX_COMPRESSION_RATIO`` times its compressed size (a zip bomb), and a stored
  entry must declare the size it occupies. Nothing is ever extracted to disk.
* the pickle is read by the pure-Python unpickler with an allow-list of globals (the kinds of
  objects ``torch.load(weights_only=True)`` accepts: containers, tensors, parameters) and a
  ``BUILD`` opcode only for plain dict state on containers; any other global (``os.system``,
  ``builtins.eval``, ``subprocess.Popen``, ...) is refused before it is looked up, so no code
  of the file runs.
* every storage must hold at least its declared element count, and every tensor's size,
  stride and offset are checked against its storage *before* it is viewed (a tensor reaching
  past its buffer would otherwise read foreign memory).

Every failure is one :class:`~cf2loc_jax.core.errors.InputError` naming the file.
"""

from __future__ import annotations

import collections
import math
import os
import pickle
import zipfile
from typing import Any

import numpy as np

from cf2loc_jax.core.errors import InputError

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
MAX_ENTRY_BYTES = 16 << 30  # no real weights file has a single tensor storage over 16 GiB
MAX_PICKLE_BYTES = 256 << 20  # data.pkl holds only structure (tensors live in data/<key>)
MAX_COMPRESSION_RATIO = 100  # torch stores entries uncompressed; a deflated one may not be a bomb
MAX_TENSOR_DIMS = 64  # torch's own limit on tensor rank


class CheckpointError(pickle.UnpicklingError):
    """A refused construct inside the pickle (the message becomes the InputError's)."""


class _StorageType:
    """What ``torch.<X>Storage`` resolves to: only its element dtype is kept."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = np.dtype(_STORAGE_DTYPES[name])

    def __call__(self, *args):  # a storage type used as a callable in the pickle
        raise CheckpointError(f"torch.{self.name} may only appear in a storage reference")


def _check_int(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise CheckpointError(f"tensor {what} must be a non-negative integer, got {value!r}")
    return value


def _rebuild_tensor_v2(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    """A copy of the tensor ``(offset, size, stride)`` over ``storage``, checked before viewing."""
    if not isinstance(storage, np.ndarray) or storage.ndim != 1:
        raise CheckpointError("a tensor must be rebuilt from a storage reference")
    offset = _check_int(offset, "offset")
    if not isinstance(size, (tuple, list)) or not isinstance(stride, (tuple, list)):
        raise CheckpointError("tensor size and stride must be tuples")
    if len(size) != len(stride) or len(size) > MAX_TENSOR_DIMS:
        raise CheckpointError(f"tensor size {tuple(size)} and stride {tuple(stride)} do not match")
    size = tuple(_check_int(s, "size") for s in size)
    stride = tuple(_check_int(s, "stride") for s in stride)
    if math.prod(size) == 0:
        if offset > len(storage):
            raise CheckpointError(f"tensor offset {offset} lies past its storage of {len(storage)} elements")
        return np.zeros(size, dtype=storage.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))  # the highest element it reads
    if last >= len(storage):
        raise CheckpointError(f"tensor of size {size}, stride {stride}, offset {offset} reaches element {last} "
                              f"of a storage of {len(storage)} elements")
    itemsize = storage.dtype.itemsize
    return np.lib.stride_tricks.as_strided(
        storage[offset:], shape=size, strides=tuple(s * itemsize for s in stride), writeable=False
    ).copy()


def _rebuild_parameter(data, requires_grad=False, hooks=None, *args):
    if not isinstance(data, np.ndarray):
        raise CheckpointError("a parameter must wrap a tensor")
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
_BUILDABLE = (collections.OrderedDict,)  # torch's state_dict carries ``_metadata`` as BUILD state


class _Unpickler(pickle._Unpickler):  # the pure-Python unpickler: its opcodes can be restricted
    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, archive: zipfile.ZipFile, prefix: str, path: str):
        super().__init__(file)
        self._archive = archive
        self._prefix = prefix
        self._path = path
        self._storages: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if module == "torch" and name == "BFloat16Storage":
            raise CheckpointError("bfloat16 tensors are not supported")
        raise CheckpointError(f"refusing to load {module}.{name} (not a plain weights file)")

    def load_build(self):
        state = self.stack[-1]
        inst = self.stack[-2]
        if not (isinstance(inst, _BUILDABLE) and isinstance(state, dict)
                and all(isinstance(k, str) for k in state)):
            raise CheckpointError(f"refusing to set the state of a {type(inst).__name__} object")
        super().load_build()

    dispatch[pickle.BUILD[0]] = load_build

    def persistent_load(self, pid: Any):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise CheckpointError(f"unknown persistent id {pid!r:.80}")
        _, storage_type, key, _location, numel = pid
        if not isinstance(storage_type, _StorageType):
            raise CheckpointError("storage reference without a torch storage type")
        if not isinstance(key, str):
            raise CheckpointError(f"storage key must be a string, got {key!r:.40}")
        numel = _check_int(numel, "storage size")
        if key in self._storages:
            stored = self._storages[key]
            if stored.dtype != storage_type.dtype or len(stored) < numel:
                raise CheckpointError(f"storage {key} is referenced with two types or sizes")
            return stored[:numel]
        name = f"{self._prefix}data/{key}"
        _check_entry_name(name, self._path)
        try:
            info = self._archive.getinfo(name)
        except KeyError:
            raise CheckpointError(f"storage {name} is missing from the archive") from None
        dtype = storage_type.dtype.newbyteorder("<")
        need = numel * dtype.itemsize
        if info.file_size < need:
            raise CheckpointError(f"storage {name} holds {info.file_size} bytes, its tensor needs {need}")
        with self._archive.open(info) as f:
            raw = f.read(need)
        if len(raw) != need:
            raise CheckpointError(f"storage {name} is truncated ({len(raw)} of {need} bytes)")
        arr = np.frombuffer(raw, dtype=dtype)
        self._storages[key] = arr
        return arr


def _check_entry_name(name: str, path: str) -> None:
    parts = name.split("/")
    if (not name or name.startswith("/") or "\\" in name or ":" in parts[0] or "\x00" in name
            or any(p in ("..", ".") for p in parts)):
        raise InputError(f"zip entry {name!r:.80} is not a plain relative path (path traversal)", path)


def _check_archive(archive: zipfile.ZipFile, path: str) -> None:
    """Entry names and declared sizes, before anything is read."""
    for info in archive.infolist():
        _check_entry_name(info.filename, path)
        if info.file_size > MAX_ENTRY_BYTES:
            raise InputError(f"zip entry {info.filename} declares {info.file_size} bytes "
                             f"(more than {MAX_ENTRY_BYTES >> 30} GiB)", path)
        if info.compress_type == zipfile.ZIP_STORED:
            if info.file_size != info.compress_size:
                raise InputError(f"zip entry {info.filename} declares {info.file_size} bytes but stores "
                                 f"{info.compress_size}", path)
        elif info.file_size > MAX_COMPRESSION_RATIO * max(info.compress_size, 1):
            raise InputError(f"zip entry {info.filename} would expand {info.compress_size} bytes to "
                             f"{info.file_size} (a zip bomb?)", path)
        elif info.compress_type != zipfile.ZIP_DEFLATED:
            raise InputError(f"zip entry {info.filename} uses compression method {info.compress_type}; "
                             "PyTorch checkpoints are stored or deflated", path)


def load(path: str | os.PathLike) -> Any:
    """Load a ``torch.save`` zip file; tensors become NumPy arrays. Errors are InputError."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError("no such file", path)
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError):
        raise InputError("not a PyTorch zip checkpoint (legacy pre-1.6 format is not supported)", path) from None
    with archive:
        _check_archive(archive, path)
        names = archive.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if not pkl:
            raise InputError("zip archive has no data.pkl: not a PyTorch checkpoint", path)
        prefix = pkl[0][: -len("data.pkl")]
        info = archive.getinfo(pkl[0])
        if info.file_size > MAX_PICKLE_BYTES:
            raise InputError(f"data.pkl is {info.file_size} bytes (more than {MAX_PICKLE_BYTES >> 20} MiB)", path)
        try:
            if f"{prefix}byteorder" in names and archive.read(f"{prefix}byteorder") != b"little":
                raise InputError("big-endian checkpoints are not supported", path)
            with archive.open(info) as f:
                return _Unpickler(f, archive, prefix, path).load()
        except InputError:
            raise
        except CheckpointError as e:
            raise InputError(f"cannot read checkpoint: {e}", path) from None
        except RecursionError:
            raise InputError("cannot read checkpoint: the pickle nests too deeply", path) from None
        except MemoryError:
            raise InputError("cannot read checkpoint: it does not fit in memory", path) from None
        except Exception as e:  # anything else a crafted pickle or a damaged zip provokes
            raise InputError(f"cannot read checkpoint: damaged data.pkl or zip ({type(e).__name__}: {e})"[:300],
                             path) from None


def flat_state_dict(obj: Any, path: str | os.PathLike = "checkpoint") -> dict[str, np.ndarray]:
    """The ``state_dict`` of a Lightning checkpoint, or the object itself if it is one."""
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict) or not all(isinstance(v, np.ndarray) for v in sd.values()):
        raise InputError("no state_dict of tensors found", path)
    return dict(sd)
