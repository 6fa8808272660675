"""Stopping on Ctrl-C (SIGINT) and SIGTERM: every process a command started stops and cleans up.

Python turns SIGINT into ``KeyboardInterrupt``, so ``finally`` blocks run (an env's ``close()`` removes
SUMO's ``pamerge-sumo-*`` temporary folder). SIGTERM (``kill``, a job scheduler's time limit, ``docker
stop``) ends a process at once by default: no ``finally``, so those folders and any child processes
stay behind. The pieces, used by the CLI, evaluation's worker pool and the sweep:

* :func:`terminate_raises` -- while it is active, SIGTERM raises :class:`Terminated` in the main thread
  (a ``SystemExit`` with status 143 = 128 + SIGTERM: cleanup runs, ``except Exception`` does not
  swallow it, and uncaught it exits with 143 and no traceback). The CLI holds it around every command.
* :func:`worker_init` -- the initializer of worker processes: they ignore SIGINT (a Ctrl-C in a
  terminal reaches the whole process group; the parent decides, and stops its workers) and exit
  through :class:`Terminated` on SIGTERM, which is what a parent stopping its workers sends.
* :func:`signals_held` -- a block that must finish (stopping the workers) holds SIGINT and SIGTERM
  back and delivers the first one after it, so a second Ctrl-C cannot leave workers behind.
"""

from __future__ import annotations

import _thread
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = [
    "SIGINT_STATUS",
    "SIGTERM_STATUS",
    "Terminated",
    "terminate_raises",
    "sigterm_seen",
    "worker_init",
    "signals_held",
    "keep_handlers",
    "redeliver_swallowed",
]

SIGINT_STATUS = 128 + signal.SIGINT
"""Exit status of a command stopped by Ctrl-C (130), the shell's convention."""
SIGTERM_STATUS = 128 + signal.SIGTERM
"""Exit status of a command stopped by SIGTERM (143)."""


class Terminated(SystemExit):
    """SIGTERM arrived (:func:`terminate_raises`); exit status 143."""

    def __init__(self) -> None:
        super().__init__(SIGTERM_STATUS)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


class _Seen:
    """Whether SIGTERM arrived under the outermost active :func:`terminate_raises` (``depth`` of them)."""

    depth = 0
    sigterm = False


_SEEN = _Seen()


def _raise_terminated(signum: int, frame: Any) -> None:
    _SEEN.sigterm = True
    signal.signal(
        signal.SIGTERM, signal.SIG_IGN
    )  # once: the cleanup it starts must not be cut short
    raise Terminated()


def _redeliver(unraisable: Any) -> None:
    """``sys.unraisablehook`` while :func:`terminate_raises` is active (and in workers): a
    :class:`Terminated` or ``KeyboardInterrupt`` that a handler raised inside a callback from C (ctypes,
    numba's llvmlite compiling) cannot propagate and would be printed and lost, so its signal is sent
    again a moment later, when the main thread is most likely back in Python; anything else goes to the
    hook that was there before."""
    exc = unraisable.exc_value
    if isinstance(exc, (Terminated, KeyboardInterrupt)) and _main_thread():
        signum = signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT
        if signum == signal.SIGTERM:
            signal.signal(signal.SIGTERM, _raise_terminated)  # it set SIG_IGN, but raised nothing
        if signum == signal.SIGTERM:
            main = threading.main_thread().ident
            threading.Timer(REDELIVER_DELAY, signal.pthread_kill, (main, signum)).start()
        else:  # as Ray cancels a task: the SIGINT handler's effect, whatever the OS-level disposition
            threading.Timer(REDELIVER_DELAY, _thread.interrupt_main).start()
        return
    _previous_hook(unraisable)


def redeliver_swallowed() -> None:
    """Install :func:`_redeliver` as ``sys.unraisablehook`` for the rest of this process (a Ray task's
    worker: its cancel raises ``KeyboardInterrupt``, which may land inside numba's compiler callback)."""
    sys.unraisablehook = _redeliver


REDELIVER_DELAY = 0.05
"""Seconds after a swallowed signal exception until :func:`_redeliver` sends its signal again."""

_previous_hook = sys.unraisablehook


@contextmanager
def terminate_raises() -> Iterator[None]:
    """While active, SIGTERM raises :class:`Terminated` in the main thread (elsewhere: a no-op, Python
    handles signals in the main thread only); the previous handler comes back after. Nested uses share
    what :func:`sigterm_seen` reports."""
    if not _main_thread():
        yield
        return
    if _SEEN.depth == 0:
        _SEEN.sigterm = False
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    hook, sys.unraisablehook = sys.unraisablehook, _redeliver
    _SEEN.depth += 1
    try:
        yield
    finally:
        _SEEN.depth -= 1
        signal.signal(signal.SIGTERM, previous)
        sys.unraisablehook = hook


def sigterm_seen() -> bool:
    """Whether SIGTERM arrived under the latest outermost :func:`terminate_raises`, also where a library
    replaced the :class:`Terminated` it raised by another exception (``ray.wait`` turns it into
    ``SystemExit(1)``): how the CLI tells exit status 143 from 130 or an error."""
    return _SEEN.sigterm


def worker_init() -> None:
    """First call of a worker process (or ``Pool(initializer=worker_init)``): SIGINT ignored (its parent
    stops it), SIGTERM raises :class:`Terminated`, so the worker's ``finally`` blocks close its env and
    it exits with 143, quietly (``multiprocessing`` prints no traceback for a ``SystemExit``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _raise_terminated)
    redeliver_swallowed()


@contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back during the block (cleanup that must finish); the first one that came
    is delivered after it, to the handlers in place before. Main thread only (elsewhere: a no-op)."""
    if not _main_thread():
        yield
        return
    came: list[int] = []

    def hold(signum: int, frame: Any) -> None:
        came.append(signum)

    previous = {s: signal.signal(s, hold) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if came:
            signal.raise_signal(came[0])


@contextmanager
def keep_handlers() -> Iterator[None]:
    """Put the SIGINT and SIGTERM handlers back after the block, for a library call that installs its
    own (``ray.init`` makes SIGTERM ``sys.exit(15)``). Main thread only (elsewhere: a no-op)."""
    if not _main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            if handler is not None:
                signal.signal(s, handler)
