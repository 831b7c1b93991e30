"""The one exception type users see: a one-line message naming file, value and fix."""


class Zf3dError(Exception):
    """Bad input or an unrecoverable condition, reported as one line by the CLI.

    The message should name the file, the offending value and what to do about it.
    """
