"""The one error type for bad input.

Every check of user input raises :class:`InputError` with a one-line message that names the file or
value and the problem; the command line prints it and exits with code 2.
"""


class InputError(ValueError):
    """Bad input: a file, value or argument that cannot be used, with a one-line reason."""
