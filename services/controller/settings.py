"""Controller and disturbance configuration from the run's TOML file and the bench description.

One TOML file describes the bench and the services (``rc-hil up --config FILE``). The bench part uses the
emulator's layout (``period_ns``, ``[axis]``, ``[motor_a]``, ``[motor_b]``, ``[drive_a]``, ``[drive_b]``,
``[encoder]``, ``[timing]``; see :mod:`plant_emulator.config`); the services read theirs from::

    [controller]
    position_gain_1_s = 88.0
    velocity_gain_a_s_per_m = 5.0
    integral_enabled = false

    [disturbance]
    velocity_filter_cutoff_rad_s = 2000.0

    [disturbance.load]
    model = "spring_damper"          # or "constant", "periodic"
    stiffness_n_per_m = 500.0
    damping_n_s_per_m = 100.0

The drive-side facts a service needs are taken from the bench part unless its table sets them: the sample
period, the encoder scale (``encoder.metres_per_count``), drive A's / B's peak current as the demand limit
and motor B's force constant. Tables of other services are left to them; an unknown key inside
``[controller]`` or ``[disturbance]`` is an error naming it.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from plant_emulator.config import EmulatorConfig, config_from_mapping
from services.controller.core import ControllerConfig, ControllerError
from services.disturbance.core import ConstantForce, DisturbanceConfig, LoadModel, PeriodicForce, SpringDamper

__all__ = [
    "LOAD_MODELS",
    "bench_from_document",
    "controller_config",
    "disturbance_config",
    "load_model",
    "period_ns_of",
    "read_document",
]

LOAD_MODELS: dict[str, type] = {
    "spring_damper": SpringDamper,
    "constant": ConstantForce,
    "periodic": PeriodicForce,
}
"""Names of the load models accepted in ``[disturbance.load] model``."""

_BENCH_KEYS = frozenset(f.name for f in dataclasses.fields(EmulatorConfig))


def period_ns_of(ts_s: float | None) -> int | None:
    """A ``--ts`` value in seconds as whole nanoseconds (``None`` passes through).

    Raises
    ------
    ControllerError
        If ``ts_s`` is not finite and > 0, or not a whole number of nanoseconds.
    """
    if ts_s is None:
        return None
    if not (math.isfinite(ts_s) and ts_s > 0.0):
        raise ControllerError(f"ts: must be finite and > 0, got {ts_s!r}")
    period_ns = round(ts_s * 1e9)
    if abs(period_ns - ts_s * 1e9) > 1e-3:
        raise ControllerError(f"ts: must be a whole number of nanoseconds, got {ts_s!r}")
    return period_ns


def read_document(path: str | Path | None) -> dict[str, Any]:
    """Parse the TOML file (an empty document for ``None``).

    Raises
    ------
    ControllerError
        If the file cannot be read or is not valid TOML.
    """
    if path is None:
        return {}
    file = Path(path)
    try:
        with file.open("rb") as handle:
            return tomllib.load(handle)
    except OSError as error:
        raise ControllerError(f"config file {file}: {error.strerror}") from error
    except tomllib.TOMLDecodeError as error:
        raise ControllerError(f"config file {file}: invalid TOML: {error}") from error


def bench_from_document(document: Mapping[str, Any]) -> EmulatorConfig:
    """The bench part of the document (the emulator's keys only) as an :class:`EmulatorConfig`."""
    return config_from_mapping({key: value for key, value in document.items() if key in _BENCH_KEYS})


def _table(document: Mapping[str, Any], name: str) -> dict[str, Any]:
    table = document.get(name, {})
    if not isinstance(table, Mapping):
        raise ControllerError(f"{name}: expected a table")
    return dict(table)


def _build(cls: type, values: Mapping[str, Any], prefix: str) -> Any:
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ControllerError(f"{prefix}.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
    try:
        return cls(**values)
    except ControllerError as error:
        raise ControllerError(f"{prefix}: {error}") from None


def controller_config(
    bench: EmulatorConfig, document: Mapping[str, Any] | None = None, **overrides: Any
) -> ControllerConfig:
    """Controller configuration: bench facts, then ``[controller]``, then ``overrides`` (``None`` skipped).

    Parameters
    ----------
    bench
        Period, encoder scale and drive A's peak current (the default demand limit).
    document
        The parsed TOML document (its ``[controller]`` table).
    overrides
        :class:`ControllerConfig` fields given on the command line.
    """
    values: dict[str, Any] = {
        "period_ns": bench.period_ns,
        "metres_per_count": bench.encoder.metres_per_count,
        "current_limit_ma": bench.drive_a.peak_current_ma,
    }
    values.update(_table(document or {}, "controller"))
    values.update({key: value for key, value in overrides.items() if value is not None})
    return _build(ControllerConfig, values, "controller")


def load_model(values: Mapping[str, Any], period_ns: int) -> LoadModel:
    """Build a load model from ``{"model": name, **parameters}``.

    A periodic load may give ``via_points`` and ``knot_span_s`` instead of ``period_samples`` to lock its
    period to the trajectory's (:meth:`PeriodicForce.for_trajectory`).
    """
    values = dict(values)
    name = values.pop("model", "spring_damper")
    if name not in LOAD_MODELS:
        raise ControllerError(f"disturbance.load.model: expected one of {sorted(LOAD_MODELS)}, got {name!r}")
    if name == "periodic" and ("via_points" in values or "knot_span_s" in values):
        try:
            via_points = values.pop("via_points")
            knot_span_s = values.pop("knot_span_s")
        except KeyError as missing:
            raise ControllerError(f"disturbance.load.{missing.args[0]}: needed with the other") from None
        if "period_samples" in values:
            raise ControllerError("disturbance.load.period_samples: give it or via_points/knot_span_s")
        unknown = sorted(set(values) - {"amplitude_n", "phase_rad", "offset_n"})
        if unknown:
            raise ControllerError(f"disturbance.load.{unknown[0]}: unknown key")
        return PeriodicForce.for_trajectory(via_points, knot_span_s, period_ns, **values)
    return _build(LOAD_MODELS[name], values, "disturbance.load")


def disturbance_config(
    bench: EmulatorConfig,
    document: Mapping[str, Any] | None = None,
    load: Mapping[str, Any] | None = None,
    **overrides: Any,
) -> DisturbanceConfig:
    """Disturbance configuration: bench facts, then ``[disturbance]``, then ``load`` and ``overrides``.

    Parameters
    ----------
    bench
        Period, encoder scale, drive B's peak current and motor B's force constant.
    document
        The parsed TOML document (its ``[disturbance]`` table and ``[disturbance.load]`` sub-table).
    load
        Load parameters from the command line, merged over ``[disturbance.load]`` (a different ``model``
        replaces the table).
    overrides
        Other :class:`DisturbanceConfig` fields given on the command line (``None`` skipped).
    """
    values: dict[str, Any] = {
        "period_ns": bench.period_ns,
        "metres_per_count": bench.encoder.metres_per_count,
        "current_limit_ma": bench.drive_b.peak_current_ma,
        "force_constant_n_per_a": bench.motor_b.force_constant_n_per_a,
    }
    table = _table(document or {}, "disturbance")
    load_values = dict(table.pop("load", {}))
    values.update(table)
    values.update({key: value for key, value in overrides.items() if value is not None})
    cli_load = {key: value for key, value in (load or {}).items() if value is not None}
    if "model" in cli_load and cli_load["model"] != load_values.get("model", "spring_damper"):
        load_values = {}
    load_values.update(cli_load)
    values["load"] = load_model(load_values, values["period_ns"])
    return _build(DisturbanceConfig, values, "disturbance")
