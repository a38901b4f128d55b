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

Damage after the fact (a truncated, zeroed, flipped or deleted file; a half-deleted step) is
caught before orbax reads anything: once a step is complete, ``DIR/checkpoints/*/<step>/``
gets ``cf2loc_integrity.json`` with the size and SHA-256 of each of its files (written at the
next save, ``wait`` or ``close``: orbax saves asynchronously). A restore checks the newest step
against it (a step without one, from a crash right after its save, gets structural checks and
orbax's own), says in one ``warning:`` line which file of which step is damaged, and falls back
to the previous good step; when no step is readable it is one :class:`InputError` line. No
orbax traceback reaches the user.

``stage_config`` writes a resumed run's new ``config.json`` beside the old one; the first
checkpoint saved under it commits it, so a resume that fails before that leaves the run's
config as it was.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
from typing import Any, Callable

import jax
import ml_collections
import orbax.checkpoint as ocp
from etils import epath

from cf2loc_jax.core import configlib
from cf2loc_jax.core.errors import InputError

CONFIG_FILE = "config.json"
STAGED_SUFFIX = ".staged"  # config.json.staged: a resumed run's config, until its first checkpoint
INTEGRITY_FILE = "cf2loc_integrity.json"
INTEGRITY_FORMAT = "cf2loc-checkpoint-integrity"
HASH_CHUNK_BYTES = 1 << 20
JSON_ITEMS = ("data", "meta")  # saved with ocp.args.JsonSave: DIR/<item>/metadata
ARRAY_ITEMS = ("model", "train")  # saved with ocp.args.StandardSave (OCDBT)


def _manager(path: str, max_to_keep: int, items: tuple[str, ...], read_only: bool) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(path),
        # (not orbax's read_only option: it logs two warnings per manager; we never save then)
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=not read_only,
                                             cleanup_tmp_directories=not read_only),
        item_names=items,
    )


def _write_atomic(path: str, text: str) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_config(run_dir: str, config: ml_collections.ConfigDict) -> None:
    os.makedirs(run_dir, exist_ok=True)
    _write_atomic(os.path.join(run_dir, CONFIG_FILE), configlib.to_json(config))


def stage_config(run_dir: str, config: ml_collections.ConfigDict) -> None:
    """``write_config`` for a run that may be resumed: with no ``config.json`` yet it is written
    at once; otherwise ``config` goes to ``config.json.staged`` and replaces ``config.json``
    only when :class:`RunCheckpoints` completes its first save (a failed resume changes nothing)."""
    if not os.path.isfile(os.path.join(run_dir, CONFIG_FILE)):
        write_config(run_dir, config)
        return
    _write_atomic(os.path.join(run_dir, CONFIG_FILE + STAGED_SUFFIX), configlib.to_json(config))


# --------------------------------------------------------------------------- integrity


def _digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(HASH_CHUNK_BYTES):
            h.update(chunk)
    return h.hexdigest()


def _files(step_dir: str) -> list[str]:
    out = []
    for dirpath, _, names in os.walk(step_dir):
        out += [os.path.relpath(os.path.join(dirpath, n), step_dir) for n in names if n != INTEGRITY_FILE]
    return sorted(out)


def seal_step(step_dir: str) -> None:
    """Record the size and SHA-256 of every file of a complete step (once)."""
    target = os.path.join(step_dir, INTEGRITY_FILE)
    if os.path.exists(target) or not os.path.isdir(step_dir):
        return
    files = {rel: [os.path.getsize(os.path.join(step_dir, rel)), _digest(os.path.join(step_dir, rel))]
             for rel in _files(step_dir)}
    record = {"format": INTEGRITY_FORMAT, "version": 1, "files": files, "files_sha256": _files_digest(files)}
    _write_atomic(target, json.dumps(record, indent=0))


def _files_digest(files: dict) -> str:
    """The record's own checksum (a damaged record must not blame an intact file)."""
    return hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()


def _structure_problem(step_dir: str, items: tuple[str, ...]) -> str | None:
    """What is visibly wrong with a step that has no integrity record (missing, empty, bad JSON)."""
    for item in items:
        d = os.path.join(step_dir, item)
        if not os.path.isdir(d):
            return f"{item}/ is missing"
        if item in JSON_ITEMS:
            needed = ["metadata"]
        elif item in ARRAY_ITEMS:
            needed = ["_METADATA", "manifest.ocdbt"]
        else:
            needed = []
        for name in needed:
            path = os.path.join(d, name)
            if not os.path.isfile(path) or os.path.getsize(path) == 0:
                return f"{item}/{name} is missing or empty"
            if name != "manifest.ocdbt":
                try:
                    with open(path, encoding="utf-8") as f:
                        json.load(f)
                except (OSError, ValueError):
                    return f"{item}/{name} is not valid JSON"
        for rel in _files(d):
            if os.path.getsize(os.path.join(d, rel)) == 0:
                return f"{item}/{rel} is empty"
    return None


def step_problem(step_dir: str, items: tuple[str, ...]) -> str | None:
    """``None`` when the step folder is intact, else what is wrong, naming the file."""
    if not os.path.isdir(step_dir):
        return "is not a folder"
    record = os.path.join(step_dir, INTEGRITY_FILE)
    if not os.path.exists(record):
        return _structure_problem(step_dir, items)
    try:
        with open(record, encoding="utf-8") as f:
            data = json.load(f)
        files = data["files"]
        if (data.get("format") != INTEGRITY_FORMAT or not isinstance(files, dict)
                or data.get("files_sha256") != _files_digest(files)):
            raise ValueError
    except (OSError, ValueError, KeyError, TypeError):
        return f"{INTEGRITY_FILE} is damaged"
    for item in items:
        if not any(rel.split(os.sep, 1)[0] == item for rel in files):
            return f"{item}/ was not saved in this step"
    for rel, entry in sorted(files.items()):
        path = os.path.join(step_dir, rel)
        try:
            size, digest = entry
            if not os.path.isfile(path):
                return f"{rel} is missing"
            if os.path.getsize(path) != size:
                return f"{rel} is {os.path.getsize(path)} bytes, {size} were saved (truncated?)"
            if _digest(path) != digest:
                return f"{rel} differs from what was saved (corrupted)"
        except (OSError, ValueError, TypeError):
            return f"{rel} cannot be read"
    return None


class _AbandonedReadNoise(logging.Filter):
    """asyncio's 'Task exception was never retrieved' for the reads orbax abandoned."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Task exception was never retrieved")


def _drop_closed_loop_noise() -> None:
    """When orbax fails on a damaged step, tensorstore still completes its other reads: they call
    back into orbax's closed asyncio loop (printed as ignored-exception tracebacks) or fail in
    tasks nobody awaits (logged by asyncio), starting while orbax is still failing. Installed
    before a restore, this drops exactly those two kinds; everything else prints as before. (What
    comes later, at interpreter shutdown, :func:`cf2loc_jax.core.errors.cli` silences.)"""
    asyncio_log = logging.getLogger("asyncio")
    if not any(isinstance(f, _AbandonedReadNoise) for f in asyncio_log.filters):
        asyncio_log.addFilter(_AbandonedReadNoise())
    previous = sys.unraisablehook
    if getattr(previous, "_cf2loc_filter", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        previous(unraisable)

    hook._cf2loc_filter = True
    sys.unraisablehook = hook


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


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
    # The item's own handler: a Checkpointer would first look for a step's _CHECKPOINT_METADATA
    # inside the item folder, where there is none, and log an absl warning before every message.
    handler = ocp.StandardCheckpointHandler()
    try:
        tree = handler.metadata(epath.Path(os.path.abspath(os.fspath(item_dir))))
    finally:
        handler.close()
    return jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=here), tree)


class RunCheckpoints:
    """The latest (resume) and best (model selection) checkpoints of one run directory."""

    LATEST_ITEMS = ("model", "train", "data", "meta")
    BEST_ITEMS = ("model", "meta")

    def __init__(self, run_dir: str, keep_latest: int = 2, read_only: bool = False):
        self.run_dir = run_dir
        root = os.path.join(run_dir, "checkpoints")
        if read_only and not os.path.isdir(root):
            raise InputError("no checkpoints/ folder", run_dir)
        for path in (root, os.path.join(root, "latest"), os.path.join(root, "best")):
            if os.path.exists(path) and not os.path.isdir(path):
                raise InputError("is not a folder (a damaged run directory?)", path)
        self.read_only = read_only
        self._saved_since_open = False
        try:
            self.latest = _manager(os.path.join(root, "latest"), keep_latest, self.LATEST_ITEMS, read_only)
            self.best = _manager(os.path.join(root, "best"), 1, self.BEST_ITEMS, read_only)
        except OSError as e:
            raise InputError(f"cannot open the checkpoints ({e.strerror or e})", root) from None

    def _step_dir(self, manager: ocp.CheckpointManager, step: int) -> str:
        return os.path.join(str(manager.directory), str(step))

    def _seal(self) -> None:
        """Integrity records for every complete step that has none (waits for pending saves)."""
        for manager in (self.latest, self.best):
            manager.wait_until_finished()
        if jax.process_index() != 0:  # a multi-process run: the files beside orbax's are process 0's
            return
        for manager in (self.latest, self.best):
            for step in manager.all_steps():
                seal_step(self._step_dir(manager, step))
        staged = os.path.join(self.run_dir, CONFIG_FILE + STAGED_SUFFIX)
        if self._saved_since_open and os.path.exists(staged):  # a checkpoint under it is complete
            os.replace(staged, os.path.join(self.run_dir, CONFIG_FILE))

    def _restore_newest_good(self, manager: ocp.CheckpointManager, items: tuple[str, ...],
                             restore: Callable[[int], Any]) -> tuple[tuple[int, Any] | None, list[tuple[str, str]]]:
        """``(step, restored)`` of the newest intact step of ``manager`` (None when there is
        none) and ``(step folder, problem)`` of each damaged step skipped on the way."""
        damaged = []
        for step in sorted(manager.all_steps(), reverse=True):
            where = self._step_dir(manager, step)
            problem = step_problem(where, items)
            if problem is None:
                _drop_closed_loop_noise()  # before: the noise starts while orbax is still failing
                try:
                    return (step, restore(step)), damaged
                except Exception as e:  # orbax/tensorstore on a damaged step without a record
                    text = str(e).strip().split(". See full TensorStore details")[0]
                    problem = f"orbax cannot restore it ({text.splitlines()[0][:200] if text else type(e).__name__})"
            damaged.append((where, problem))
        return None, damaged

    def _first_good(self, attempts: list[tuple[ocp.CheckpointManager, tuple[str, ...], Callable[[int], Any]]],
                    ) -> tuple[int, Any] | None:
        """The first intact step over ``attempts`` (managers in order of preference). Damaged steps
        skipped for a good one are one ``warning:`` line each; when every step is damaged it is
        one InputError line; None when there is no step at all."""
        damaged: list[tuple[str, str]] = []
        for manager, items, restore in attempts:
            found, skipped = self._restore_newest_good(manager, items, restore)
            damaged += skipped
            if found is not None:
                using = os.path.relpath(self._step_dir(manager, found[0]), self.run_dir)
                for where, problem in damaged:
                    _warn(f"{where}: damaged checkpoint: {problem}; using {using} instead")
                return found
        if damaged:
            where, problem = damaged[0]
            more = f" (and {len(damaged) - 1} older damaged)" if len(damaged) > 1 else ""
            raise InputError(f"no intact checkpoint: {os.path.relpath(where, self.run_dir)}: {problem}{more}; "
                             "move checkpoints/ away to start over", self.run_dir)
        return None

    def save_latest(self, step: int, model: Any, train: Any, data: dict, meta: dict) -> None:
        self._seal()
        self._saved_since_open = True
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
        self._seal()
        self._saved_since_open = True
        self.best.save(
            step, args=ocp.args.Composite(model=ocp.args.StandardSave(model), meta=ocp.args.JsonSave(meta)), force=True
        )

    def best_meta(self) -> dict | None:
        """The ``meta`` of the best checkpoint; None when there is none or it is damaged (warned)."""
        def restore(step):
            return self.best.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))

        try:
            found = self._first_good([(self.best, ("meta",), restore)])
        except InputError as e:
            _warn(f"{e.message.split('; move')[0]}; the next validation makes a new best")
            return None
        return None if found is None else found[1]["meta"]

    def restore_latest(self, model_like: Any, train_like: Any) -> tuple[int, Any, Any, dict, dict] | None:
        """``(step, model, train, data, meta)`` of the newest intact resumable checkpoint, or None."""
        args = ocp.args.Composite(
            model=ocp.args.StandardRestore(model_like),
            train=ocp.args.StandardRestore(train_like),
            data=ocp.args.JsonRestore(),
            meta=ocp.args.JsonRestore(),
        )
        found = self._first_good([(self.latest, self.LATEST_ITEMS, lambda s: self.latest.restore(s, args=args))])
        if found is None:
            return None
        step, out = found
        return step, out["model"], out["train"], out["data"], out["meta"]

    def restore_model(self, which: str = "best", model_like: Any = None) -> tuple[int, Any, dict]:
        """``(step, model, meta)`` from ``best`` (falling back to ``latest``) or ``latest``; each
        from its newest intact step."""
        def restorer(manager):
            def restore(step):
                like = model_like if model_like is not None else local_target(
                    os.path.join(os.fspath(manager.directory), str(step), "model"))
                item = ocp.args.StandardRestore(like)
                return manager.restore(step, args=ocp.args.Composite(model=item, meta=ocp.args.JsonRestore()))
            return manager, self.BEST_ITEMS, restore

        order = [self.best, self.latest] if which == "best" else [self.latest]
        found = self._first_good([restorer(m) for m in order])
        if found is None:
            raise InputError("run directory has no checkpoint yet", self.run_dir)
        step, out = found
        return step, out["model"], out["meta"]

    def wait(self) -> None:
        self._seal()

    def close(self) -> None:
        try:
            if not self.read_only:
                self._seal()
        finally:
            self.latest.close()
            self.best.close()
            staged = os.path.join(self.run_dir, CONFIG_FILE + STAGED_SUFFIX)
            if not self.read_only and jax.process_index() == 0 and os.path.exists(staged):
                os.remove(staged)  # never committed: no checkpoint was saved under it
