"""Lazy public names of a package (PEP 562): a name's module is imported on first access."""

from __future__ import annotations

import importlib
from typing import Any, Callable, Sequence


def lazy_exports(
    package: str, exports: dict[str, Sequence[str]]
) -> tuple[list[str], Callable[[str], Any]]:
    """``(__all__, __getattr__)`` of ``package``, where each name of ``exports[module]`` is
    ``package.<module>.<name>``, imported when first read."""
    home = {name: module for module, names in exports.items() for name in names}

    def __getattr__(name: str) -> Any:
        if name in home:
            return getattr(importlib.import_module(f"{package}.{home[name]}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return sorted(home), __getattr__
