"""A module imported on first use, so that importing its user stays cheap.

`scipy.signal` costs about 1 s to import (most of it `scipy.stats` and docstring
processing) and `scipy.fft` about 0.25 s; the daemon's start path imports
`edge.derivation` for `DerivationConfig` alone, long before anything is filtered.
Modules that need them bind ``signal = lazy_module("scipy.signal")`` and use
``signal.sosfilt(...)`` as before; the import happens at the first attribute access
(docs/performance.md, start-up).
"""

from __future__ import annotations

import importlib
import threading
from types import ModuleType
from typing import Any

_LOCK = threading.Lock()


class LazyModule:
    """Stands for the module `name`; imports it at the first attribute access."""

    __slots__ = ("_module", "_name")

    def __init__(self, name: str) -> None:
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attr: str) -> Any:
        module = self._module
        if module is None:
            with _LOCK:
                if self._module is None:
                    self._module = importlib.import_module(self._name)
                module = self._module
        return getattr(module, attr)

    def __repr__(self) -> str:
        state = "imported" if self._module is not None else "not imported yet"
        return f"<lazy module {self._name!r} ({state})>"


def lazy_module(name: str) -> Any:
    """A stand-in for `import name` that imports on first use (typed Any: attribute access passes through)."""
    return LazyModule(name)
