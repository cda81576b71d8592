"""User-facing errors. The CLI turns each into one line on stderr and exit code 2."""


class DmfInputError(ValueError):
    """Bad input from the user: a file, an argument, a shape. The message is one line, without a traceback."""


class MeshError(DmfInputError):
    """A mesh file that cannot be used: missing, unreadable, empty, non-triangular, non-finite or degenerate."""
