"""User-facing errors: one clear line naming the field and the allowed range.

The CLI prints ``quadload: error: <message>`` and exits with status 2 for these, never a
traceback. Library code raises them for bad input, before anything runs. What runs but deserves
a word (a reference the vehicle cannot fly within its limits, a compiler that is missing) is one
line, ``quadload: warning: <message>``, from :func:`warn_once`.
"""

import sys

_WARNED: set[str] = set()


class QuadloadError(Exception):
    """Bad input or an impossible request; the message is one line meant for the user."""


def require(condition: bool, message: str) -> None:
    """Raise :class:`QuadloadError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise QuadloadError(message)


def warn_once(message: str) -> None:
    """One line on stderr, ``quadload: warning: <message>``, once per process and message."""
    if message not in _WARNED:
        _WARNED.add(message)
        print(f"quadload: warning: {message}", file=sys.stderr)
