"""Ctrl-C that always stops: a flag set by the SIGINT handler, checked where a C library could
swallow the ``KeyboardInterrupt`` (CVODES reports it as a solver failure), and worker processes
started with SIGINT ignored (the parent stops them; they print no tracebacks)."""

from __future__ import annotations

import contextlib
import signal
import threading

_REQUESTED = threading.Event()


def _handler(signum, frame):
    _REQUESTED.set()
    raise KeyboardInterrupt


def install() -> None:
    """Handle SIGINT here: record it, then raise KeyboardInterrupt (the default behaviour)."""
    _REQUESTED.clear()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _handler)


def reset() -> None:
    """Forget a Ctrl-C already handled (a test that sent one; the next command starts clean)."""
    _REQUESTED.clear()


def requested() -> bool:
    return _REQUESTED.is_set()


def check() -> None:
    """Raise KeyboardInterrupt if Ctrl-C was pressed, even if a library swallowed it."""
    if _REQUESTED.is_set():
        raise KeyboardInterrupt


@contextlib.contextmanager
def children_ignore_sigint():
    """Processes started inside inherit SIGINT ignored (the parent handles Ctrl-C and stops them)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
