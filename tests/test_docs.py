"""The documentation site: `mkdocs build --strict` passes (a broken link, a missing page or API name fails it),
the generated pages hold what they are generated from, and the pictures drawn from a real run are drawn.

Regression for issue 35: the docs are built by `make test`, not only by hand."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from html import unescape
from pathlib import Path

import cv2
import pytest

import v2c_data.cli
from v2c_data import schema
from v2c_data.review.store import DECISIONS

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "docs" / "assets"


def build(root: Path, site: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONPATH": str(root)}
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                          cwd=root, env=env, capture_output=True, text=True, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    site = tmp_path_factory.mktemp("docs") / "site"
    result = build(ROOT, site)
    assert result.returncode == 0, result.stdout + result.stderr
    return site


def test_the_site_builds_strictly_with_every_page_of_the_nav(site):
    for page in ["index.html", "getting-started/index.html", "guides/review/index.html", "reference/cli/index.html",
                 "reference/api/index.html", "reference/workspace/index.html", "benchmarks/index.html",
                 "design/index.html"]:  # fmt: skip
        assert (site / page).is_file(), page
    assert (site / "assets" / "figures" / "loop.png").is_file()  # served from benchmarks/figures, not copied


def test_the_cli_page_is_click_s_own_help_for_every_command(site):
    html = unescape((site / "reference" / "cli" / "index.html").read_text(encoding="utf-8"))
    def walk(group, path):
        for name, command in group.commands.items():
            yield f"{path}-{name}", command
            yield from walk(command, f"{path}-{name}") if hasattr(command, "commands") else ()

    for anchor, command in walk(v2c_data.cli.cli, "v2c"):
        assert f'id="{anchor}"' in html, anchor
        assert command.get_short_help_str(limit=40).split("...")[0][:30] in html, anchor
        for option in command.params:
            assert option.opts[0] in html or not option.opts[0].startswith("-"), (anchor, option.opts[0])


def test_the_workspace_page_has_every_declared_schema_and_column(site):
    html = (site / "reference" / "workspace" / "index.html").read_text(encoding="utf-8")
    for name in ["CLIPS", "EXPORT", "ACTION_PREDICTIONS", "REJECTED", "PREDICTIONS", "TRACK", "SELECTION",
                 "DECISIONS", "DIFF"]:  # fmt: skip
        assert f'id="{name.lower()}"' in html, name
    for field in [*schema.PREDICTIONS, *DECISIONS]:
        assert f"<code>{field.name}</code>" in html, field.name
    assert "<td>D(o) = sum of centre steps, pixels</td>" in html  # the comment beside TRACK.displacement


def test_the_api_page_renders_the_docstrings_and_their_examples(site):
    html = (site / "reference" / "api" / "index.html").read_text(encoding="utf-8")
    assert 'id="v2c_data.workspace.Workspace"' in html and 'id="v2c_data.review.store.ReviewStore"' in html
    assert '<span class="gp">&gt;&gt;&gt; </span>' in html  # doctests highlighted as console sessions


def test_a_broken_link_fails_the_build(tmp_path):
    root = tmp_path / "checkout"
    shutil.copytree(ROOT / "docs", root / "docs")
    shutil.copy(ROOT / "mkdocs.yml", root / "mkdocs.yml")
    for folder in ["v2c_data", "annotations", "benchmarks"]:
        (root / folder).symlink_to(ROOT / folder)
    with open(root / "docs" / "design.md", "a", encoding="utf-8") as page:
        page.write("\nSee [the old page](guides/no-such-page.md).\n")
    result = build(root, tmp_path / "site")
    assert result.returncode != 0
    assert "no-such-page.md" in result.stdout + result.stderr


def load_pictures():
    spec = importlib.util.spec_from_file_location("pictures", ROOT / "docs" / "hooks" / "pictures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_predicted_boxes_picture_is_drawn_from_a_real_run(sample_workspace, tmp_path):
    """`make docs-pictures` sets V2C_DOCS_PICTURES=docs/assets to refresh the committed picture."""
    pictures = load_pictures()
    out = Path(os.environ.get("V2C_DOCS_PICTURES") or tmp_path) / "predicted-boxes.jpg"
    row = pictures.predicted_boxes_picture(sample_workspace.root, out)
    image = cv2.imread(str(out))
    assert image.shape[:2] == (row["height"] * pictures.SCALE, row["width"] * pictures.SCALE)
    x1, y1, x2, y2 = (int(round(v)) * pictures.SCALE for v in row["object_selection"]["xyxy"])
    edge = image[(y1 + y2) // 2, x1 + 1].astype(int)  # on the object box's left edge, drawn green (BGR)
    assert edge[1] > 150 and edge[0] < 120 and edge[2] < 120, edge


def test_the_committed_pictures_are_those_the_tests_take():
    page = cv2.imread(str(ASSETS / "review-page.png"))
    assert page is not None and page.shape[:2] == (720, 1280)  # tests/review/test_browser.py, 1280x720
    boxes = cv2.imread(str(ASSETS / "predicted-boxes.jpg"))
    assert boxes is not None and boxes.shape[0] >= 480
