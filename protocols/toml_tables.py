"""The one TOML -> dataclass builder: a file read into a document, a table of it built into a configuration.

The emulator's bench description (:mod:`plant_emulator.config`) and the drive services' tables
(:mod:`services.drive.settings`) both read the run's TOML file with :func:`read_toml` and build their
frozen dataclasses with :func:`build_dataclass`. The two word an unknown key differently, and users and
tests know those messages, so the wording is a parameter of the builder rather than one of them changed.
Standard library only: a process that reads a configuration loads no transport.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from protocols.errors import ConfigError

__all__ = ["UNKNOWN_KEY", "UNKNOWN_KEY_IN_TABLE", "build_dataclass", "read_toml"]

UNKNOWN_KEY = "{key}: unknown key (known: {known})"
"""An unknown key, named with its table (the services' tables)."""
UNKNOWN_KEY_IN_TABLE = "{key}: unknown key in {table} (known: {known})"
"""An unknown key and where it was found, ``[drive_a]`` or ``top level`` (the bench description)."""

T = TypeVar("T")
Reword = Callable[[type, str, ConfigError], ConfigError | None]
"""``(cls, prefix, error)`` -> the error to raise instead of a constructor's, or ``None`` to keep it."""


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file.

    Raises
    ------
    ConfigError
        If the file cannot be read or is not valid TOML (the message names the file).
    """
    file = Path(path)
    try:
        with file.open("rb") as handle:
            return tomllib.load(handle)
    except OSError as error:
        raise ConfigError(f"config file {file}: {error.strerror}") from error
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"config file {file}: invalid TOML: {error}") from error


def _require(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"{name}: {message}")


def _check_scalar(value: Any, annotation: Any, name: str) -> Any:
    # bool is an int subclass; TOML distinguishes them, and so do we.
    if annotation is float:
        _require(
            isinstance(value, int | float) and not isinstance(value, bool),
            name,
            f"expected a number, got {type(value).__name__}",
        )
        return float(value)
    if annotation is int:
        _require(
            isinstance(value, int) and not isinstance(value, bool),
            name,
            f"expected an integer, got {type(value).__name__}",
        )
        return value
    raise ConfigError(f"{name}: unsupported field type {annotation!r}")


def build_dataclass(
    cls: type[T],
    data: Mapping[str, Any],
    prefix: str,
    *,
    unknown_key: str = UNKNOWN_KEY,
    typed: bool = False,
    reword: Reword | None = None,
) -> T:
    """``cls(**data)``, refusing keys ``cls`` has no field for.

    Parameters
    ----------
    cls
        A dataclass whose constructor validates its values (raising :class:`ConfigError`).
    data
        One table of the document; missing keys keep their defaults.
    prefix
        What names the table's keys in messages: ``""`` at top level, else the table's name and a dot.
    unknown_key
        The message of an unknown key, with ``{key}`` (prefixed), ``{table}`` and ``{known}``.
    typed
        Check each value against its field's type (``int``, ``float``, or a dataclass built from a
        sub-table with the same options); otherwise the constructor alone checks.
    reword
        Turns a constructor's :class:`ConfigError` into the one raised (e.g. naming the table).
    """
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    known = {f.name for f in fields}
    unknown = sorted(set(data) - known)
    if unknown:
        where = f"[{prefix.rstrip('.')}]" if prefix else "top level"
        raise ConfigError(
            unknown_key.format(key=f"{prefix}{unknown[0]}", table=where, known=", ".join(sorted(known)))
        )
    values = dict(data)
    if typed:
        hints = typing.get_type_hints(cls)
        for key, value in data.items():
            annotation = hints[key]
            name = f"{prefix}{key}"
            if dataclasses.is_dataclass(annotation):
                _require(isinstance(value, Mapping), name, "expected a table")
                values[key] = build_dataclass(
                    annotation, value, f"{name}.", unknown_key=unknown_key, typed=True, reword=reword
                )
            else:
                _require(not isinstance(annotation, types.UnionType), name, "unsupported optional field")
                values[key] = _check_scalar(value, annotation, name)
    try:
        return cls(**values)
    except ConfigError as error:
        replacement = reword(cls, prefix, error) if reword is not None else None
        if replacement is None:
            raise
        raise replacement from None
