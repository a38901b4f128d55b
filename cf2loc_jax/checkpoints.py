"""Run directories and their checkpoints (orbax ``CheckpointManager`` with ``ocp.args``).

A run directory (what ``train`` writes and ``localize``/``evaluate``/``convert`` read)::

    DIR/config.json              the experiment config (ml_collections, as JSON)
    DIR/metrics.jsonl            one JSON object per logged step / validation
    DIR/checkpoints/latest/<step>/{model,train,data,meta}   for resuming (last few kept)
    DIR/checkpoints/best/<step>/{model,meta}                best by the validation metric

``model`` holds what inference needs (``params`` and ``batch_stats``), ``train`` the optimizer
state, step and RNG, ``data`` the input iterator's state (JSON), ``meta`` a small JSON dict
(epoch, metrics, stage). Orbax writes each step into a temporary folder and renames it when
complete, so an interrupted save never leaves a checkpoint that looks whole.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import ml_collections
import orbax.checkpoint as ocp

from cf2loc_jax import configlib
from cf2loc_jax.errors import InputError

CONFIG_FILE = "config.json"


def _manager(path: str, max_to_keep: int, items: tuple[str, ...]) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(path),
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, cleanup_tmp_directories=True),
        item_names=items,
    )


def write_config(run_dir: str, config: ml_collections.ConfigDict) -> None:
    os.makedirs(run_dir, exist_ok=True)
    tmp = os.path.join(run_dir, CONFIG_FILE + ".tmp")
    with open(tmp, "w") as f:
        f.write(configlib.to_json(config))
    os.replace(tmp, os.path.join(run_dir, CONFIG_FILE))


def read_config(run_dir: str) -> ml_collections.ConfigDict:
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        raise InputError(f"not a cf2loc-jax run/checkpoint directory (no {CONFIG_FILE})", run_dir)
    try:
        with open(path) as f:
            return configlib.from_json(f.read())
    except (json.JSONDecodeError, ValueError) as e:
        raise InputError(f"unreadable config: {e}", path)


def local_target(item_dir: str | os.PathLike) -> Any:
    """A restore target for the arrays saved in ``item_dir`` (``.../<step>/model``): each array
    whole on this process's first device, whatever mesh saved it (a run trained on several
    devices or processes, read by one process)."""
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    tree = ocp.StandardCheckpointer().metadata(os.path.abspath(os.fspath(item_dir))).item_metadata
    return jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=here), tree)


class RunCheckpoints:
    """The latest (resume) and best (model selection) checkpoints of one run directory."""

    def __init__(self, run_dir: str, keep_latest: int = 2, read_only: bool = False):
        self.run_dir = run_dir
        root = os.path.join(run_dir, "checkpoints")
        if read_only and not os.path.isdir(root):
            raise InputError("no checkpoints/ folder", run_dir)
        self.latest = _manager(os.path.join(root, "latest"), keep_latest, ("model", "train", "data", "meta"))
        self.best = _manager(os.path.join(root, "best"), 1, ("model", "meta"))

    def save_latest(self, step: int, model: Any, train: Any, data: dict, meta: dict) -> None:
        self.latest.save(
            step,
            args=ocp.args.Composite(
                model=ocp.args.StandardSave(model),
                train=ocp.args.StandardSave(train),
                data=ocp.args.JsonSave(data),
                meta=ocp.args.JsonSave(meta),
            ),
            force=True,
        )

    def save_best(self, step: int, model: Any, meta: dict) -> None:
        self.best.save(
            step, args=ocp.args.Composite(model=ocp.args.StandardSave(model), meta=ocp.args.JsonSave(meta)), force=True
        )

    def best_meta(self) -> dict | None:
        step = self.best.latest_step()
        if step is None:
            return None
        return self.best.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore_latest(self, model_like: Any, train_like: Any) -> tuple[int, Any, Any, dict, dict] | None:
        """``(step, model, train, data, meta)`` of the newest resumable checkpoint, or None."""
        step = self.latest.latest_step()
        if step is None:
            return None
        out = self.latest.restore(
            step,
            args=ocp.args.Composite(
                model=ocp.args.StandardRestore(model_like),
                train=ocp.args.StandardRestore(train_like),
                data=ocp.args.JsonRestore(),
                meta=ocp.args.JsonRestore(),
            ),
        )
        return step, out["model"], out["train"], out["data"], out["meta"]

    def restore_model(self, which: str = "best", model_like: Any = None) -> tuple[int, Any, dict]:
        """``(step, model, meta)`` from ``best`` (falling back to ``latest``) or ``latest``."""
        order = [self.best, self.latest] if which == "best" else [self.latest]
        for manager in order:
            step = manager.latest_step()
            if step is not None:
                if model_like is None:
                    model_like = local_target(os.path.join(os.fspath(manager.directory), str(step), "model"))
                restore = ocp.args.StandardRestore(model_like)
                out = manager.restore(step, args=ocp.args.Composite(model=restore, meta=ocp.args.JsonRestore()))
                return step, out["model"], out["meta"]
        raise InputError("run directory has no checkpoint yet", self.run_dir)

    def wait(self) -> None:
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def close(self) -> None:
        self.latest.close()
        self.best.close()
