"""Settings of ``rc-hil emulator``: the node's configuration, its pacing and command modes, its counters."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from protocols.keys import Axis, ServiceName
from protocols.modes import DriveControl, TimingMode
from protocols.node import NodeOptions

from .config import ConfigError, EmulatorConfig
from .config import config_with_period as config_with_period
from .drive import DemandLaw
from .emulator import AXES
from .linudp_face import PositionStreamDemand

__all__ = [
    "CORE_COUNTERS",
    "EXTRA_COUNTERS",
    "SERVICE",
    "DriveControl",
    "EmulatorNodeConfig",
    "TimingMode",
    "config_with_period",
    "demand_laws",
]

SERVICE = ServiceName.EMULATOR

CORE_COUNTERS = tuple(
    f"{name}_{axis.value.lower()}"
    for name in ("missed", "late", "stale", "rejected", "faults")
    for axis in AXES
)
EXTRA_COUNTERS = ("samples", "overruns", "lockstep_timeouts", *CORE_COUNTERS)
"""Counters beyond :data:`protocols.node.STANDARD_COUNTERS` in the emulator's health frames."""


def demand_laws(config: EmulatorConfig, mode: DriveControl) -> dict[Axis, DemandLaw]:
    """The drives' command-mode laws: position-stream puts the drive's position loop on axis A."""
    if DriveControl(mode) is DriveControl.POSITION_STREAM:
        return {Axis.A: PositionStreamDemand.for_bench(config, Axis.A)}
    return {}


@dataclass(frozen=True)
class EmulatorNodeConfig:
    """Everything ``rc-hil emulator`` runs with.

    Parameters
    ----------
    emulator
        Bench, drive and timing configuration (``period_ns`` is Ts).
    node
        Rig and Zenoh session options shared by every node.
    mode
        Real-time or lockstep pacing.
    samples
        Number of feedback samples to publish, ``None`` to run until stopped.
    startup_timeout_s
        Lockstep: longest wait for the first commands (sample 0) before running on regardless.
    health_period_s
        Period of the health frames.
    command_mode
        ``current`` or ``position-stream`` (drive A's internal position controller).
    linudp_ports
        Axes served over LinUDP V2 instead of Zenoh, with their UDP port (real time only).
    linudp_host
        Address the LinUDP face binds.
    """

    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)
    node: NodeOptions = field(default_factory=NodeOptions)
    mode: TimingMode = TimingMode.REALTIME
    samples: int | None = None
    startup_timeout_s: float = 30.0
    health_period_s: float = 0.5
    command_mode: DriveControl = DriveControl.CURRENT
    linudp_ports: Mapping[Axis, int] = field(default_factory=dict)
    linudp_host: str = "127.0.0.1"

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", TimingMode(self.mode))
        try:
            object.__setattr__(self, "command_mode", DriveControl(self.command_mode))
        except ValueError:
            raise ConfigError(
                f"command_mode: must be 'current' or 'position-stream', got {self.command_mode!r}"
            ) from None
        ports = {Axis(axis): port for axis, port in self.linudp_ports.items()}
        object.__setattr__(self, "linudp_ports", ports)
        for axis, port in ports.items():
            if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
                raise ConfigError(f"linudp_port_{axis.value.lower()}: not a UDP port: {port!r}")
        if ports and self.mode is TimingMode.LOCKSTEP:
            raise ConfigError("linudp_ports: the LinUDP face runs in real time only (no lockstep)")
        if self.samples is not None and (isinstance(self.samples, bool) or self.samples < 1):
            raise ConfigError(f"samples: must be >= 1 (or None to run forever), got {self.samples!r}")
        if not self.startup_timeout_s > 0:
            raise ConfigError(f"startup_timeout_s: must be > 0, got {self.startup_timeout_s!r}")
        if not self.health_period_s > 0:
            raise ConfigError(f"health_period_s: must be > 0, got {self.health_period_s!r}")

    def to_dict(self) -> dict[str, Any]:
        """Effective configuration, JSON-ready (``--check-config``)."""
        return {
            "service": SERVICE,
            "mode": self.mode.value,
            "samples": self.samples,
            "startup_timeout_s": self.startup_timeout_s,
            "health_period_s": self.health_period_s,
            "command_mode": self.command_mode.value,
            "linudp_ports": {axis.value: port for axis, port in self.linudp_ports.items()},
            "linudp_host": self.linudp_host,
            "emulator": self.emulator.to_dict(),
            "node": self.node.to_dict(),
        }
