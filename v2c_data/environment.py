"""Versions of v2c and its main dependencies, for bug reports (``v2c env``)."""

from __future__ import annotations

import platform
import shutil
from importlib import metadata

PACKAGES = ("pyarrow", "pandas", "numpy", "opencv-python-headless", "gradio", "pycocoevalcap",
            "lemminflect", "rapidfuzz", "torch", "torchvision", "transformers", "datasets")  # fmt: skip


def describe_environment() -> dict[str, str]:
    """Return ``{name: version}`` for Python, the platform, Java and the main packages."""
    info = {"v2c-data": metadata.version("v2c-data"), "python": platform.python_version(),
            "platform": platform.platform(), "java": shutil.which("java") or "not found"}  # fmt: skip
    for name in PACKAGES:
        try:
            info[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            info[name] = "not installed"
    return info
