"""User-facing errors. The CLI turns each into one line on stderr and exit code 2."""


class DmfInputError(ValueError):
    """Bad input from the user: a file, an argument, a shape. The message is one line, without a traceback."""


class MeshError(DmfInputError):
    """A mesh file that cannot be used: missing, unreadable, empty, non-triangular, non-finite or degenerate."""


def reject_unknown_keys(what: str, given, known) -> None:
    """Raise a DmfInputError naming the keys of `given` that are not in `known`: a config read back from disk
    must not lose a setting silently (a renamed or misspelt field would otherwise fall back to its default)."""
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise DmfInputError(f"{what}: unknown keys {', '.join(map(repr, unknown))} "
                            f"(expected some of {', '.join(sorted(known))})")
