"""The ``v2c`` console script's entry point: :mod:`v2c_data.cli` is imported here, inside the same Ctrl+C
handling as the command itself, so that Ctrl+C while the command still imports (its first ~0.2 s) ends as it
does later: ``aborted``, exit status 130, no traceback.
"""

from __future__ import annotations

import sys


def main() -> None:
    """Run the ``v2c`` command (:func:`v2c_data.cli.main`)."""
    try:
        from v2c_data.cli import main as command

        command()
    except KeyboardInterrupt:  # during the imports (later ones are click's Abort, handled by the command)
        print("aborted", flush=True)
        sys.exit(130)
