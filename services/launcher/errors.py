"""The launcher's one error type, below every launcher module that raises it."""

from __future__ import annotations

__all__ = ["LaunchError"]


class LaunchError(RuntimeError):
    """A run cannot start (a busy rig or port, a service that failed to start) or a service died in it."""
