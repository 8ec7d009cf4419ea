"""The node runtime's error type (its own module: options, Rerun and the session all raise it)."""


class NodeStartError(RuntimeError):
    """The node could not start (unreachable router, bad config)."""
