"""``python -m v2c_data``: the ``v2c`` command."""

from v2c_data._entry import main

if __name__ == "__main__":
    main()
