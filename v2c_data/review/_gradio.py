"""Gradio, imported without rewriting its own type stubs: ``from v2c_data.review._gradio import gr``.

At every import Gradio (6.x) rewrites the ``.pyi`` stub of each of its ~80 component classes from the class's
source (``gradio.component_meta.create_or_modify_pyi``: read the module, ``ast.parse`` it per class, render a
template, compare with the ``.pyi`` the wheel ships). That is about 40% of ``import gradio`` (4.3 -> 2.5 CPU-s
here), paid by every ``v2c review`` start, and Gradio has no setting for it. So the first import of Gradio
goes through a one-shot import hook: right after ``gradio.component_meta`` has run, and before
``gradio.components`` defines its classes, that function is wrapped so classes of Gradio's own modules skip
it. Any other class (a custom component defined in the same process) still gets its stub from Gradio.

It patches a library's internals, so it degrades to plain Gradio: when Gradio was imported before this
module, or when ``gradio.component_meta`` has no such function, nothing is changed (``PATCHED`` says whether
the wrap is in place). Pages are the same either way: the stubs are for type checkers, not for the app.
"""

from __future__ import annotations

import importlib.abc
import sys
from collections.abc import Callable

TARGET = "gradio.component_meta"
FUNCTION = "create_or_modify_pyi"

PATCHED = False


def _own_class(component_class) -> bool:
    """Whether ``component_class`` is defined in Gradio's own package (whose stubs ship with the wheel)."""
    module = getattr(component_class, "__module__", None) or ""
    return module == "gradio" or module.startswith("gradio.")


def wrap_stub_writer(module) -> bool:
    """Wrap ``module.create_or_modify_pyi`` so Gradio's own classes skip it (idempotent); False, and the module
    untouched, when it has no such function."""
    original = getattr(module, FUNCTION, None)
    if not callable(original):
        return False
    if getattr(original, "_v2c_wrapped", False):
        return True

    def create_or_modify_pyi(component_class, *args, **kwargs):
        if _own_class(component_class):
            return None
        return original(component_class, *args, **kwargs)

    create_or_modify_pyi._v2c_wrapped = True
    create_or_modify_pyi.__wrapped__ = original
    setattr(module, FUNCTION, create_or_modify_pyi)
    return True


class AfterImport(importlib.abc.MetaPathFinder):
    """A one-shot hook: ``after(module)`` runs right after module ``target`` executed, before the import that
    pulled it in goes on. It finds nothing itself (it asks the finders after it and wraps that one module's
    loader) and leaves ``sys.meta_path`` at the first import of ``target``, or at :meth:`remove`."""

    def __init__(self, target: str, after: Callable[[object], None]) -> None:
        self.target, self.after = target, after

    def find_spec(self, fullname, path, target=None):
        if fullname != self.target:
            return None
        self.remove()
        for finder in list(sys.meta_path):
            find = getattr(finder, "find_spec", None)
            spec = find(fullname, path, target) if find is not None else None
            if spec is not None:
                break
        else:
            return None
        run = getattr(spec.loader, "exec_module", None)
        if run is None:
            return spec

        def exec_module(module):
            run(module)
            try:
                self.after(module)
            except Exception:  # a patch that fails never fails the import
                pass

        try:
            spec.loader.exec_module = exec_module  # this module's loader object only
        except AttributeError:  # a loader that takes no attributes: the module loads as it is
            pass
        return spec

    def remove(self) -> None:
        if self in sys.meta_path:
            sys.meta_path.remove(self)


def _patch(module) -> None:
    global PATCHED
    PATCHED = wrap_stub_writer(module)


def _import_gradio() -> None:
    if "gradio" in sys.modules:  # imported before: leave it as it is
        return
    hook = AfterImport(TARGET, _patch)
    sys.meta_path.insert(0, hook)
    try:
        import gradio  # noqa: F401 - the import the hook is for
    finally:
        hook.remove()


_import_gradio()

import gradio as gr  # noqa: E402 - after the hook

__all__ = ["PATCHED", "AfterImport", "gr", "wrap_stub_writer"]
