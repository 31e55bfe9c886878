"""fmpy and pythonfmu, imported on first use with a one-line error naming the extra."""

from __future__ import annotations

import importlib
from types import ModuleType

from hil.errors import HilError


class MissingExtra(HilError):
    """An FMU was asked for but fmpy or pythonfmu is not installed."""


def need(module: str, what: str) -> ModuleType:
    """``import module``, or a :class:`MissingExtra` that says what needs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        package = module.split(".")[0]
        raise MissingExtra(
            f"{what} needs {package}, which is not installed (pip install 'kiln-hil[fmu]')"
        ) from None
