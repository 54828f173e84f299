"""The core (build, review, export, evaluate; also ingest and predict without a model) never imports torch."""

import subprocess
import sys


def test_core_modules_do_not_import_model_packages():
    code = (
        "import sys\n"
        "import v2c_data.cli, v2c_data.ssv2, v2c_data.review.app, v2c_data.export, v2c_data.evaluate\n"
        "import v2c_data.ingest, v2c_data.pipeline.predict, v2c_data.interop.label_studio, v2c_data.interop.cvat\n"
        "print(sorted(m for m in ('torch', 'torchvision', 'transformers') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def _import_graph() -> dict[str, set[str]]:
    """Every v2c_data module -> the v2c_data modules it imports (at the top or inside a function)."""
    import ast
    from pathlib import Path

    import v2c_data

    root = Path(v2c_data.__file__).parent
    modules = {}
    for path in root.rglob("*.py"):
        name = ".".join(("v2c_data", *path.relative_to(root).with_suffix("").parts))
        modules[name.removesuffix(".__init__")] = path
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("v2c_data"):
                targets = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                continue
            graph[name] |= {t for t in targets if t in modules and t not in (name, "v2c_data")}
    return graph


def test_no_import_circles():
    graph = _import_graph()
    circles, state = [], {}  # state: 1 on the current path, 2 done

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph[module]):
            if state.get(target) == 1:
                circles.append(path[path.index(target):] + [target])
            elif target not in state:
                visit(target, [*path, target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert circles == [], f"import circles: {circles}"


def test_the_action_package_imports_no_stage_above_it():
    graph = _import_graph()
    above = ("v2c_data.evaluate", "v2c_data.cli", "v2c_data.review", "v2c_data.export", "v2c_data.learn",
             "v2c_data.pipeline")  # fmt: skip
    for module in (m for m in graph if m.startswith("v2c_data.action")):
        wrong = sorted(t for t in graph[module] if t.startswith(above) and t != "v2c_data.export_format")
        assert wrong == [], f"{module} imports {wrong}"
