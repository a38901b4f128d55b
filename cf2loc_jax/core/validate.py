"""Shared checks of user input: numbers, output paths, config values. Each failure is one
:class:`~cf2loc_jax.core.errors.InputError` line (exit 2 through ``@cli``), never a traceback later.

Every CLI calls these instead of its own copy, so a class of bad input (a NaN flag, an output
path under a file, an override that makes the optimiser diverge) is refused the same way
everywhere.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from typing import Any, Callable, Iterable, Sequence

import ml_collections

from cf2loc_jax.core.errors import InputError

# --------------------------------------------------------------------------- numbers


def finite(value: float, name: str) -> float:
    """``value`` as a float when it is a finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{name} must be a finite number, got {value}")
    return v


def positive(value: float, name: str) -> float:
    """``value`` as a float when it is finite and > 0."""
    v = finite(value, name)
    if v <= 0:
        raise InputError(f"{name} must be positive, got {value}")
    return v


def at_least(value: int, minimum: int, name: str) -> int:
    """An integer flag ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def int_list(what: str, minimum: int, example: str) -> Callable[[str], tuple[int, ...]]:
    """An argparse ``type``: ``"5,1,2"`` -> sorted distinct ints, each at least ``minimum``
    (argparse turns the ``ArgumentTypeError`` into one line naming the flag, exit 2)."""

    def parse(text: str) -> tuple[int, ...]:
        try:
            values = sorted({int(v) for v in text.split(",")})
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of {what}, "
                                             f"e.g. {example}") from None
        if not values or values[0] < minimum:
            raise argparse.ArgumentTypeError(f"{text!r}: every one of the {what} must be at least {minimum}")
        return tuple(values)

    return parse


def finite_all(values: Iterable[float], name: str) -> list[float]:
    return [finite(v, name) for v in values]


# --------------------------------------------------------------------------- output paths


def _nearest_existing(path: str) -> str:
    p = os.path.abspath(path)
    while not os.path.exists(p):
        parent = os.path.dirname(p)
        if parent == p:
            break
        p = parent
    return p


def _probe_writable(folder: str, flag: str, path: str) -> None:
    """Create (and delete) a file in ``folder``: permission bits say nothing for root, read-only
    mounts or pseudo file systems (``/proc``, ``/sys``), so only a real write tells."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise InputError(f"{flag}: cannot write in {folder} ({e.strerror or e})", path) from None


def _check_parent(path: str, flag: str) -> None:
    """The nearest existing ancestor of ``path`` is a folder we can write in."""
    anchor = _nearest_existing(os.path.dirname(os.path.abspath(path)) or ".")
    if not os.path.isdir(anchor):
        raise InputError(f"{flag}: {anchor} is a file, so nothing can be created under it", path)
    _probe_writable(anchor, flag, path)


def output_file(path: str, flag: str, inputs: Sequence[str] = ()) -> str:
    """A file the command will write: not a folder, not one of its ``inputs``, creatable."""
    if os.path.isdir(path):
        raise InputError(f"{flag} is a folder; give a file name", path)
    for other in inputs:
        if os.path.exists(path) and os.path.exists(other) and os.path.samefile(path, other):
            raise InputError(f"{flag} is the input {other}; it would be overwritten", path)
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise InputError(f"{flag}: no permission to overwrite it", path)
    _check_parent(path, flag)
    return path


def output_dir(path: str, flag: str, must_be_empty: bool = False,
               replaceable: Callable[[str], bool] | None = None, overwrite: bool = False) -> str:
    """A folder the command will write into: not a file, creatable, writable.

    ``must_be_empty``: an existing non-empty folder is refused unless ``overwrite`` is given
    and ``replaceable(path)`` says it is something this tool wrote (never a stranger's folder).
    """
    if os.path.exists(path) and not os.path.isdir(path):
        raise InputError(f"{flag} exists and is a file, not a folder", path)
    if os.path.isdir(path):
        _probe_writable(path, flag, path)
        if must_be_empty and os.listdir(path):
            if not overwrite:
                raise InputError(f"exists and is not empty (pass --overwrite to replace it; {flag})", path)
            if replaceable is not None and not replaceable(path):
                raise InputError(f"{flag} exists and was not written by this tool; --overwrite only replaces "
                                 "what it wrote (move the folder away)", path)
    else:
        _check_parent(path, flag)
    return path


# --------------------------------------------------------------------------- configs

POSITIVE, NON_NEGATIVE, AT_LEAST_ONE, UNIT_OPEN = "> 0", ">= 0", ">= 1", "in [0, 1)"
_RULES: dict[str, Callable[[Any], bool]] = {
    POSITIVE: lambda v: v > 0,
    NON_NEGATIVE: lambda v: v >= 0,
    AT_LEAST_ONE: lambda v: v >= 1,
    UNIT_OPEN: lambda v: 0 <= v < 1,
}
# config key -> rule; keys absent from a config are skipped (stage-2 configs have their own).
CONFIG_RANGES: dict[str, str] = {
    "optim.lr": POSITIVE, "optim.min_lr": NON_NEGATIVE, "optim.weight_decay": NON_NEGATIVE,
    "optim.b1": UNIT_OPEN, "optim.b2": UNIT_OPEN, "optim.eps": POSITIVE, "optim.grad_clip": POSITIVE,
    "optim.warmup_steps": NON_NEGATIVE,
    "diffusion.train_steps": AT_LEAST_ONE, "diffusion.cosine_s": POSITIVE, "diffusion.train_particles": AT_LEAST_ONE,
    "diffusion.sample_particles": AT_LEAST_ONE, "diffusion.sample_steps": AT_LEAST_ONE,
    "diffusion.theta_loss_weight": NON_NEGATIVE,
    "modes.k": AT_LEAST_ONE, "modes.sigma_m": POSITIVE, "modes.sigma_deg": POSITIVE, "modes.iters": NON_NEGATIVE,
    "modes.nms_radius_m": NON_NEGATIVE, "modes.nms_radius_deg": NON_NEGATIVE,
    "train.epochs": AT_LEAST_ONE, "train.max_steps": NON_NEGATIVE, "train.num_devices": NON_NEGATIVE,
    "train.log_every_steps": AT_LEAST_ONE, "train.eval_every_steps": NON_NEGATIVE,
    "train.checkpoint_every_steps": AT_LEAST_ONE, "train.keep_checkpoints": AT_LEAST_ONE,
    "train.val_batch_size": AT_LEAST_ONE, "train.val_max_queries": NON_NEGATIVE,
    "train.depth_loss_weight": NON_NEGATIVE,
    "eval.batch_size": AT_LEAST_ONE, "eval.max_queries": NON_NEGATIVE,
    "data.batch_size": AT_LEAST_ONE, "data.num_workers": NON_NEGATIVE, "data.map_cache_size": AT_LEAST_ONE,
    "dataset.resolution": NON_NEGATIVE,
}


def _leaves(config: ml_collections.ConfigDict, prefix: str = "") -> Iterable[tuple[str, Any]]:
    for k, v in config.items():
        if isinstance(v, ml_collections.ConfigDict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _numbers(value: Any) -> Iterable[float]:
    if isinstance(value, bool):
        return
    if isinstance(value, (int, float)):
        yield value
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from _numbers(v)


def check_config(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Refuse non-finite numbers anywhere and out-of-range values of :data:`CONFIG_RANGES`."""
    values = dict(_leaves(config))
    for key, value in values.items():
        for v in _numbers(value):
            if isinstance(v, float) and not math.isfinite(v):
                raise InputError(f"config.{key} must be a finite number, got {value!r}")
    for key, rule in CONFIG_RANGES.items():
        v = values.get(key)
        if v is None or isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if not _RULES[rule](v):
            raise InputError(f"config.{key} must be {rule}, got {v!r}")
    steps, train_steps = values.get("diffusion.sample_steps"), values.get("diffusion.train_steps")
    if isinstance(steps, int) and isinstance(train_steps, int) and steps > train_steps:
        raise InputError(f"config.diffusion.sample_steps ({steps}) exceeds config.diffusion.train_steps ({train_steps})")
    return config
