"""The protocol's one error type."""


class ProtocolError(ValueError):
    """A message or id is malformed. The message says what was wrong."""
