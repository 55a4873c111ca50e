"""``ConfigError``: a mistake in a run's configuration that the user fixes by changing a value.

Raised anywhere (models, data, callbacks) once the value and the fix are known; the ``drivelaw``
command prints it as one line instead of a traceback. It is a ``ValueError``, so Python callers
handle it like one.
"""


class ConfigError(ValueError):
    """A configuration value that cannot work, with a message naming the value and the fix."""
