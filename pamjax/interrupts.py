"""Ctrl-C that lands between steps: the long loops checkpoint, then stop.

A ``KeyboardInterrupt`` raised at an arbitrary instruction can land inside a library's
finalizer or callback, where Python reports "Exception ignored …" and carries on (the run then
ends as if nothing happened), or between writing a checkpoint's parts. Inside
:func:`deferred`, the first SIGINT only sets a flag; the loop asks :meth:`Deferred.requested`
after each step, writes its checkpoint and raises :class:`Interrupted` (a ``KeyboardInterrupt``)
itself. A second Ctrl-C raises at once, for a user who does not want to wait for the step.
Outside the main thread (no signal handlers there), or where SIGINT is ignored (a process
started under ``nohup`` or as a background job), the block changes nothing.

Outside the loops, :func:`watched` keeps the default behaviour (Ctrl-C raises at once) but
counts the signals, so a command whose ``KeyboardInterrupt`` was swallowed by a finalizer can
still be reported as interrupted instead of ending as if no one had pressed Ctrl-C.
"""

from __future__ import annotations

import contextlib
import signal
import threading


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, honoured at a step boundary; ``kept`` says what the loop left to resume from."""

    def __init__(self, kept: str = ""):
        super().__init__(kept)
        self.kept = kept


class Deferred:
    def __init__(self):
        self.count = 0

    def requested(self) -> bool:
        return self.count > 0


def deferred():
    """Within the block the first SIGINT is deferred to the loop (see the module docstring)."""
    return _counted(raise_from=2)


def watched():
    """Ctrl-C raises ``KeyboardInterrupt`` as usual, and is counted in the yielded state, so the
    caller can tell afterwards that one arrived even where the exception was swallowed (raised
    inside a ``__del__`` or a weakref callback, Python prints "Exception ignored" and goes on)."""
    return _counted(raise_from=1)


@contextlib.contextmanager
def _counted(raise_from: int):
    """SIGINTs counted in the yielded :class:`Deferred`; from the ``raise_from``-th on each raises
    ``KeyboardInterrupt``. The previous handler is restored on leaving."""
    state = Deferred()
    # no handlers outside the main thread; and a process started with SIGINT ignored (nohup, a
    # background job of a non-interactive shell) keeps ignoring it, as Python itself does
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield state
        return

    def handler(signum, frame):
        state.count += 1
        if state.count >= raise_from:
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield state
    finally:
        signal.signal(signal.SIGINT, previous)
