"""The error convention of the command line (DESIGN.md): user errors exit with status 2."""


class UserError(Exception):
    """A problem with the user's input: a missing or unreadable file, a bad value, an unknown key.

    The message names the file, key or value and what is wrong; the CLI prints it on one line
    and exits with status 2, without a traceback.
    """
