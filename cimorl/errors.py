"""The library's own exception types."""

from __future__ import annotations

__all__ = ["ConfigError", "Interrupted"]


class ConfigError(ValueError):
    """A configuration (or a checkpoint) that cannot run; raised before anything is built or trained.

    Entry points print its message as one paragraph and exit with code 2.
    """


class Interrupted(Exception):
    """A run stopped by SIGINT or SIGTERM after finishing (and saving) the iteration in progress.

    Attributes:
        signum: the signal received; entry points exit with ``128 + signum`` (130 for Ctrl-C).
        checkpoint: the checkpoint written at the stop, to resume from.
    """

    def __init__(self, message: str, signum: int, checkpoint: str | None = None) -> None:
        super().__init__(message)
        self.signum, self.checkpoint = signum, checkpoint
