"""v2c-data: build, pre-annotate, review and export video -> robot-command datasets."""

__version__ = "0.1.0"
