"""How the ``drivelaw`` commands print log records: each record once, on stderr."""

from __future__ import annotations

import logging


def configure_logging() -> None:
    """INFO and above through the root logger as ``LEVEL logger: message``.

    The ``lightning`` package puts a console handler of its own on its logger at import and lets
    the records propagate to the root as well, so with a root handler every Lightning line would
    print twice; its records stay with its own handler (``INFO: ...``).
    """
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("lightning").propagate = False
