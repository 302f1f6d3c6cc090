"""Disturbance configuration from the run's TOML file: bench facts, ``[disturbance]``, then the command line.

The file's layout and the shared reading: :mod:`services.drive.settings`. The disturbance's tables::

    [disturbance]
    velocity_filter_cutoff_rad_s = 2000.0

    [disturbance.load]
    model = "spring_damper"          # or "constant", "periodic"
    stiffness_n_per_m = 500.0
    damping_n_s_per_m = 100.0

The sample period, the encoder scale (``encoder.metres_per_count``), drive B's peak current (the demand
limit) and motor B's force constant are taken from the bench part unless ``[disturbance]`` sets them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from protocols.errors import ConfigError
from services.disturbance.core import ConstantForce, DisturbanceConfig, LoadModel, PeriodicForce, SpringDamper
from services.drive.settings import build, table

if TYPE_CHECKING:
    from plant_emulator.config import EmulatorConfig

__all__ = ["LOAD_MODELS", "disturbance_config", "load_model"]

LOAD_MODELS: dict[str, type] = {
    "spring_damper": SpringDamper,
    "constant": ConstantForce,
    "periodic": PeriodicForce,
}
"""Names of the load models accepted in ``[disturbance.load] model``."""


def load_model(values: Mapping[str, Any], period_ns: int) -> LoadModel:
    """Build a load model from ``{"model": name, **parameters}``.

    A periodic load may give ``via_points`` and ``knot_span_s`` instead of ``period_samples`` to lock its
    period to the trajectory's (:meth:`PeriodicForce.for_trajectory`).
    """
    values = dict(values)
    name = values.pop("model", "spring_damper")
    if name not in LOAD_MODELS:
        raise ConfigError(f"disturbance.load.model: expected one of {sorted(LOAD_MODELS)}, got {name!r}")
    if name == "periodic" and ("via_points" in values or "knot_span_s" in values):
        try:
            via_points = values.pop("via_points")
            knot_span_s = values.pop("knot_span_s")
        except KeyError as missing:
            raise ConfigError(f"disturbance.load.{missing.args[0]}: needed with the other") from None
        if "period_samples" in values:
            raise ConfigError("disturbance.load.period_samples: give it or via_points/knot_span_s")
        unknown = sorted(set(values) - {"amplitude_n", "phase_rad", "offset_n"})
        if unknown:
            raise ConfigError(f"disturbance.load.{unknown[0]}: unknown key")
        return PeriodicForce.for_trajectory(via_points, knot_span_s, period_ns, **values)
    return build(LOAD_MODELS[name], values, "disturbance.load")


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
    found = table(document or {}, "disturbance")
    load_values = dict(found.pop("load", {}))
    values.update(found)
    values.update({key: value for key, value in overrides.items() if value is not None})
    cli_load = {key: value for key, value in (load or {}).items() if value is not None}
    if "model" in cli_load and cli_load["model"] != load_values.get("model", "spring_damper"):
        load_values = {}
    load_values.update(cli_load)
    values["load"] = load_model(load_values, values["period_ns"])
    return build(DisturbanceConfig, values, "disturbance")
