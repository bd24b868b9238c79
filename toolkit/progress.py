"""Progress for every command that runs longer than a moment, on stderr, the same look everywhere
(label, count, rate, elapsed and remaining time):

* stderr a terminal: a tqdm bar, redrawn in place;
* stderr a log (a file, a pipe, ``nohup``): the same text as plain lines, at most one every
  :data:`LOG_INTERVAL_S` seconds plus the first and the last, so a long campaign's log says how
  far it got without a bar's carriage returns;
* ``$QUADLOAD_PROGRESS`` = 0: none (the test suite runs so).

:func:`new_bar` builds one (``enabled=False``: none); :func:`bar` is the context manager that
closes it; log lines written while a bar is shown go through :func:`above` so they print above
the bar instead of through it.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from tqdm import tqdm

PROGRESS_ENV = "QUADLOAD_PROGRESS"
LOG_INTERVAL_S = 30.0  # a log gets a progress line at most this often [s]


def mode() -> str:
    """'off' (``$QUADLOAD_PROGRESS`` = 0), else 'bar' on a terminal and 'lines' in a log."""
    if os.environ.get(PROGRESS_ENV) == "0":
        return "off"
    return "bar" if getattr(sys.stderr, "isatty", lambda: False)() else "lines"


class _Log:
    """stderr for :class:`_Lines`: whole lines pass, tqdm's bare carriage returns and newlines
    (its in-place redraw and its close) do not."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> None:
        if text.strip():
            self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()


class _Lines(tqdm):
    """tqdm's text as plain lines: the first, then at most one per :data:`LOG_INTERVAL_S`, and the
    last when the bar closes (a finished or an interrupted count)."""

    def __init__(self, *args, **kwargs):
        self._last_line_s: float | None = None
        self._closing = False
        super().__init__(*args, ascii=True, **kwargs)

    def display(self, msg=None, pos=None):
        now = time.monotonic()
        due = self._last_line_s is None or self._closing or now - self._last_line_s >= LOG_INTERVAL_S
        text = (self.__str__() if msg is None else msg).strip()
        if text and due:
            self.fp.write(text + "\n")
            self.fp.flush()
            self._last_line_s = now
        return True

    def clear(self, nolock=False):
        """Nothing to clear: a line once written stays (tqdm would write a carriage return)."""

    def close(self):
        if not self.disable and not self._closing:
            self._closing = True
            if not self.leave:  # tqdm erases a transient bar; a log keeps its last state
                self.display()
        super().close()


def new_bar(label: str, total: int | None, unit: str = "it", enabled: bool = True, leave: bool = False) -> tqdm:
    """A progress display on stderr for ``total`` steps of ``unit`` (see the module docstring)."""
    how = mode() if enabled else "off"
    if how == "lines":
        return _Lines(total=total, desc=label, unit=unit, file=_Log(sys.stderr), mininterval=0.5, leave=leave)
    return tqdm(total=total, desc=label, unit=unit, file=sys.stderr, dynamic_ncols=True, mininterval=0.5,
                disable=how == "off", leave=leave)


@contextmanager
def bar(label: str, total: int | None, unit: str = "it", enabled: bool = True, leave: bool = False) -> Iterator[tqdm]:
    """:func:`new_bar`, closed on exit, also on an error."""
    b = new_bar(label, total, unit, enabled, leave)
    try:
        yield b
    finally:
        b.close()


def above(log: Callable[[str], None]) -> Callable[[str], None]:
    """``log`` made safe to call while a bar is shown: each call clears the bars, writes, and
    redraws them (tqdm's external write mode)."""
    def write(line: str) -> None:
        with tqdm.external_write_mode(file=sys.stderr):
            log(line)

    return write
