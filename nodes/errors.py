"""Errors meant for the user."""


class UserError(Exception):
    """An error whose message is meant for the user: printed as one line, exit code ``code``."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code
