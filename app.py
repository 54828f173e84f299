"""Start the review UI: ``python app.py WORKSPACE [--host 127.0.0.1] [--port 7860] [--auth users.json]``.

The same as ``v2c review WORKSPACE``.
"""

from v2c_data.cli import main

if __name__ == "__main__":
    import sys

    main(["review", *sys.argv[1:]])
