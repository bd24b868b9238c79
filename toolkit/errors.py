"""User-facing errors: one clear line naming the field and the allowed range.

The CLI prints ``quadload: error: <message>`` and exits with status 2 for these, never a
traceback. Library code raises them for bad input, before anything runs.
"""


class QuadloadError(Exception):
    """Bad input or an impossible request; the message is one line meant for the user."""


def require(condition: bool, message: str) -> None:
    """Raise :class:`QuadloadError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise QuadloadError(message)
