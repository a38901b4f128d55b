"""Experiment configs: a Python file per experiment with ``get_config()`` (big_vision style).

``load(path, overrides)`` imports the file, calls ``get_config()`` and applies command-line
overrides ``--config.a.b=value``. Values are parsed as YAML scalars/lists and must keep the
field's type; an unknown key, a wrong type, a non-finite number or a value out of its range
(:func:`cf2loc_jax.core.validate.check_config`) is an :class:`InputError` (one line, exit 2).
"""

from __future__ import annotations

import difflib
import importlib.util
import inspect
import json
import os
from typing import Any, Iterable

import ml_collections
import yaml

from cf2loc_jax.core import validate
from cf2loc_jax.core.errors import InputError

def load_file(path: str | os.PathLike, arg: str | None = None) -> ml_collections.ConfigDict:
    """Import a config file and return ``get_config(arg)`` (or ``get_config()``)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError("config file not found", path)
    spec = importlib.util.spec_from_file_location(f"_cf2loc_config_{abs(hash(path))}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)  # type: ignore[union-attr]
    except Exception as e:  # a broken config file is the user's input
        raise InputError(f"cannot import config: {type(e).__name__}: {e}", path)
    if not callable(getattr(module, "get_config", None)):
        raise InputError("config file has no get_config()", path)
    if arg is not None:
        try:
            inspect.signature(module.get_config).bind(arg)
        except TypeError:
            raise InputError(f"get_config() takes no argument, but {path}:{arg} passes {arg!r}", path) from None
        except ValueError:
            pass  # no signature to inspect: let the call decide
    try:
        config = module.get_config(arg) if arg is not None else module.get_config()
    except Exception as e:  # the config file is the user's input
        raise InputError(f"get_config({'' if arg is None else repr(arg)}) failed: {type(e).__name__}: {e}", path)
    if not isinstance(config, ml_collections.ConfigDict):
        raise InputError("get_config() must return an ml_collections.ConfigDict", path)
    return config


def _leaf_keys(config: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
    keys = []
    for k, v in config.items():
        full = f"{prefix}{k}"
        keys.extend(_leaf_keys(v, full + ".") if isinstance(v, ml_collections.ConfigDict) else [full])
    return keys


def _coerce(key: str, old: Any, raw: str) -> Any:
    try:
        value = yaml.safe_load(raw) if raw != "" else ""
    except yaml.YAMLError:
        value = raw
    if old is None:
        return value
    if isinstance(old, bool):
        if not isinstance(value, bool):
            raise InputError(f"config.{key} expects true/false, got {raw!r}")
        return value
    if isinstance(old, int) and not isinstance(old, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"config.{key} expects an integer, got {raw!r}")
        return value
    if isinstance(old, float):
        if isinstance(value, str):  # YAML 1.1 reads "3e-4" as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"config.{key} expects a number, got {raw!r}")
        return float(value)
    if isinstance(old, str):
        return raw
    if isinstance(old, (tuple, list)):
        if not isinstance(value, list):
            raise InputError(f"config.{key} expects a list like [a, b], got {raw!r}")
        return type(old)(value)
    return value


def apply_overrides(config: ml_collections.ConfigDict, overrides: Iterable[str]) -> ml_collections.ConfigDict:
    """Apply ``--config.a.b=value`` (or ``config.a.b=value``) strings; returns a new, locked config."""
    config = config.copy_and_resolve_references()
    known = _leaf_keys(config)
    for item in overrides:
        text = item.removeprefix("--").removeprefix("config.")
        if "=" not in text:
            raise InputError(f"override {item!r} must look like --config.key=value")
        key, raw = text.split("=", 1)
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean config.{close[0]}?)" if close else ""
            raise InputError(f"unknown config key config.{key}{hint}")
        *parents, leaf = key.split(".")
        node = config
        for p in parents:
            node = node[p]
        with node.unlocked():
            node[leaf] = _coerce(key, node[leaf], raw)
    validate.check_config(config)
    config.lock()
    return config


def load(path: str | os.PathLike, overrides: Iterable[str] = ()) -> ml_collections.ConfigDict:
    """``get_config()`` of ``path`` (``path:arg`` passes ``arg``) with overrides applied."""
    path = os.fspath(path)
    arg = None
    if ":" in os.path.basename(path) and not os.path.isfile(path):
        path, arg = path.rsplit(":", 1)
    return apply_overrides(load_file(path, arg), overrides)


def to_json(config: ml_collections.ConfigDict) -> str:
    return json.dumps(config.to_dict(), indent=2, sort_keys=True, default=list)


def plain(config: ml_collections.ConfigDict) -> dict:
    """JSON-equal view (tuples as lists) for comparing a config with one read back from disk."""
    return json.loads(to_json(config))


def from_json(text: str) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(json.loads(text))
