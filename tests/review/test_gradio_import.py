"""Gradio imported without rewriting its own stubs (``v2c_data.review._gradio``): the wrap is in place where the
review app runs, custom components still get Gradio's stubs, and every way the patch cannot apply leaves
Gradio as it is. (The pages served with the patch: test_app and the browser tests.)"""

from __future__ import annotations

import importlib
import sys
import types

import pytest

from v2c_data.review import _gradio
from v2c_data.review.app import gr


def test_the_review_app_imports_gradio_with_the_stub_writer_wrapped():
    meta = sys.modules["gradio.component_meta"]
    assert _gradio.PATCHED, "gradio was imported before v2c_data.review._gradio (the patch did not apply)"
    assert meta.create_or_modify_pyi._v2c_wrapped and meta.create_or_modify_pyi.__wrapped__.__module__ == meta.__name__
    assert _gradio.gr is gr and not [f for f in sys.meta_path if isinstance(f, _gradio.AfterImport)]  # hook gone
    with gr.Blocks(analytics_enabled=False) as demo:  # Gradio's components work as before
        gr.HTML("<p>x</p>")
    assert [b.get_block_name() for b in demo.blocks.values()] == ["html"]


def test_a_custom_component_still_gets_its_stub(tmp_path, monkeypatch):
    source = tmp_path / "v2c_custom_box.py"
    source.write_text(
        "from gradio.components.base import Component\n\n\n"
        "class CustomBox(Component):\n"
        "    EVENTS = ['change']\n\n"
        "    def preprocess(self, payload):\n        return payload\n\n"
        "    def postprocess(self, value):\n        return value\n\n"
        "    def api_info(self):\n        return {'type': 'string'}\n\n"
        "    def example_payload(self):\n        return 'x'\n\n"
        "    def example_value(self):\n        return 'x'\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("v2c_custom_box")
    try:
        stub = (tmp_path / "v2c_custom_box.pyi").read_text()
        assert "class CustomBox(Component):" in stub and "def change(self," in stub  # Gradio wrote it
    finally:
        sys.modules.pop(module.__name__, None)


def _fake_meta(**attrs) -> tuple[types.ModuleType, list]:
    calls: list = []
    module = types.ModuleType("fake_component_meta")
    module.create_or_modify_pyi = lambda cls, name, events: calls.append(name)
    for key, value in attrs.items():
        setattr(module, key, value)
    return module, calls


def test_the_wrap_skips_only_gradios_own_classes_and_is_idempotent():
    module, calls = _fake_meta()
    own = type("Textbox", (), {"__module__": "gradio.components.textbox"})
    top = type("Blocks", (), {"__module__": "gradio"})
    other = type("Box", (), {"__module__": "gradio_custom.box"})  # a custom package named like gradio_*
    assert _gradio.wrap_stub_writer(module) and _gradio.wrap_stub_writer(module)
    wrapped = module.create_or_modify_pyi
    assert wrapped.__wrapped__.__name__ == "<lambda>"  # wrapped once, not twice
    for cls in (own, top, other):
        wrapped(cls, cls.__name__, [])
    assert calls == ["Box"]


@pytest.mark.parametrize("internals", [{"create_or_modify_pyi": None}, {"create_or_modify_pyi": "not a function"}])
def test_gradio_internals_that_differ_are_left_as_they_are(internals):
    module, _ = _fake_meta(**internals)
    assert not _gradio.wrap_stub_writer(module)
    assert module.create_or_modify_pyi == internals["create_or_modify_pyi"]
    bare = types.ModuleType("bare")
    assert not _gradio.wrap_stub_writer(bare) and not hasattr(bare, "create_or_modify_pyi")


def test_the_hook_runs_once_right_after_its_module_and_a_failing_patch_never_fails_the_import(tmp_path,
                                                                                             monkeypatch):  # fmt: skip
    package = tmp_path / "v2c_hook_pkg"
    package.mkdir()
    (package / "__init__.py").write_text("from v2c_hook_pkg import meta\nfrom v2c_hook_pkg import user\n")
    (package / "meta.py").write_text("def hook_me():\n    return 'original'\n")
    (package / "user.py").write_text("from v2c_hook_pkg import meta\nSEEN = meta.hook_me()\n")  # runs after meta
    monkeypatch.syspath_prepend(str(tmp_path))
    seen = []

    def patch(module):
        seen.append(module.__name__)
        module.hook_me = lambda: "patched"
        raise RuntimeError("a patch that fails")

    hook = _gradio.AfterImport("v2c_hook_pkg.meta", patch)
    sys.meta_path.insert(0, hook)
    try:
        package_module = importlib.import_module("v2c_hook_pkg")
        assert seen == ["v2c_hook_pkg.meta"] and hook not in sys.meta_path  # ran once, then left
        assert package_module.user.SEEN == "patched"  # before the next module used it
        assert package_module.meta.__loader__.get_source("v2c_hook_pkg.meta").startswith("def hook_me")
    finally:
        hook.remove()
        for name in [m for m in sys.modules if m.startswith("v2c_hook_pkg")]:
            del sys.modules[name]


def test_gradio_imported_before_is_left_as_it_is(monkeypatch):
    before = list(sys.meta_path)
    monkeypatch.setattr(_gradio, "PATCHED", "unchanged")
    _gradio._import_gradio()  # gradio is in sys.modules: no hook, no patch
    assert sys.meta_path == before and _gradio.PATCHED == "unchanged"
