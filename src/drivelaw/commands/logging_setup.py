"""How the ``drivelaw`` commands print log records: each record once, on stderr."""

from __future__ import annotations

import logging


def _not_an_advertisement(record: logging.LogRecord) -> bool:
    """Lightning logs a tip to install its cloud logger at every trainer's start."""
    return not str(record.msg).startswith("\N{ELECTRIC LIGHT BULB} Tip:")


def configure_logging() -> None:
    """INFO and above through the root logger as ``LEVEL logger: message``.

    The ``lightning`` package puts a console handler of its own on its logger at import and lets
    the records propagate to the root as well, so with a root handler every Lightning line would
    print twice; its records stay with its own handler (``INFO: ...``).
    """
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("lightning").propagate = False
    rank_zero = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    if _not_an_advertisement not in rank_zero.filters:
        rank_zero.addFilter(_not_an_advertisement)
