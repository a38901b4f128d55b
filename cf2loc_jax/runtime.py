"""Process-wide JAX settings for the command-line tools (never applied on import).

XLA's CPU compiler takes tens of seconds for the training step, so the CLIs keep compiled
programs in JAX's persistent compilation cache: a resumed run, ``evaluate`` after ``train`` or
a second ``localize`` skip compiles they have done before. ``CF2LOC_XLA_CACHE`` sets the folder
(default ``~/.cache/cf2loc_jax/xla``); an empty value turns the cache off.
"""

from __future__ import annotations

import os

import jax

DEFAULT_CACHE = os.path.join("~", ".cache", "cf2loc_jax", "xla")
MIN_COMPILE_SECONDS = 1.0  # cache only compiles that cost at least this much


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Turn on the persistent compilation cache in ``path`` (or ``$CF2LOC_XLA_CACHE``)."""
    path = os.environ.get("CF2LOC_XLA_CACHE", DEFAULT_CACHE) if path is None else path
    if not path:
        return None
    path = os.path.expanduser(path)
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return path
