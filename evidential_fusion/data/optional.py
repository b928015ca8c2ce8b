"""Importing optional dependencies with an error that says which extra to install."""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingOptionalDependencyError(ImportError):
    """An optional package is needed for this feature and is not installed."""


def import_optional(module: str, extra: str, feature: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingOptionalDependencyError` naming ``pip install …[extra]``."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingOptionalDependencyError(
            f"{feature} needs the optional package '{module.split('.')[0]}': "
            f"pip install evidential-fusion[{extra}]"
        ) from err
