"""The run layer's error: a run that cannot start or continue."""


class RunError(RuntimeError):
    """A run cannot start or continue; the message says why and what to do."""
