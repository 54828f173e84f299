"""MkDocs hooks: pages that are generated from the code at build time, never copied into the docs by hand.

- ``<!-- v2c:schemas -->`` in a page becomes one table per Arrow schema of :mod:`v2c_data.schema` (columns,
  types, the comment written beside each column in the source, the schema's docstring).
- Pictures the benchmarks draw (``benchmarks/figures/*.png``) are served under ``assets/figures/`` without a copy.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
SCHEMA_SOURCE = ROOT / "v2c_data" / "schema.py"
FIGURES = ROOT / "benchmarks" / "figures"
MARKER = "<!-- v2c:schemas -->"
FIELD = re.compile(r'^\s*\(\s*"(?P<name>\w+)"\s*,.*?(?:#\s*(?P<comment>.*))?$')


def _declared_tables() -> list[tuple[str, str, dict[str, str]]]:
    """``(NAME, docstring, {column: comment})`` of every ``NAME = pa.schema(...)`` / ``pa.struct(...)`` in
    schema.py, in source order; comments are read from the source lines of the declaration."""
    source = SCHEMA_SOURCE.read_text(encoding="utf-8")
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


def schema_tables() -> str:
    """The Markdown of every declared schema: a heading, its docstring, a table of its columns."""
    import pyarrow as pa

    from v2c_data import schema

    parts = []
    for name, doc, comments in _declared_tables():
        value = getattr(schema, name)
        fields = list(value) if isinstance(value, pa.Schema) else [value.field(i) for i in range(value.num_fields)]
        kind = "table" if isinstance(value, pa.Schema) else "struct"
        parts.append(f"### `{name}`\n\n*{kind}, `v2c_data.schema.{name}`*\n")
        if doc:
            parts.append(doc.strip() + "\n")
        parts.append("| column | type | nullable | meaning |\n|---|---|---|---|")
        for field in fields:
            parts.append(f"| `{field.name}` | `{_cell(str(field.type))}` | {'yes' if field.nullable else 'no'} | "
                         f"{_cell(comments.get(field.name, ''))} |")  # fmt: skip
        parts.append("")
    return "\n".join(parts)


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER in markdown:
        markdown = markdown.replace(MARKER, schema_tables())
    return markdown


def on_files(files, config):
    for png in sorted(FIGURES.glob("*.png")):
        files.append(File.generated(config, f"assets/figures/{png.name}", abs_src_path=str(png)))
    return files
