"""User-facing errors: reported as one line and a non-zero exit, never a traceback."""


class UserError(ValueError):
    """Bad input from a user (a file, an argument, a goal): the message says what and where."""
