"""Setup of an in-process run: the step objects' configurations, read as the Zenoh services read them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from plant_emulator.config import EmulatorConfig, config_with_period, load_config
from services.controller.core import ControllerConfig
from services.controller.settings import controller_config
from services.disturbance.core import DisturbanceConfig
from services.disturbance.settings import disturbance_config
from services.drive.settings import read_document
from services.launcher.run_config import RunConfig
from services.rc_trajectory.streamer import StreamerConfig
from services.rc_trajectory.viapoints import default_via_points, load_via_points

__all__ = ["InprocSetup", "load_setup"]


@dataclass(frozen=True)
class InprocSetup:
    """Configurations of the four step objects of one run (all with the run's Ts)."""

    emulator: EmulatorConfig
    controller: ControllerConfig
    disturbance: DisturbanceConfig
    streamer: StreamerConfig

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (``summary.json["config"]["inproc"]``)."""
        streamer = {
            name: getattr(self.streamer, name)
            for name in self.streamer.__dataclass_fields__
            if name != "via_points_m"
        }
        streamer["via_points_m"] = list(self.streamer.via_points_m)
        return {
            "emulator": self.emulator.to_dict(),
            "controller": self.controller.to_dict(),
            "disturbance": self.disturbance.to_dict(),
            "streamer": streamer,
        }


def load_setup(config: RunConfig) -> InprocSetup:
    """The step objects' configurations for ``config``, read as the Zenoh services read them.

    The bench comes from ``config.config_file`` through :func:`plant_emulator.config.load_config` (as
    ``rc-hil emulator --config``), the controller and disturbance from the same document through
    :mod:`services.controller.settings` (as ``rc-hil controller/disturbance --config``); ``config.ts_s``
    replaces the period for all three. The trajectory takes the run's degree, T, Kp, r and RC start, and
    starts from the first measured position (as ``rc-hil trajectory`` does by default).

    Raises
    ------
    ValueError
        A bad file or parameter (the message names it).
    """
    bench = load_config(config.config_file) if config.config_file is not None else EmulatorConfig()
    bench = config_with_period(bench, config.ts_s)
    document = read_document(config.config_file)
    via = (
        load_via_points(config.via_points_file)
        if config.via_points_file is not None
        else default_via_points(config.n_via_points)
    )
    if len(via) != config.n_via_points:
        raise ValueError(
            f"n_via_points: the run says {config.n_via_points}, the via-point file has {len(via)}"
        )
    streamer = StreamerConfig(
        via_points_m=via,
        degree=config.degree,
        knot_span_s=config.knot_span_s,
        ts_s=config.ts_s,
        gain=config.gain,
        r=config.fir_half_length,
        rc_start_cycle=config.rc_start_cycle,
        initial_position_m=None,
    )
    return InprocSetup(
        emulator=bench,
        controller=controller_config(bench, document),
        disturbance=disturbance_config(bench, document),
        streamer=streamer,
    )
