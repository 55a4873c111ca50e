"""The ``drivelaw`` command: one module per sub-command.

The entry point is :func:`drivelaw.commands.main.main` (``[project.scripts] drivelaw``), which
dispatches ``fit | validate | test | predict`` to :mod:`~drivelaw.commands.lightning` (the
LightningCLI subclass), ``data`` to :mod:`~drivelaw.commands.data`, ``preprocess`` to
:mod:`~drivelaw.commands.preprocess` (stage 3: :mod:`~drivelaw.commands.preprocess_planning`; both
run :mod:`~drivelaw.commands.shard_encoding`), ``cache-features`` to
:mod:`~drivelaw.commands.cache_features` and ``export`` to :mod:`~drivelaw.commands.export`,
importing a sub-command's module only when that command runs.
"""
