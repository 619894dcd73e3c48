"""The library's own exception types."""

from __future__ import annotations

__all__ = ["ConfigError"]


class ConfigError(ValueError):
    """A configuration (or a checkpoint) that cannot run; raised before anything is built or trained.

    Entry points print its message as one paragraph and exit with code 2.
    """
