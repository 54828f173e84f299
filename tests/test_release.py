"""Release hygiene: one version (pyproject.toml) shown by `v2c --version` and `v2c env`, a LICENSE that matches
pyproject's licence, a CHANGELOG entry for the version. Regression for issue 35."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from click.testing import CliRunner

import v2c_data
from v2c_data.cli import cli

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]


def test_version_and_env_show_pyproject_s_version():
    version = PROJECT["version"]
    shown = CliRunner().invoke(cli, ["--version"], prog_name="v2c")
    assert shown.exit_code == 0 and shown.output.strip() == f"v2c, version {version}"
    env = CliRunner().invoke(cli, ["env"])
    assert env.exit_code == 0 and f"v2c-data: {version}\n" in env.output
    assert v2c_data.__version__ == version
    assert "__version__ =" not in (ROOT / "v2c_data" / "__init__.py").read_text(encoding="utf-8")  # one place


def test_license_file_is_the_licence_pyproject_names():
    assert PROJECT["license"] == "Apache-2.0"
    text = (ROOT / "LICENSE").read_text(encoding="utf-8")
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text


def test_changelog_has_an_entry_for_this_version_newest_first():
    text = (ROOT / "CHANGELOG.md").read_text(encoding="utf-8")
    releases = re.findall(r"^## \[([^\]]+)\]", text, flags=re.M)
    assert releases and releases[0] == "Unreleased"
    assert PROJECT["version"] in releases
    assert "keepachangelog.com" in text


def test_readme_is_short_and_its_links_resolve():
    """The README is read in five minutes; the rest lives in docs/ (issue 35)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    local = [t for t in targets if "://" not in t]
    assert "docs/getting-started.md" in local and "docs/assets/review-page.png" in local
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing, f"README.md links to missing files: {missing}"
