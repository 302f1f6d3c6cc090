"""Thin Zenoh node of the drive bridge: one axis, a drive endpoint, an absolute schedule at Ts.

Every cycle k (deadline ``t0 + k·Ts``): the commands that arrived are handed to the core, the core's
demand goes to the drive through the endpoint, and the answer becomes ``DriveFeedback(seq=k)`` on the
axis's feedback key (an unanswered cycle publishes nothing; deadlines missed by more than a period are
skipped, counted in ``skipped_cycles``, and their ``seq`` values left unused). Between cycles the node
waits on the command inbox until the next deadline.

Health (``hil/{rig}/service/bridge-{axis}/health``): counters of the core and the endpoint, figures
``requested_period_us``, ``period_mean_us`` / ``period_max_us`` (the cycle actually achieved, measured
send to send), ``round_trip_p50_us`` / ``_p99_us`` / ``_max_us`` and ``too_slow`` (1 when the drive's
median round trip exceeds Ts; also logged as a warning). Status ``faulted`` while a bridge fault is
latched (drive lost, command watchdog), ``unstable`` while the drive is too slow for Ts.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Unpack

from protocols import Axis, DriveCommand, HealthStatus, ProtocolError
from protocols.bus import Bus
from protocols.node import (
    STANDARD_COUNTERS,
    Counters,
    NodeContext,
    NodeOptions,
    TotalsMirror,
)
from protocols.node_shell import LOG_FORMAT, ShellOptions, node_main, open_node
from services.bridge.core import BridgeConfig, BridgeCore
from services.bridge.endpoint import DriveEndpoint, LinUdpEndpoint, LinUdpEndpointConfig

log = logging.getLogger(__name__)

_HEALTH_EVERY_S = 0.25
_MIN_REPLIES_FOR_SPEED = 50

# node counter <- (source, name): the core's and the endpoint's absolute counters, published as deltas.
_COUNTER_SOURCES: dict[str, tuple[str, str]] = {
    "frames_out": ("core", "feedback"),
    "late_inputs": ("core", "late"),
    "missing_inputs": ("core", "missed_replies"),
    "duplicates": ("core", "duplicates"),
    "command_timeouts": ("core", "command_timeouts"),
    "drive_lost": ("core", "drive_lost"),
    "acknowledged": ("core", "acknowledged"),
    "skipped_cycles": ("core", "skipped"),
    "drive_requests": ("endpoint", "requests"),
    "drive_replies": ("endpoint", "replies"),
    "drive_timeouts": ("endpoint", "timeouts"),
    "drive_malformed": ("endpoint", "malformed"),
    "drive_foreign": ("endpoint", "foreign"),
    "drive_stale": ("endpoint", "stale"),
    "drive_unconfirmed": ("endpoint", "unconfirmed"),
    "drive_unmapped": ("endpoint", "unmapped"),
    "drive_saturated": ("endpoint", "saturated"),
}
_OWN_COUNTERS = ("overruns",)


@dataclass(frozen=True)
class BridgeNodeConfig:
    """Everything ``rc-hil bridge linudp`` runs with.

    Parameters
    ----------
    endpoint : LinUdpEndpointConfig
        The drive (address, ports, per-cycle timeout, command mode, encoder scale).
    node : NodeOptions
        Rig and Zenoh session options.
    bridge : BridgeConfig
        Watchdog lengths; its ``mode`` must equal the endpoint's.
    axis : Axis
        Which drive keys this bridge serves.
    period_s : float
        Requested cycle Ts (the paper's 500 us by default).
    """

    endpoint: LinUdpEndpointConfig
    node: NodeOptions = field(default_factory=NodeOptions)
    bridge: BridgeConfig = field(default_factory=BridgeConfig)
    axis: Axis = Axis.A
    period_s: float = 0.0005

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError(f"period_s must be > 0, got {self.period_s!r}")
        if self.bridge.mode != self.endpoint.mode:
            raise ValueError(
                f"bridge mode {self.bridge.mode} differs from endpoint mode {self.endpoint.mode}"
            )
        Axis(self.axis)

    @property
    def service(self) -> str:
        """Service name on the health key: ``bridge-a`` / ``bridge-b``."""
        return f"bridge-{Axis(self.axis).value.lower()}"

    def to_dict(self) -> dict[str, Any]:
        """Effective configuration, JSON-ready (``--check-config``)."""
        endpoint = asdict(self.endpoint)
        endpoint["mode"] = str(self.endpoint.mode)
        return {
            "service": self.service,
            "axis": Axis(self.axis).value,
            "period_s": self.period_s,
            "endpoint": endpoint,
            "bridge": {**asdict(self.bridge), "mode": str(self.bridge.mode)},
            "node": self.node.to_dict(),
        }


class _Health:
    """Copies core/endpoint counters and timing figures into the node's health state."""

    def __init__(self, node: NodeContext, core: BridgeCore, endpoint: DriveEndpoint, period_s: float) -> None:
        self.node, self.core, self.endpoint, self.period_s = node, core, endpoint, period_s
        self._mirror = TotalsMirror(node.counters)
        self.too_slow = False
        node.figures.set("requested_period_us", period_s * 1e6)

    def update(self) -> None:
        sources = {"core": self.core.counters(), "endpoint": self.endpoint.counters()}
        self._mirror.update(
            {name: sources[source].get(key, 0) for name, (source, key) in _COUNTER_SOURCES.items()}
        )
        for name, value in self.endpoint.figures().items():
            self.node.figures.set(name, value)
        replies = sources["endpoint"].get("replies", 0)
        round_trip_us = self.endpoint.figures().get("round_trip_p50_us")
        too_slow = (
            replies >= _MIN_REPLIES_FOR_SPEED
            and round_trip_us is not None
            and (round_trip_us > self.period_s * 1e6)
        )
        if too_slow and not self.too_slow:
            log.warning(
                "the drive answers in %.0f us (median round trip), slower than the requested Ts of %.0f us: "
                "the loop cannot run at Ts through this drive",
                round_trip_us,
                self.period_s * 1e6,
            )
        self.too_slow = too_slow
        self.node.figures.set("too_slow", 1.0 if too_slow else 0.0)
        if self.core.fault is not None:
            status = HealthStatus.FAULTED
        elif too_slow:
            status = HealthStatus.UNSTABLE
        else:
            status = HealthStatus.RUNNING
        if status != self.node.status:
            self.node.set_status(status)


def run(
    config: BridgeNodeConfig,
    *,
    endpoint: DriveEndpoint | None = None,
    bus: Bus | None = None,
    **shell: Unpack[ShellOptions],
) -> int:
    """Run the bridge until ``stop`` (or SIGINT/SIGTERM); returns the exit code.

    ``endpoint`` and ``bus`` default to the LinUDP endpoint of ``config`` and a Zenoh bus.
    """
    endpoint = LinUdpEndpoint(config.endpoint) if endpoint is None else endpoint
    core = BridgeCore(config.bridge)
    counters = Counters(*[n for n in _COUNTER_SOURCES if n not in STANDARD_COUNTERS], *_OWN_COUNTERS)
    period_ns = round(config.period_s * 1e9)
    endpoint.open()
    try:
        with open_node(config.service, config, counters=counters, bus=bus, **shell) as node:
            inbox = node.bus.inbox([node.keys.command(config.axis)])
            feedback_out = node.control_publisher(node.keys.feedback(config.axis))
            health = _Health(node, core, endpoint, config.period_s)

            def take(payload: bytes) -> None:
                try:
                    command = DriveCommand.decode(payload)
                except ProtocolError:
                    node.counters.add("rejected_frames")
                    return
                node.counters.add("frames_in")
                before = core.counters()["rejected"]
                core.on_command(command)
                if core.counters()["rejected"] > before:
                    node.counters.add("rejected_frames")

            deadline = time.monotonic_ns()
            next_health = deadline
            try:
                while not node.stop:
                    while (message := inbox.recv(0)) is not None:
                        take(message.payload)
                    reading = endpoint.exchange(core.demand())
                    feedback = core.on_reading(reading, time.time_ns())
                    if feedback is not None:
                        feedback_out.put_frame(feedback)
                    now = time.monotonic_ns()
                    if now >= next_health:
                        health.update()
                        next_health = now + int(_HEALTH_EVERY_S * 1e9)
                    deadline += period_ns
                    if now > deadline:
                        node.counters.add("overruns")
                        if now - deadline > period_ns:
                            # Skip the missed deadlines instead of bursting to catch up; their seq
                            # values stay unused, so seq keeps counting time.
                            missed = (now - deadline) // period_ns
                            core.skip(missed)
                            deadline += missed * period_ns
                        continue
                    while not node.stop and (now := time.monotonic_ns()) < deadline:
                        message = inbox.recv((deadline - now) / 1e9)
                        if message is not None:
                            take(message.payload)
            finally:
                health.update()
                inbox.close()
    finally:
        endpoint.close()
    return 0


def main(config: BridgeNodeConfig) -> int:
    """Entry point of ``rc-hil bridge linudp``."""
    return node_main(run, config, log_format=LOG_FORMAT)
