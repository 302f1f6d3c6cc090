"""Reading the run's TOML file for a drive-owning service: the document, the bench, one table, one config.

One TOML file describes the bench and the services (``rc-hil up --config FILE``). The bench part uses the
emulator's layout (``period_ns``, ``[axis]``, ``[motor_a]``, ``[motor_b]``, ``[drive_a]``, ``[drive_b]``,
``[encoder]``, ``[timing]``; see :mod:`plant_emulator.config`); each service reads its own table
(:mod:`services.controller.settings`, :mod:`services.disturbance.settings`) and takes the drive-side facts
it needs from the bench part unless its table sets them. Tables of other services are left to them; an
unknown key inside a service's table is an error naming it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocols.errors import ConfigError
from protocols.toml_tables import build_dataclass, read_toml

if TYPE_CHECKING:
    from plant_emulator.config import EmulatorConfig

__all__ = ["bench_from_document", "build", "period_ns_of", "read_document", "table"]


def period_ns_of(ts_s: float | None) -> int | None:
    """A ``--ts`` value in seconds as whole nanoseconds (``None`` passes through).

    Raises
    ------
    ConfigError
        If ``ts_s`` is not finite and > 0, or not a whole number of nanoseconds.
    """
    if ts_s is None:
        return None
    if not (math.isfinite(ts_s) and ts_s > 0.0):
        raise ConfigError(f"ts: must be finite and > 0, got {ts_s!r}")
    period_ns = round(ts_s * 1e9)
    if abs(period_ns - ts_s * 1e9) > 1e-3:
        raise ConfigError(f"ts: must be a whole number of nanoseconds, got {ts_s!r}")
    return period_ns


def read_document(path: str | Path | None) -> dict[str, Any]:
    """Parse the TOML file (an empty document for ``None``).

    Raises
    ------
    ConfigError
        If the file cannot be read or is not valid TOML.
    """
    if path is None:
        return {}
    return read_toml(path)


def bench_from_document(document: Mapping[str, Any]) -> EmulatorConfig:
    """The bench part of the document (the emulator's keys only) as an :class:`EmulatorConfig`.

    Raises
    ------
    ConfigError
        A bench table the emulator refuses.
    """
    # The bench tables are the emulator's layout and its builder checks them. Imported here, on use, so
    # that importing a drive service (its core, node or CLI) does not load the emulator package.
    from plant_emulator.config import EmulatorConfig, config_from_mapping

    bench_keys = {f.name for f in dataclasses.fields(EmulatorConfig)}
    return config_from_mapping({key: value for key, value in document.items() if key in bench_keys})


def table(document: Mapping[str, Any], name: str) -> dict[str, Any]:
    """The document's ``[name]`` table (empty when absent); raises if it is not a table."""
    found = document.get(name, {})
    if not isinstance(found, Mapping):
        raise ConfigError(f"{name}: expected a table")
    return dict(found)


def build(cls: type, values: Mapping[str, Any], prefix: str) -> Any:
    """``cls(**values)``, refusing unknown keys; errors are prefixed with the table's name ``prefix``."""
    return build_dataclass(cls, values, f"{prefix}.", reword=_name_the_table)


def _name_the_table(cls: type, prefix: str, error: ConfigError) -> ConfigError:
    return ConfigError(f"{prefix.rstrip('.')}: {error}")
