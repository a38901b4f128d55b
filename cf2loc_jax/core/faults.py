"""Test-only fault injection for training: ``CF2LOC_FAULT=SPEC`` kills the process (SIGKILL) at
a chosen moment, or poisons a batch, so crash-recovery tests hit exact phases.

``SPEC`` is one or more comma-separated ``PHASE@STEP[+SECONDS|~SECONDS]``:

- ``step@N``: the training step that makes step ``N`` (the jitted update is dispatched and
  running when the kill comes);
- ``save@N``: the ``latest`` checkpoint of step ``N``: killed as soon as the save call
  returns, while orbax is still writing it in the background;
- ``val@N``: the validation at step ``N``, before its record, ``best`` and ``latest`` are written;
- ``nan@N``: no kill; the batch of step ``N`` gets NaN images (a non-finite loss and gradient).

Without a suffix the kill comes at the end of the phase. ``+S`` kills ``S`` seconds into the
phase, or at its end if it finishes sooner (always inside it); ``~S`` kills ``S`` seconds after
the phase began, wherever the process is then (inside orbax's background write, the next step).
A step is counted as the run's step after the update, so ``step@1`` is the first update.

Without the variable nothing is parsed and every hook is a no-op (``nullcontext``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import signal
import threading
from typing import Iterator

import numpy as np

from cf2loc_jax.core.errors import InputError

ENV = "CF2LOC_FAULT"
KILL_PHASES = ("step", "save", "val")
PHASES = (*KILL_PHASES, "nan")
_SPEC = re.compile(r"^(?P<phase>[a-z]+)@(?P<step>\d+)(?:(?P<mode>[+~])(?P<delay>\d+(?:\.\d*)?))?$")


@dataclasses.dataclass(frozen=True)
class Fault:
    phase: str
    step: int
    delay: float | None = None  # seconds into the phase; None: at its end
    bounded: bool = True  # True ('+'): at the latest at the phase's end; False ('~'): not bounded


def parse(spec: str) -> tuple[Fault, ...]:
    """The faults of a ``CF2LOC_FAULT`` value (an :class:`InputError` names a bad one)."""
    out = []
    for part in filter(None, (p.strip() for p in spec.split(","))):
        m = _SPEC.match(part)
        if not m or m["phase"] not in PHASES:
            raise InputError(f"{ENV}: bad fault {part!r}; expected PHASE@STEP[+S|~S] with PHASE in {', '.join(PHASES)}")
        delay = None if m["delay"] is None else float(m["delay"])
        out.append(Fault(m["phase"], int(m["step"]), delay, m["mode"] != "~"))
    return tuple(out)


def kill_now() -> None:
    """SIGKILL this process: no handler, no ``finally``, no flush (what a crash or OOM kill does)."""
    os.kill(os.getpid(), signal.SIGKILL)


class FaultPlan:
    """The faults of one process; ``phase`` and ``poison`` are the hooks the training loop calls."""

    def __init__(self, faults: tuple[Fault, ...] = ()):
        self.faults = faults

    def _find(self, phase: str, step: int) -> Fault | None:
        return next((f for f in self.faults if f.phase == phase and f.step == step), None)

    def phase(self, name: str, step: int) -> contextlib.AbstractContextManager:
        """A context around phase ``name`` of step ``step``: kills inside it when a fault says so."""
        fault = self._find(name, step) if self.faults else None
        return contextlib.nullcontext() if fault is None else _killing(fault)

    def poison(self, batch: dict, step: int) -> dict:
        """``batch`` with NaN images (or the cached features that replace them) when a ``nan@step``
        fault is set (``step`` = the step it makes)."""
        if not self.faults or self._find("nan", step) is None:
            return batch
        field = next(k for k in ("image", "image_grid", "image_tokens") if k in batch)
        return {**batch, field: np.full_like(batch[field], np.nan)}


@contextlib.contextmanager
def _killing(fault: Fault) -> Iterator[None]:
    timer = None
    if fault.delay is not None:
        timer = threading.Timer(fault.delay, kill_now)
        timer.daemon = True
        timer.start()
    yield
    if fault.delay is None or fault.bounded:
        kill_now()


def from_env() -> FaultPlan:
    """The plan of ``$CF2LOC_FAULT`` (empty when unset)."""
    spec = os.environ.get(ENV, "")
    return FaultPlan(parse(spec) if spec else ())
