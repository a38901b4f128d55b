"""A store of per-frame features of the frozen image path, read by frame id (``data.feature_cache``).

What the first trained layer consumes never changes while the photo path is frozen and the photos
are not augmented (the rot90 augmentation turns the map and the pose, never the photo), so it is
computed once per photo (:mod:`cf2loc_jax.training.cache` builds it) and training reads it instead
of the photo. On disk::

    DIR/cache.json                               # format, fingerprint, shape, dtype, shards + sha256
    DIR/<split>/features-00000.array_record      # frames [0, S) of the split in frame-id order, one record each
    DIR/<split>/features-00001.array_record      # frames [S, 2S) ...

`array_record <https://github.com/google/array_record>`_ is grain's own random-access format (grain
reads it natively, it streams sequentially and reads one record by index without scanning), one
record per frame holding the raw bytes of a ``shape`` array (bf16 as its 16-bit pattern). A shard is
written to a temporary name, flushed and renamed, then entered in ``cache.json`` (itself replaced
atomically): a build that stops (killed, disk full) leaves only complete shards, and the next build
resumes after them. Opening checks every listed shard's size, record count and record size (a
truncated shard is an error); :meth:`FeatureStore.verify` and the training stream
(``split(..., verify=True)``) also check the sha256 (a swapped or altered shard is refused before
the first step), and a rebuild rewrites every shard whose sha256 differs.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from typing import Any

import ml_dtypes
import numpy as np

from cf2loc_jax.core.errors import InputError
from cf2loc_jax.core.files import sha256_file

FORMAT = "cf2loc-feature-cache"
VERSION = 1
MANIFEST = "cache.json"
DTYPES = {"float32": np.float32, "bfloat16": ml_dtypes.bfloat16}
# The batch field a cached feature replaces the photo with, per stage: stage 1 reads the backbone's
# features on the token grid, the refiner the frozen stage-1 image tokens.
FIELDS = {1: "image_grid", 2: "image_tokens"}
# What a damaged shard's error says to do: a rebuild into the same folder rewrites it.
REPAIR = "rerun the same python -m cf2loc_jax.cache build to rewrite it"


def shard_name(index: int) -> str:
    return f"features-{index:05d}.array_record"


def _write_json_atomic(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:  # failed or stopped: no half-written manifest is left
        if os.path.exists(tmp):
            os.remove(tmp)


def read_manifest(root: str) -> dict:
    """``root/cache.json`` (one line, exit 2, for a folder that is not a feature cache)."""
    path = os.path.join(root, MANIFEST)
    if not os.path.isfile(path):
        raise InputError("not a feature cache (no cache.json; build one with python -m cf2loc_jax.cache build)", root)
    try:
        with open(path) as f:
            m = json.load(f)
    except (OSError, ValueError) as e:
        raise InputError(f"unreadable cache manifest ({e})", path) from None
    if not isinstance(m, dict) or m.get("format") != FORMAT or m.get("version") != VERSION:
        raise InputError(f"not a {FORMAT} v{VERSION} manifest", path)
    if not isinstance(m.get("fingerprint"), dict) or not m["fingerprint"]:
        raise InputError("the cache has no fingerprint: rebuild it", path)
    shape = m.get("shape")
    if (m.get("dtype") not in DTYPES or not isinstance(shape, list) or not shape
            or not all(_is_int(x) and x >= 1 for x in shape)):
        raise InputError(f"bad dtype or shape in the manifest ({m.get('dtype')!r}, {m.get('shape')!r})", path)
    splits = m.get("splits", {})
    if not isinstance(splits, dict):
        raise InputError(f"bad splits in the manifest (a {type(splits).__name__}, not an object)", path)
    for split, entry in splits.items():
        _check_entry(split, entry, path)
    return m


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_entry(split: str, entry: Any, path: str) -> None:
    """One split of the manifest has the fields the store reads, of the right kinds and consistent."""
    def bad(what: str):
        return InputError(f"split {split!r} of the manifest: {what}", path)

    if not isinstance(entry, dict):
        raise bad("not an object")
    for key in ("num_frames", "shard_size"):
        if not _is_int(entry.get(key)) or entry[key] < (1 if key == "shard_size" else 0):
            raise bad(f"{key} must be a {'positive' if key == 'shard_size' else 'non-negative'} integer, "
                      f"got {entry.get(key)!r}")
    shards = entry.get("shards")
    if not isinstance(shards, list):
        raise bad(f"no list of shards (got {shards!r})")
    total = -(-entry["num_frames"] // entry["shard_size"])
    if len(shards) > total:
        raise bad(f"{len(shards)} shards listed for {entry['num_frames']} frames in shards of {entry['shard_size']}")
    if not isinstance(entry.get("complete", False), bool):
        raise bad(f"complete must be true or false, got {entry.get('complete')!r}")
    if entry.get("complete") and len(shards) != total:
        raise bad(f"marked complete with {len(shards)} of {total} shards")
    for k, sh in enumerate(shards):
        if not isinstance(sh, dict) or sh.get("file") != shard_name(k):
            raise bad(f"shard {k} must be an entry for {shard_name(k)}, got {sh!r:.80}")
        lo, hi = k * entry["shard_size"], min((k + 1) * entry["shard_size"], entry["num_frames"])
        if (not _is_int(sh.get("bytes")) or sh["bytes"] < 0 or not isinstance(sh.get("sha256"), str)
                or sh.get("frames") != [lo, hi]):
            raise bad(f"shard {sh['file']} needs bytes (an integer), sha256 (a string) and frames [{lo}, {hi}], "
                      f"got {sh.get('bytes')!r}, {sh.get('sha256')!r:.70}, {sh.get('frames')!r:.40}")


def frames_sha256(ds) -> str:
    """A :class:`~cf2loc_jax.data.layouts.FrameDataset` split's frames in order: their paths
    relative to the dataset root and their file sizes (a re-rendered set of the same names and
    sizes is not told apart)."""
    h = hashlib.sha256()
    for scene in ds.scenes:
        for p in scene.image_paths:
            h.update(f"{os.path.relpath(p, ds.root)}:{os.path.getsize(p)}\n".encode())
    return h.hexdigest()


def fingerprint_differences(saved: dict, expected: dict) -> list[str]:
    """``"field: cache X, now Y"`` for every fingerprint field that differs."""
    keys = sorted(set(saved) | set(expected))
    return [f"{k}: cache {saved.get(k)!r}, now {expected.get(k)!r}" for k in keys if saved.get(k) != expected.get(k)]


class SplitFeatures:
    """Random access to one split's features: ``reader[frame_id] -> np.ndarray`` (``shape``, float32).

    Picklable (grain workers open their own readers on first use)."""

    def __init__(self, root: str, split: str, entry: dict, shape: tuple[int, ...], dtype: str):
        self.root, self.split = root, split
        self.num_frames = int(entry["num_frames"])
        self.shard_size = int(entry["shard_size"])
        self.shards = list(entry["shards"])
        self.shape, self.dtype = tuple(shape), dtype
        self._readers: dict[int, Any] = {}

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_readers"}

    def __setstate__(self, state):
        self.__dict__.update(state, _readers={})

    def __len__(self) -> int:
        return self.num_frames

    def path(self, shard: int) -> str:
        return os.path.join(self.root, self.split, self.shards[shard]["file"])

    def __getitem__(self, frame_id: int) -> np.ndarray:
        from array_record.python.array_record_module import ArrayRecordReader

        i = int(frame_id)
        if not 0 <= i < self.num_frames:
            raise InputError(f"frame {i} is not in the cache's {self.split} split ({self.num_frames} frames)", self.root)
        s, r = divmod(i, self.shard_size)
        reader = self._readers.get(s)
        if reader is None:
            reader = self._readers[s] = ArrayRecordReader(self.path(s), "readahead_buffer_size:0")
        try:
            (raw,) = reader.read([r])
        except Exception as e:  # a shard changed after it was opened: riegeli's hash mismatch
            raise InputError(f"unreadable cache shard ({str(e).splitlines()[0][:120]}): {REPAIR}", self.path(s)) from None
        out = np.frombuffer(raw, DTYPES[self.dtype])
        if out.size != int(np.prod(self.shape)):
            raise InputError(f"frame {i}: record of {out.size} values, expected shape {self.shape}", self.path(s))
        return out.reshape(self.shape).astype(np.float32)


class FeatureStore:
    """An opened, complete cache (see the module docstring): fingerprint, shape, dtype and splits."""

    def __init__(self, root: str, manifest: dict):
        self.root, self.manifest = root, manifest
        self.fingerprint: dict = manifest["fingerprint"]
        self.shape = tuple(int(x) for x in manifest["shape"])
        self.dtype: str = manifest["dtype"]

    @classmethod
    def open(cls, root: str) -> "FeatureStore":
        """Open ``root``; every split listed must be complete and every shard the size it was written."""
        from array_record.python.array_record_module import ArrayRecordReader

        m = read_manifest(root)
        for split, entry in m.get("splits", {}).items():
            if not entry.get("complete"):
                raise InputError(f"split {split} of the cache is incomplete: rerun the build to finish it", root)
            for k, sh in enumerate(entry["shards"]):
                path = os.path.join(root, split, sh["file"])
                if not os.path.isfile(path):
                    raise InputError(f"missing cache shard {sh['file']} of split {split}: {REPAIR}", path)
                if os.path.getsize(path) != sh["bytes"]:
                    raise InputError(f"truncated or changed cache shard ({os.path.getsize(path)} bytes, "
                                     f"written {sh['bytes']}): {REPAIR}", path)
                want = min(entry["shard_size"], entry["num_frames"] - k * entry["shard_size"])
                try:
                    n = ArrayRecordReader(path).num_records()
                except Exception as e:  # the reader's own errors (a corrupt footer) are not Python ones
                    raise InputError(f"unreadable cache shard ({str(e).splitlines()[0][:120]}): {REPAIR}",
                                     path) from None
                if n != want:
                    raise InputError(f"cache shard holds {n} frames, expected {want}: {REPAIR}", path)
                size = int(np.prod(m["shape"])) * np.dtype(DTYPES[m["dtype"]]).itemsize
                try:
                    got = len(ArrayRecordReader(path, "readahead_buffer_size:0").read([0])[0]) if n else size
                except Exception as e:
                    raise InputError(f"unreadable cache shard ({str(e).splitlines()[0][:120]}): {REPAIR}",
                                     path) from None
                if got != size:
                    raise InputError(f"cache shard records are {got} bytes, the manifest's shape {m['shape']} of "
                                     f"{m['dtype']} is {size} bytes: the manifest does not describe these features",
                                     path)
        return cls(root, m)

    def require(self, expected: dict) -> None:
        """Refuse a cache built from other weights, image size, token grid or dataset."""
        differ = fingerprint_differences(self.fingerprint, expected)
        if differ:
            raise InputError("the feature cache was built for something else (" + "; ".join(differ)
                             + "): rebuild it for this config", self.root)

    def split(self, name: str, num_frames: int | None = None, frames_sha256: str | None = None,
              verify: bool = False) -> SplitFeatures:
        """The reader of split ``name``; ``num_frames`` and ``frames_sha256`` (the dataset's) must match;
        ``verify``: every shard's sha256 too (the first that differs is one line)."""
        entry = self.manifest.get("splits", {}).get(name)
        if entry is None:
            raise InputError(f"the feature cache has no {name} split (it has {sorted(self.manifest.get('splits', {}))}): "
                             f"build it with --split {name}", self.root)
        if num_frames is not None and entry["num_frames"] != num_frames:
            raise InputError(f"the cache's {name} split has {entry['num_frames']} frames, the dataset {num_frames}",
                             self.root)
        if frames_sha256 is not None and entry.get("frames_sha256") != frames_sha256:
            raise InputError(f"the cache's {name} split was built from other frames (paths or file sizes differ): "
                             "rebuild it for this dataset", self.root)
        if verify:
            bad = self.verify([name])
            if bad:
                raise InputError(f"{bad[0]} ({len(bad)} of {len(entry['shards'])} shards of the {name} split "
                                 f"differ: swapped, altered or rewritten since the build): {REPAIR}",
                                 self.root)
        return SplitFeatures(self.root, name, entry, self.shape, self.dtype)

    def bytes_per_frame(self) -> float:
        """Disk per frame (shards over frames, every split)."""
        sizes = [(sh["bytes"], sh["frames"][1] - sh["frames"][0]) for e in self.manifest.get("splits", {}).values()
                 for sh in e["shards"]]
        return sum(b for b, _ in sizes) / max(sum(n for _, n in sizes), 1)

    def verify(self, splits: list[str] | None = None) -> list[str]:
        """Every shard's sha256 (of ``splits``, default all) against the manifest; returns the
        problems (empty when sound)."""
        problems = []
        for split, entry in self.manifest.get("splits", {}).items():
            if splits is not None and split not in splits:
                continue
            for sh in entry["shards"]:
                path = os.path.join(self.root, split, sh["file"])
                if sha256_file(path) != sh["sha256"]:
                    problems.append(f"{path}: sha256 differs from the manifest")
        return problems


def _only_cache_files(root: str) -> bool:
    """``root`` holds only what a build writes: the manifest (and its temporary) and split folders
    of shards."""
    for name in os.listdir(root):
        full = os.path.join(root, name)
        if name in (MANIFEST, MANIFEST + ".tmp") and os.path.isfile(full):
            continue
        if not os.path.isdir(full) or not all(f.startswith("features-") and f.endswith((".array_record", ".tmp"))
                                              for f in os.listdir(full)):
            return False
    return True


class StoreWriter:
    """Builds (or resumes) a cache: :meth:`pending` says which shards of a split are still to
    write, :meth:`write_shard` writes one atomically and records it."""

    def __init__(self, root: str, fingerprint: dict, shape: tuple[int, ...], dtype: str, shard_size: int):
        if dtype not in DTYPES:
            raise InputError(f"cache dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
        self.root = root
        os.makedirs(root, exist_ok=True)
        path = os.path.join(root, MANIFEST)
        m = None
        if os.path.exists(path):
            try:
                m = read_manifest(root)
            except InputError as e:
                if not _only_cache_files(root):
                    raise
                # A damaged manifest of a folder that holds nothing but a cache's files: the shards
                # cannot be trusted without it, so the cache is built anew over them.
                print(f"warning: {e}; building the cache anew", file=sys.stderr)
        if m is not None:
            differ = fingerprint_differences(m["fingerprint"], fingerprint)
            if m["shape"] != list(shape) or m["dtype"] != dtype:
                differ.append(f"shape/dtype: cache {m['shape']}/{m['dtype']}, now {list(shape)}/{dtype}")
            if differ:
                raise InputError("the folder holds a feature cache of something else (" + "; ".join(differ)
                                 + "): use another --out", root)
        elif not os.path.exists(path) and os.listdir(root):
            raise InputError("--out is a non-empty folder that is not a feature cache", root)
        else:
            m = {"format": FORMAT, "version": VERSION, "fingerprint": fingerprint, "shape": list(shape),
                 "dtype": dtype, "splits": {}}
        self.manifest = m
        self.shard_size = shard_size

    def _save(self) -> None:
        _write_json_atomic(os.path.join(self.root, MANIFEST), self.manifest)

    def begin(self, split: str, num_frames: int, frames_sha256: str) -> list[int]:
        """Start or resume ``split``; returns the indices of the shards still to write."""
        entry = self.manifest["splits"].get(split)
        if entry is not None and (entry["num_frames"] != num_frames or entry["shard_size"] != self.shard_size
                                  or entry["frames_sha256"] != frames_sha256):
            raise InputError(f"the cache's {split} split was started from other frames or shards ({entry['num_frames']} "
                             f"frames in shards of {entry['shard_size']}, now {num_frames} in {self.shard_size}): "
                             "use another --out", self.root)
        if entry is None:
            entry = self.manifest["splits"][split] = {"num_frames": num_frames, "shard_size": self.shard_size,
                                                      "frames_sha256": frames_sha256, "shards": [], "complete": False}
            self._save()
        os.makedirs(os.path.join(self.root, split), exist_ok=True)
        total = -(-num_frames // self.shard_size)
        # Keep the written shards up to the first one that is gone, not the size it was written or
        # not its sha256 (swapped, altered): it and those after it are written again.
        for k, sh in enumerate(entry["shards"]):
            path = os.path.join(self.root, split, sh["file"])
            if (not os.path.isfile(path) or os.path.getsize(path) != sh["bytes"]
                    or sha256_file(path) != sh["sha256"]):
                del entry["shards"][k:]
                break
        entry["complete"] = len(entry["shards"]) == total
        self._save()
        return list(range(len(entry["shards"]), total))

    def write_shard(self, split: str, index: int, features: np.ndarray) -> None:
        """Write shard ``index`` of ``split`` (``features [n, *shape]``, float32) and record it."""
        from array_record.python.array_record_module import ArrayRecordWriter

        entry = self.manifest["splits"][split]
        if index != len(entry["shards"]):
            raise ValueError(f"shards are written in order: expected {len(entry['shards'])}, got {index}")
        want = (min(self.shard_size, entry["num_frames"] - index * self.shard_size), *self.manifest["shape"])
        if tuple(np.shape(features)) != want:
            raise ValueError(f"shard {index} of {split} needs features of shape {want}, got {np.shape(features)}")
        path = os.path.join(self.root, split, shard_name(index))
        tmp = path + ".tmp"
        data = np.ascontiguousarray(np.asarray(features, np.float32).astype(DTYPES[self.manifest["dtype"]]))
        try:
            w = ArrayRecordWriter(tmp, "group_size:1")
            for row in data:
                w.write(row.tobytes())
            w.close()
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except Exception as e:  # a full disk: OSError from Python, array_record's own error from the writer
            why = e.strerror if isinstance(e, OSError) and e.strerror else str(e).splitlines()[0][:120]
            raise InputError(f"could not write a cache shard ({why}); the shards written so far are kept: "
                             "free space and rerun the build to resume", path) from None
        finally:  # failed or stopped (Ctrl-C): no half-written shard is left
            if os.path.exists(tmp):
                os.remove(tmp)
        entry["shards"].append({"file": shard_name(index), "bytes": os.path.getsize(path), "sha256": sha256_file(path),
                                "frames": [index * self.shard_size, index * self.shard_size + len(data)]})
        entry["complete"] = len(entry["shards"]) == -(-entry["num_frames"] // self.shard_size)
        try:
            self._save()
        except OSError as e:  # the shard is harmless: the next build rewrites it
            raise InputError(f"could not update the cache manifest ({e.strerror or e}); free space and rerun the "
                             "build to resume", os.path.join(self.root, MANIFEST)) from None
