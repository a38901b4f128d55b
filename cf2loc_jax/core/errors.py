"""User-facing errors: one clear line naming the file and the problem, exit code 2."""

from __future__ import annotations

import argparse
import functools
import os
import signal
import sys
from typing import Callable, Sequence, TypeVar

F = TypeVar("F", bound=Callable[..., object])

EXIT_BAD_INPUT = 2


class InputError(Exception):
    """Bad input from the user (a file, a flag, a config value).

    The message is printed as one line; ``path`` (when known) is put in front of it.
    """

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.message = _one_line(message)
        super().__init__(f"{_one_line(self.path)}: {self.message}" if self.path else self.message)

    def lines(self) -> list[str]:
        """The problems, one line each (one here; several for :class:`InputErrors`)."""
        return [str(self)]


def _one_line(text: str) -> str:
    """Line breaks inside user-supplied names (a key, a file name) never split a message."""
    return text.replace("\r", "\\r").replace("\n", "\\n")


class InputErrors(InputError):
    """Several independent problems found at once (a checker that lists them all); the CLIs
    print one line each. ``errors`` keeps them; ``message`` is their lines joined."""

    def __init__(self, errors: Sequence[InputError]):
        if not errors:
            raise ValueError("InputErrors needs at least one error")
        self.errors = tuple(errors)
        super().__init__("")
        self.message = "\n".join(str(e) for e in self.errors)  # one line per error (each one line)
        self.args = (self.message,)

    def lines(self) -> list[str]:
        return [str(e) for e in self.errors]


EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for a program stopped by Ctrl-C

_depth = 0  # ``cli`` wrappers on the stack: an inner one (``evaluate`` dispatching) leaves all to the outermost


def cli(fn: F) -> F:
    """Wrap a CLI ``main``: an :class:`InputError` becomes ``error: ...`` on stderr, exit 2; Ctrl-C
    (``KeyboardInterrupt``) becomes ``interrupted``, exit 130, after the command's own cleanup
    (``finally`` blocks: temporary files removed, pending checkpoint saves finished) has run."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        global _depth
        if _depth:
            return fn(*args, **kwargs)
        program = sys._getframe(1).f_globals.get("__name__") == "__main__"  # called by the program (``python -m``)
        _depth += 1
        unraisable, sys.unraisablehook = sys.unraisablehook, functools.partial(_redeliver_interrupt, sys.unraisablehook)
        try:
            return fn(*args, **kwargs)
        except InputError as e:
            for line in e.lines():
                print(f"error: {line}", file=sys.stderr)
            if program:
                _silence_stderr_for_shutdown()
            sys.exit(EXIT_BAD_INPUT)
        except KeyboardInterrupt:
            if program:
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C cannot break the exit
            print("interrupted", file=sys.stderr)
            if program:
                _exit_now(EXIT_INTERRUPTED)
            sys.exit(EXIT_INTERRUPTED)
        finally:
            _depth -= 1
            sys.unraisablehook = unraisable

    return wrapper  # type: ignore[return-value]


def ignore_interrupt() -> None:
    """A process pool's initializer: Ctrl-C reaches the whole process group, and a worker that
    raised ``KeyboardInterrupt`` would print its traceback; the parent alone handles it (its
    ``with Pool`` block stops the workers) and prints the one line."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _redeliver_interrupt(fallback: Callable[[sys.UnraisableHookArgs], object],
                         unraisable: sys.UnraisableHookArgs) -> None:
    """A Ctrl-C whose ``KeyboardInterrupt`` lands in a garbage-collector callback or a finalizer
    (JAX's ``_xla_gc_callback`` runs at every collection) is printed as 'Exception ignored' and
    lost: the command would go on to the end. It is signalled again, to be raised in the command's
    own code; any other unraisable exception goes to ``fallback`` (the hook there before)."""
    if issubclass(unraisable.exc_type, KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
    else:
        fallback(unraisable)


def _exit_now(code: int) -> None:
    """End the process without the interpreter's shutdown. Ctrl-C during a ``jax.jit`` call leaves
    its XLA compilation running on XLA's thread pool; the shutdown's garbage collection then frees
    the CPU client (its devices first, then it joins that pool) under the running compilation,
    which reads a freed device and crashes (SIGSEGV, exit 139, in most interrupts during a
    compile). ``atexit`` would do the same (JAX's ``clean_up`` clears the backends). Everything the
    command writes is already closed by its own cleanup; here the standard streams are flushed and
    multiprocessing's own exit step runs (a process pool's workers joined, its semaphores released:
    else its resource tracker warns of leaked semaphores after ``synthetic --workers N``)."""
    multiprocessing_util = sys.modules.get("multiprocessing.util")
    if multiprocessing_util is not None:
        multiprocessing_util._exit_function()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):  # closed, or no stream at all
            pass
    os._exit(code)


def _silence_stderr_for_shutdown() -> None:
    """Nothing after the error line: a failed orbax restore leaves tensorstore reads that finish
    during interpreter shutdown, where each prints a traceback no hook reliably covers. The line
    is flushed, then stderr points at the null device; the exit itself (atexit handlers, pending
    checkpoint saves) runs as usual. Only for a ``main`` run as the program, never for a caller
    (a test) that imported it."""
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stderr.fileno())
    except (OSError, ValueError, AttributeError):  # no file descriptor behind stderr
        pass


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (``error: prog: message``) and exit code 2."""

    def error(self, message: str):  # noqa: D102 - argparse API
        print(f"error: {self.prog}: {message}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)

    def parse_with_overrides(self, argv: Sequence[str]) -> tuple[argparse.Namespace, list[str]]:
        """``(args, overrides)``: the flags, and the ``--config.x=y`` overrides among the rest;
        anything else is an unrecognised argument (one line, exit 2)."""
        args, rest = self.parse_known_args(argv)
        bad = [a for a in rest if not a.startswith("--config.")]
        if bad:
            self.error(f"unrecognized arguments: {' '.join(bad)}")
        return args, rest
