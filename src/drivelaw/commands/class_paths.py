"""A config's ``class_path`` string to the class it names, for checks made before jsonargparse
instantiates it (which then reports a bad path itself)."""

from __future__ import annotations

import importlib


def import_class(class_path: str | None) -> type | None:
    """The class ``module.Name`` names, or None when it is not a dotted path or does not import."""
    if not isinstance(class_path, str) or "." not in class_path:
        return None
    module, _, name = class_path.rpartition(".")
    try:
        found = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return None
    return found if isinstance(found, type) else None
