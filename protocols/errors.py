"""The one error type of an invalid configuration, for every layer that reads one."""

from __future__ import annotations

__all__ = ["ConfigError"]


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names the parameter."""
