"""The library's own exceptions that more than one package raises."""

from __future__ import annotations

__all__ = ["ConfigError"]


class ConfigError(ValueError):
    """A recipe's config cannot work; the message names the key and what to change.

    Examples:
        >>> try:
        ...     raise ConfigError("optim.lr must be > 0, got -1")
        ... except ValueError as err:
        ...     print(err)
        optim.lr must be > 0, got -1
    """
