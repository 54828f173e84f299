"""MkDocs hooks: pages that are generated from the code at build time, never copied into the docs by hand.

- ``<!-- v2c:schemas MODULE [NAME ...] -->`` in a page becomes one table per Arrow schema (or struct) declared in
  MODULE (all of them, or the NAMEs): columns, types, the comment written beside each column in the source, and
  the docstring under the declaration.
- Pictures the benchmarks draw (``benchmarks/figures/*.png``) are served under ``assets/figures/`` without a copy.
"""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
FIGURES = ROOT / "benchmarks" / "figures"
MARKER = re.compile(r"<!-- v2c:schemas (?P<module>[\w.]+)(?P<names>(?: \w+)*) -->")
FIELD = re.compile(r'^\s*\(\s*"(?P<name>\w+)"\s*,.*?(?:#\s*(?P<comment>.*))?$')


def _declared_tables(source_file: Path) -> list[tuple[str, str, dict[str, str]]]:
    """``(NAME, docstring, {column: comment})`` of every ``NAME = pa.schema(...)`` / ``pa.struct(...)`` of a
    module's source, in source order; comments are read from the source lines of the declaration."""
    source = source_file.read_text(encoding="utf-8")
    lines = source.splitlines()
    body = ast.parse(source).body
    found = []
    for i, node in enumerate(body):
        if not (isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name)):
            continue
        call = node.value
        if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute)
                and call.func.attr in ("schema", "struct")):  # fmt: skip
            continue
        following = body[i + 1] if i + 1 < len(body) else None
        doc = ""
        if isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant):
            doc = str(following.value.value)
        comments = {}
        for line in lines[node.lineno - 1 : node.end_lineno]:
            match = FIELD.match(line)
            if match:
                comments[match["name"]] = (match["comment"] or "").strip()
        found.append((node.targets[0].id, doc, comments))
    return found


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def schema_tables(module_name: str, names: list[str]) -> str:
    """The Markdown of the module's declared schemas (``names``, else all): a heading, its docstring, a table of
    its columns. A name the module does not declare fails the build."""
    import pyarrow as pa

    module = importlib.import_module(module_name)
    declared = _declared_tables(Path(module.__file__))
    unknown = sorted(set(names) - {name for name, _, _ in declared})
    if unknown:
        raise ValueError(f"<!-- v2c:schemas {module_name} ... -->: {module_name} declares no schema {unknown}")
    parts = []
    for name, doc, comments in declared:
        if names and name not in names:
            continue
        value = getattr(module, name)
        fields = list(value) if isinstance(value, pa.Schema) else [value.field(i) for i in range(value.num_fields)]
        kind = "table" if isinstance(value, pa.Schema) else "struct"
        parts.append(f"### `{name}`\n\n*{kind}, `{module_name}.{name}`*\n")
        if doc:
            parts.append(doc.strip() + "\n")
        parts.append("| column | type | nullable | meaning |\n|---|---|---|---|")
        for field in fields:
            parts.append(f"| `{field.name}` | `{_cell(str(field.type))}` | {'yes' if field.nullable else 'no'} | "
                         f"{_cell(comments.get(field.name, ''))} |")  # fmt: skip
        parts.append("")
    return "\n".join(parts)


def on_page_markdown(markdown: str, page, config, files) -> str:
    return MARKER.sub(lambda m: schema_tables(m["module"], m["names"].split()), markdown)


def on_files(files, config):
    for png in sorted(FIGURES.glob("*.png")):
        files.append(File.generated(config, f"assets/figures/{png.name}", abs_src_path=str(png)))
    return files
