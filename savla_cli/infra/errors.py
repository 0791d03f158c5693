"""The one error type a user sees: a one-line message naming the flag or file and what to do.

The CLI prints `error: <message>` and exits with code 2, without a traceback. Everything else
that escapes is a bug and keeps its traceback.
"""


class UserError(Exception):
    """Bad input: a flag, file or artifact reference the user can fix."""

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(message)
        self.message = " ".join(str(message).split())  # always one line
