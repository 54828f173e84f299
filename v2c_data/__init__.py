"""v2c-data: build, pre-annotate, review and export video -> robot-command datasets."""


def __getattr__(name: str) -> str:
    """``v2c_data.__version__``: the installed distribution's version, so pyproject.toml holds it in one place
    (read on first use: ``import v2c_data`` stays free of importlib.metadata)."""
    if name == "__version__":
        from importlib.metadata import version

        return version("v2c-data")
    raise AttributeError(f"module 'v2c_data' has no attribute {name!r}")
