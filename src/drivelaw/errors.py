"""``ConfigError``: a mistake in a run's configuration that the user fixes by changing a value; and
how the ``drivelaw`` command turns an error into the one line it prints.

Raised anywhere (models, data, callbacks) once the value and the fix are known; the ``drivelaw``
command prints it as one line instead of a traceback. It is a ``ValueError``, so Python callers
handle it like one.
"""

import re


class ConfigError(ValueError):
    """A configuration value that cannot work, with a message naming the value and the fix."""


def one_line(message: str) -> str:
    """``message`` with every run of whitespace (newlines included) as one space."""
    return re.sub(r"\s+", " ", message).strip()


def original_message(error: Exception) -> str:
    """The message an exception was raised with, also when a DataLoader worker raised it: torch
    re-raises it in the main process with the worker's whole traceback as its text, whose last
    line is ``<module>.<Type>: <message>``."""
    text = str(error).rstrip()
    if "\nOriginal Traceback" not in text:
        return text
    last = text.splitlines()[-1]
    prefix = f"{type(error).__name__}: "
    return last.split(prefix, 1)[1] if prefix in last else last
