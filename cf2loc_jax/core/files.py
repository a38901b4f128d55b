"""Small file helpers shared by the layers above (checksums of weights files and cache shards)."""

from __future__ import annotations

import hashlib


def sha256_file(path: str, chunk: int = 1 << 22) -> str:
    """The hex sha256 of a file's bytes, read in ``chunk``-byte blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
