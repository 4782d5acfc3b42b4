"""Errors that are the user's to fix: the CLI prints them as one line and exits non-zero."""


class UserError(Exception):
    """Bad input (a malformed level, a missing file, a bad argument, a dead server).

    `str(error)` is one line that names the problem; the CLI prints it and exits with code 2.
    """
