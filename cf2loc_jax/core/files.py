"""Small file helpers shared by the layers above (checksums of weights files and cache shards;
a folder's outputs replaced as one generation)."""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
from typing import Iterator, Sequence

STAGING = ".part"  # the folder inside an output folder where a run's outputs are written first


def sha256_file(path: str, chunk: int = 1 << 22) -> str:
    """The hex sha256 of a file's bytes, read in ``chunk``-byte blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def one_generation(out_dir: str, names: Sequence[str]) -> Iterator[str]:
    """Replace the outputs ``names`` of ``out_dir`` together: yields a staging folder
    (``out_dir/.part``) to write them in under their own names; when the block ends, the previous
    run's ``names`` are removed from ``out_dir`` (the last first) and the staged ones renamed into
    place (in ``names``' order). Whatever stops it (an error, Ctrl-C) removes the staging folder: a
    run stopped while computing leaves the previous outputs whole, one stopped while renaming only
    some of its own; never files of two runs. ``out_dir``, when this made it, goes too unless the
    block ended. (A killed run can leave the staging folder; the next run starts it afresh.)"""
    stage = os.path.join(out_dir, STAGING)
    made = not os.path.isdir(out_dir)
    shutil.rmtree(stage, ignore_errors=True)
    os.makedirs(stage)
    try:
        yield stage
        made = False
        for name in reversed(names):
            with contextlib.suppress(FileNotFoundError):
                os.remove(os.path.join(out_dir, name))
        for name in names:
            if os.path.exists(os.path.join(stage, name)):
                os.replace(os.path.join(stage, name), os.path.join(out_dir, name))
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        if made:
            with contextlib.suppress(OSError):
                os.rmdir(out_dir)
