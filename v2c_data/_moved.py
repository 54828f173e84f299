"""Old import paths of names that moved, kept for one release: ``from OLD import NAME`` still works and
warns (DeprecationWarning) where NAME lives now. Used as a module's ``__getattr__`` (PEP 562)::

    __getattr__ = moved(__name__, "v2c_data.action.train", "v2c_data.action.model")
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable


def moved(old: str, *new: str) -> Callable[[str], object]:
    """A module ``__getattr__`` for ``old`` that finds a name in the ``new`` modules (first that has it)."""

    def __getattr__(name: str) -> object:
        if name.startswith("__"):
            raise AttributeError(name)
        for target in new:
            module = importlib.import_module(target)
            if hasattr(module, name):
                value = getattr(module, name)
                home = getattr(value, "__module__", None)  # where a class or function is defined
                home = home if isinstance(home, str) and home.startswith("v2c_data.") else target
                warnings.warn(f"{old}.{name} moved to {home}.{name}; import it from there ({old} is kept for "
                              f"one release)", DeprecationWarning, stacklevel=2)  # fmt: skip
                return value
        raise AttributeError(f"module {old!r} has no attribute {name!r} (it moved to {', '.join(new)})")

    return __getattr__
