"""The base error of v2c-data: the CLI prints these as one line (exit 1) instead of a traceback."""


class V2CError(Exception):
    """A failure caused by the input or the environment, with a message that names the input."""
