"""Lazy public APIs for the subpackages (PEP 562, as scikit-image does with lazy_loader).

Each subpackage's ``__init__`` names its public API, ``{module: [names]}``; a name is
imported from its module on first use.  The package imports nothing up front, so a module
may import a sibling package's module without an import cycle through the ``__init__``s.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def attach(package: str, api: dict[str, list[str]]
           ) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """``__getattr__``, ``__dir__`` and ``__all__`` for ``package`` exporting ``api``."""
    home = {name: module for module, names in api.items() for name in names}
    public = sorted({*home, *api})

    def __getattr__(name: str) -> Any:
        if name in api:  # a submodule
            return importlib.import_module(f"{package}.{name}")
        if name in home:
            return getattr(importlib.import_module(f"{package}.{home[name]}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return public

    return __getattr__, __dir__, public
