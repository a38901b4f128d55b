"""Run a command module as ``python -m`` does, with a Ctrl-C at a chosen moment (for tests).

``python tests/interrupt_at.py TARGET N DELAY MODULE [ARGS...]``: ``TARGET`` is ``module:attr[.attr]``
(a function or method, e.g. ``PIL.Image:Image.save``), optionally ``~TEXT``: only the calls with an
argument whose text holds ``TEXT`` count (``jax._src.compiler:backend_compile_and_load~track_frame``:
the compilations of ``track_frame``); on its ``N``-th call SIGINT goes to the process group, as
Ctrl-C at a terminal sends it (run this in a session of its own: ``start_new_session``), ``DELAY``
seconds later (0: as the call begins, so the interrupt lands inside it; more: while it runs, e.g.
inside an XLA compilation). ``MODULE`` runs as ``__main__``, so the command takes the same exit
path as ``python -m MODULE ARGS`` stopped by Ctrl-C.
"""

from __future__ import annotations

import functools
import importlib
import os
import runpy
import signal
import sys
import threading


def arm(target: str, nth: int, delay: float) -> None:
    """Wrap ``target`` so that its ``nth`` (counted) call is followed by a Ctrl-C after ``delay`` seconds."""
    target, _, text = target.partition("~")
    module, _, path = target.partition(":")
    *owners, name = path.split(".")
    owner = importlib.import_module(module)
    for attr in owners:
        owner = getattr(owner, attr)
    real = getattr(owner, name)
    calls = 0

    @functools.wraps(real)
    def hook(*args, **kwargs):
        nonlocal calls
        if calls < nth and (not text or any(text in str(a) for a in args)):
            calls += 1
            if calls == nth and delay > 0:
                threading.Timer(delay, os.killpg, (os.getpgrp(), signal.SIGINT)).start()
            elif calls == nth:
                os.killpg(os.getpgrp(), signal.SIGINT)
        return real(*args, **kwargs)

    setattr(owner, name, hook)


if __name__ == "__main__":
    target, nth, delay, module, *argv = sys.argv[1:]
    # As at a terminal: a process started in the background of a non-interactive shell (nohup ... &,
    # some CI runners) inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    arm(target, int(nth), float(delay))
    sys.argv = [module, *argv]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
