"""Objects the user names on the command line as ``module:attribute`` (their own policy, say)."""

from __future__ import annotations

import importlib
from typing import Any

from dimctrl.errors import DimctrlError


def is_reference(text: str) -> bool:
    """Whether ``text`` reads as ``module:attribute`` (not a path: no slash, one colon, no
    drive letter)."""
    module, sep, name = text.partition(":")
    return bool(sep) and bool(module) and bool(name) and "/" not in text and "\\" not in text and len(module) > 1


def import_object(reference: str, what: str) -> Any:
    """The object ``module:attribute`` names (``attribute`` may be dotted).

    Raises
    ------
    DimctrlError
        Naming what was wrong: the form, a module that does not import (and why), or an
        attribute it does not have.
    """
    module_name, sep, name = reference.partition(":")
    if not sep or not module_name or not name:
        raise DimctrlError(f"{what} is given as module:attribute, got {reference!r}")
    try:
        obj: Any = importlib.import_module(module_name)
    except Exception as exc:  # the user's module: any error in it is theirs to see
        raise DimctrlError(
            f"{what} {reference!r}: module {module_name!r} does not import ({type(exc).__name__}: {exc})"
        ) from exc
    for part in name.split("."):
        if not hasattr(obj, part):
            raise DimctrlError(f"{what} {reference!r}: {module_name} has no attribute {name!r}")
        obj = getattr(obj, part)
    return obj
