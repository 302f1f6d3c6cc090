"""Controller configuration from the run's TOML file: bench facts, ``[controller]``, then the command line.

The file's layout and the shared reading: :mod:`services.drive.settings`. The controller's table::

    [controller]
    position_gain_1_s = 88.0
    velocity_gain_a_s_per_m = 5.0
    integral_enabled = false

The sample period, the encoder scale (``encoder.metres_per_count``) and drive A's peak current (the demand
limit) are taken from the bench part unless ``[controller]`` sets them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from services.controller.core import ControllerConfig
from services.drive.settings import build, table

if TYPE_CHECKING:
    from plant_emulator.config import EmulatorConfig

__all__ = ["controller_config"]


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
    values.update(table(document or {}, "controller"))
    values.update({key: value for key, value in overrides.items() if value is not None})
    return build(ControllerConfig, values, "controller")
