"""Real offline weights: where they are found, checked and loaded (what the Makefile installed, its licence,
its class names), one module per model family."""
