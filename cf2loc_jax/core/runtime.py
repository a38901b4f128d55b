"""Process-wide settings for the command-line tools (never applied on import).

- Persistent compilation cache: XLA's CPU compiler takes tens of seconds for the training step,
  so the CLIs keep compiled programs on disk: a resumed run, ``evaluate`` after ``train`` or a
  second ``localize`` skip compiles they have done before. ``CF2LOC_XLA_CACHE`` sets the folder
  (default ``~/.cache/cf2loc_jax/xla``); an empty value turns the cache off.
- Allocator: XLA allocates its buffers on every call and glibc returns any buffer over 32 MiB
  to the kernel on ``free``, so each call page-faults its large buffers in again (the ViT's
  attention logits are 34 MiB per layer). Keeping freed memory mapped doubled the backbone's
  speed on the reference machine (bench/stage1.py). ``CF2LOC_TUNE_ALLOCATOR=0`` turns it off.
- XLA flags: XLA:CPU emits 256-bit vectors even where AVX-512 exists; 512-bit vectors make the
  denoiser ~10% faster. Only applied if set before JAX's backend starts (the CLIs do that first).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

import jax

DEFAULT_CACHE = os.path.join("~", ".cache", "cf2loc_jax", "xla")
MIN_COMPILE_SECONDS = 1.0  # cache only compiles that cost at least this much
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters
KEEP_BYTES = 1 << 30
TUNED_XLA_FLAGS = ("--xla_cpu_prefer_vector_width=512",)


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


def tune_allocator() -> bool:
    """Let glibc keep freed memory for reuse instead of unmapping it (process-wide).

    Raises the mmap and trim thresholds to 1 GiB: large buffers then come from the heap and
    stay mapped after ``free``, so the next call reuses them without page faults. Costs no more
    memory than the peak the process reaches anyway. Returns whether glibc accepted.
    """
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(M_MMAP_THRESHOLD, ctypes.c_int(KEEP_BYTES)) == 1
        return ok and libc.mallopt(M_TRIM_THRESHOLD, ctypes.c_int(KEEP_BYTES)) == 1
    except (OSError, AttributeError):
        return False


def merge_xla_flags(current: str, flags: tuple[str, ...] = TUNED_XLA_FLAGS) -> str:
    """``current`` (an ``XLA_FLAGS`` value) plus those of ``flags`` that it does not set already."""
    kept = current.split()
    names = {f.split("=", 1)[0] for f in kept}
    return " ".join(kept + [f for f in flags if f.split("=", 1)[0] not in names])


def add_xla_flags(flags: tuple[str, ...] = TUNED_XLA_FLAGS) -> None:
    """Append ``flags`` to ``$XLA_FLAGS`` unless the user set the same flag already."""
    os.environ["XLA_FLAGS"] = merge_xla_flags(os.environ.get("XLA_FLAGS", ""), flags)


def configure_cli() -> None:
    """What every ``python -m cf2loc_jax.*`` tool does before its first JAX computation
    (including: orbax's absl warnings about checkpoint metadata it writes lazily are not shown;
    our own one-line warnings and errors are)."""
    from absl import logging as absl_logging  # orbax logs through absl

    absl_logging.set_verbosity(absl_logging.ERROR)
    add_xla_flags()
    if os.environ.get("CF2LOC_TUNE_ALLOCATOR", "1") != "0":
        tune_allocator()
    enable_compilation_cache()
