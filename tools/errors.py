"""Errors a user can cause: printed by `tools.cli` as one line, never as a traceback."""


class UserError(Exception):
    """A problem with what the user asked for (a file, a port, an argument): `str()` is one line."""
