"""The parameters of one ``rc-hil up`` run, validated once and shared by every service it starts."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from protocols.endpoints import validate_endpoint
from protocols.keys import ServiceName
from protocols.modes import DriveControl, TimingMode
from protocols.realtime import RtPriority
from services.launcher.script import ScriptCommand, load_script
from services.monitor.thinning import DEFAULT_LIVE_RATE_HZ
from services.monitor.viewing import ViewerMode
from services.rc_trajectory.bspline import BSplineFilter


class Transport(StrEnum):
    """How the services talk: separate processes over Zenoh, or step objects in one process."""

    ZENOH = "zenoh"
    INPROC = "inproc"


#: Every service ``rc-hil up`` can start, in start order (the emulator last); ``--only`` names a subset.
SERVICES = (
    ServiceName.MONITOR,
    ServiceName.DISTURBANCE,
    ServiceName.CONTROLLER,
    ServiceName.TRAJECTORY,
    ServiceName.EMULATOR,
)
#: The control side of a split rig: without these the drive side has nothing to answer its feedback.
CONTROL_SIDE_REQUIRED = (ServiceName.DISTURBANCE, ServiceName.CONTROLLER, ServiceName.TRAJECTORY)


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs; ``as_dict()`` goes verbatim into ``summary.json["config"]``."""

    out_dir: Path
    mode: TimingMode = TimingMode.REALTIME
    transport: Transport = Transport.ZENOH
    cycles: int | None = 20
    duration_s: float | None = None
    degree: int = 3
    knot_span_s: float = 0.25
    ts_s: float = 0.0005
    gain: float = 1.0
    rc_start_cycle: int = 15
    fir_half_length: int = 4
    via_points_file: Path | None = None
    config_file: Path | None = None
    connect: tuple[str, ...] = ()
    router_listen: str = "tcp/127.0.0.1:7447"
    viewer: ViewerMode = ViewerMode.NONE
    grpc_port: int = 9876
    web_port: int = 9090
    web_host: str = "127.0.0.1"
    live_rate_hz: float = DEFAULT_LIVE_RATE_HZ
    no_emulator: bool = False
    rig: str = "bench"
    n_via_points: int = 20
    drive_control: DriveControl = DriveControl.CURRENT
    drive_wait_s: float = 10.0
    rt_priority: RtPriority = field(default_factory=RtPriority)
    allow_insecure: bool = False
    """``--no-emulator`` over a non-loopback router without credentials: run anyway (logged loudly)."""
    only: tuple[str, ...] = ()
    """``--only``: the services this launcher starts (empty: all of :data:`SERVICES`). A split rig (issue
    21) runs ``("emulator",)`` on the drive host and the others on the control host, each host with its
    own router, the routers linked (``router_connect``)."""
    router_connect: tuple[str, ...] = ()
    """Other hosts' routers the embedded router links to (router to router)."""
    zenoh_mode: str | None = None
    """``--zenoh-mode`` of every service (``None``: the nodes' default, peer; ``client`` in a split rig, so
    that every frame passes the host's router and its link, never a gossiped loopback address of the
    other host)."""
    peer_wait_s: float = 60.0
    """Split rig, drive side: longest wait for the control side's services before the emulator starts."""
    script_file: Path | None = None
    """Live commands to apply at given cycles (:mod:`services.launcher.script`)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "rt_priority", RtPriority.parse(self.rt_priority))
        if self.degree < 1:
            raise ValueError(f"degree must be >= 1, got {self.degree}")
        if not (math.isfinite(self.ts_s) and self.ts_s > 0):
            raise ValueError(f"ts_s must be a positive finite number, got {self.ts_s}")
        if not (math.isfinite(self.knot_span_s) and self.knot_span_s > 0):
            raise ValueError(f"knot_span_s must be a positive finite number, got {self.knot_span_s}")
        ratio = self.knot_span_s / self.ts_s
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(
                f"knot_span_s / ts_s must be a whole number of samples per knot (eq. 1), "
                f"got {self.knot_span_s} / {self.ts_s} = {ratio}"
            )
        if (self.cycles is None) == (self.duration_s is None):
            raise ValueError("give exactly one of cycles or duration_s")
        if self.cycles is not None and self.cycles < 1:
            raise ValueError(f"cycles must be >= 1, got {self.cycles}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be a positive finite number, got {self.duration_s}")
        if not (math.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"gain must be a positive finite number, got {self.gain}")
        if not (math.isfinite(self.drive_wait_s) and self.drive_wait_s > 0):
            raise ValueError(f"drive_wait_s must be a positive finite number, got {self.drive_wait_s}")
        if self.rc_start_cycle < 0:
            raise ValueError(f"rc_start_cycle must be >= 0, got {self.rc_start_cycle}")
        if not (math.isfinite(self.live_rate_hz) and self.live_rate_hz >= 0):
            raise ValueError(f"live_rate_hz must be a finite number >= 0, got {self.live_rate_hz}")
        if self.script_file is not None:
            self.script()  # a bad script is refused before anything starts

        self._check_split()

    def _check_split(self) -> None:
        only = tuple(dict.fromkeys(self.only))
        unknown = [name for name in only if name not in SERVICES]
        if unknown:
            raise ValueError(f"only: {', '.join(unknown)} not among {', '.join(SERVICES)}")
        object.__setattr__(self, "only", tuple(name for name in SERVICES if name in only))
        if self.only and "emulator" in self.only and len(self.only) > 1 and set(self.only) != set(SERVICES):
            raise ValueError(
                "only: the drive side of a split rig runs the emulator alone (--only emulator), the control "
                f"side the others (--only {','.join(SERVICES[:-1])}); got {','.join(self.only)}"
            )
        if self.only and "emulator" not in self.only:
            missing = [name for name in CONTROL_SIDE_REQUIRED if name not in self.only]
            if missing:
                raise ValueError(
                    f"only: the control side of a split rig needs {', '.join(missing)} as well "
                    "(the drive side's emulator waits for all of them)"
                )
            if self.no_emulator:
                raise ValueError(
                    "only: --only without the emulator already means a drive on another host "
                    "(rc-hil up --only emulator there); --no-emulator is for drive bridges"
                )
        if self.only == ("emulator",) and self.no_emulator:
            raise ValueError("only: --only emulator and --no-emulator contradict each other")
        if self.split and self.script_file is not None:
            raise ValueError(
                "only: --script is not supported on a split rig yet (its first commands must land before "
                "the first sample, which the other host's launcher starts); send live commands with "
                "rc-hil ctl"
            )
        object.__setattr__(
            self, "router_connect", tuple(validate_endpoint(e, "router_connect") for e in self.router_connect)
        )
        if self.zenoh_mode is not None and self.zenoh_mode not in ("peer", "client"):
            raise ValueError(f"zenoh_mode must be 'peer' or 'client', got {self.zenoh_mode!r}")
        if not (math.isfinite(self.peer_wait_s) and self.peer_wait_s > 0):
            raise ValueError(f"peer_wait_s must be a positive finite number, got {self.peer_wait_s}")

    @property
    def services(self) -> tuple[str, ...]:
        """The services this launcher starts, in start order (without the emulator for ``--no-emulator``)."""
        started = self.only or SERVICES
        return tuple(name for name in started if not (name == "emulator" and self.no_emulator))

    @property
    def split(self) -> bool:
        """Whether the rig's services are split across launchers (hosts): ``--only`` names a part."""
        return bool(self.only) and set(self.only) != set(SERVICES)

    @property
    def drive_side(self) -> bool:
        """The drive host of a split rig: this launcher runs the emulator, the control side runs elsewhere."""
        return self.split and "emulator" in self.only

    @property
    def control_side(self) -> bool:
        """The control host of a split rig: the emulator runs on another host (``--only emulator`` there)."""
        return self.split and "emulator" not in self.only

    @property
    def service_zenoh_mode(self) -> str | None:
        """The ``--zenoh-mode`` the services get: as given, else client in a split rig or when the router
        links to another host's, else their default (peer)."""
        if self.zenoh_mode is not None:
            return self.zenoh_mode
        return "client" if self.split or self.router_connect else None

    def script(self) -> list[ScriptCommand]:
        """The scripted commands (none without ``script_file``)."""
        return [] if self.script_file is None else load_script(self.script_file)

    @property
    def samples_per_knot(self) -> int:
        """N = T / Ts (eq. 1)."""
        return round(self.knot_span_s / self.ts_s)

    @property
    def samples_per_cycle(self) -> int:
        return self.samples_per_knot * self.n_via_points

    @property
    def knot_delay(self) -> int:
        """m: via-point i is reached m knots after control point i enters the filter (Fig. 2)."""
        return BSplineFilter(self.degree, self.samples_per_knot).knot_delay

    @property
    def total_samples(self) -> int:
        """Samples the emulator runs: whole cycles, or the duration rounded up to a sample.

        A cycle's last via-point is measured m knots after its last control point entered the filter,
        so ``cycles`` whole periods need m knots beyond ``cycles * n * N`` samples.
        """
        if self.cycles is not None:
            return self.cycles * self.samples_per_cycle + self.knot_delay * self.samples_per_knot
        assert self.duration_s is not None
        return math.ceil(self.duration_s / self.ts_s)

    @property
    def total_cycles(self) -> int:
        """Whole cycles whose cycle frame the run produces."""
        if self.cycles is not None:
            return self.cycles
        lead_in = self.knot_delay * self.samples_per_knot
        return max(0, (self.total_samples - lead_in) // self.samples_per_cycle)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready parameters (paths as strings, enums as values)."""
        out: dict[str, Any] = {}
        for key, value in asdict(self).items():
            if isinstance(value, Path):
                value = str(value)
            elif isinstance(value, StrEnum):
                value = value.value
            elif isinstance(value, tuple):
                value = list(value)
            out[key] = value
        out["rt_priority"] = self.rt_priority.cli_value()
        out["samples_per_knot"] = self.samples_per_knot
        out["total_samples"] = self.total_samples
        return out


@dataclass
class RunOutcome:
    """What ``rc-hil up`` reports back: where the files are and the exit codes."""

    out_dir: Path
    exit_codes: dict[str, int]
    interrupted: bool
