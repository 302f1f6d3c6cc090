"""The parameter checks of a drive-owning service; they raise the one configuration error.

:class:`protocols.errors.ConfigError` is the error of every invalid configuration value, the emulator's,
the controller's and the disturbance's alike; the message names the parameter.
"""

from __future__ import annotations

import math

from protocols.errors import ConfigError

__all__ = ["require", "require_finite", "require_positive_or_inf"]


def require(condition: bool, name: str, message: str) -> None:
    """Raise :class:`ConfigError` ``"{name}: {message}"`` unless ``condition``."""
    if not condition:
        raise ConfigError(f"{name}: {message}")


def require_finite(value: object, name: str) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a finite int or float (not a bool)."""
    require(isinstance(value, int | float) and not isinstance(value, bool), name, "must be a number")
    require(math.isfinite(value), name, f"must be finite, got {value!r}")  # type: ignore[arg-type]


def require_positive_or_inf(value: object, name: str, inf_means: str) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a number > 0; ``inf`` passes (meaning ``inf_means``)."""
    require(
        isinstance(value, int | float) and not math.isnan(value) and value > 0.0,
        name,
        f"must be > 0 (inf: {inf_means})",
    )
