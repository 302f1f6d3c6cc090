"""Drive endpoints: open, exchange one cycle, close. The LinUDP V2 one talks UDP to one drive.

A :class:`DriveEndpoint` hides the field bus: the bridge hands it a :class:`DriveDemand` (what the
protocols' ``DriveCommand`` asks of the drive) and gets back a :class:`DriveReading` (what goes into a
``DriveFeedback``), or ``None`` when the drive did not answer within the cycle's timeout. Other
hardware (an EtherCAT master, a DAQ card for analog-interface drives) implements the same protocol.

LinUDP is not a hard real-time protocol and carries no sequence number: :class:`LinUdpLink` drains
replies that arrive after their cycle's timeout (counted as ``stale``) before each send, drops
datagrams that do not come from the drive's address and port (``foreign``) or do not decode
(``malformed``), and measures the round trip and the achieved cycle period.
"""

from __future__ import annotations

import logging
import socket
import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

from protocols import EncoderScale, StatusWord
from protocols.linudp import (
    CONTROL_WORD_MASK,
    CURRENT_COMMAND_ID,
    DRIVE_PORT,
    FEEDBACK_RESPONSE,
    MASTER_PORT,
    MONITORING_CHANNELS,
    LinUdpError,
    MotionCommand,
    PositionScale,
    Request,
    Response,
    current_command,
    next_count,
    position_stream,
    state_from_linudp,
)
from protocols.modes import DriveControl

log = logging.getLogger(__name__)

_RECV_BYTES = 2048
_I16_MIN, _I16_MAX = -(2**15), 2**15 - 1
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1


@dataclass(frozen=True)
class DriveDemand:
    """One cycle's demand, in the units and bit meanings of ``protocols`` (control word bits, counts, mA).

    ``new`` says whether this is a new command (the bus command count changes) or a repeat of the
    previous one (count unchanged: the drive ignores it and holds the last set-point).
    """

    control_word: int
    demand_current_ma: int = 0
    demand_position_counts: int | None = None
    new: bool = True


@dataclass(frozen=True)
class DriveReading:
    """What the drive reported this cycle, in the units and bit meanings of ``protocols``."""

    status_word: int
    state: int
    warn_word: int
    error_code: int
    position_counts: int
    current_ma: int
    demand_current_ma: int


class DriveEndpoint(Protocol):
    """The field-bus side of the bridge."""

    def open(self) -> None:
        """Acquire the bus (socket, master, card)."""

    def exchange(self, demand: DriveDemand) -> DriveReading | None:
        """Send one cycle's demand and return the drive's answer, or ``None`` if none came in time."""

    def close(self) -> None:
        """Release the bus; idempotent."""

    def counters(self) -> dict[str, int]:
        """Monotonic event counters for the health frame."""

    def figures(self) -> dict[str, float]:
        """Timing figures (round trip, achieved period) for the health frame."""


class CycleTimer:
    """Round-trip times and the period between successive exchanges over a sliding window.

    Parameters
    ----------
    window : int
        How many recent cycles the percentiles cover.
    """

    def __init__(self, window: int = 2000) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._round_trip_ns: deque[int] = deque(maxlen=window)
        self._period_ns: deque[int] = deque(maxlen=window)
        self._last_start_ns: int | None = None

    def start(self, t_ns: int) -> None:
        """A cycle started at ``t_ns`` (monotonic)."""
        if self._last_start_ns is not None:
            self._period_ns.append(t_ns - self._last_start_ns)
        self._last_start_ns = t_ns

    def answered(self, round_trip_ns: int) -> None:
        """The cycle's reply came ``round_trip_ns`` after its send."""
        self._round_trip_ns.append(round_trip_ns)

    @staticmethod
    def _percentile(values: deque[int], q: float) -> float:
        ordered = sorted(values)
        return float(ordered[min(len(ordered) - 1, int(q * len(ordered)))])

    def figures(self) -> dict[str, float]:
        """``round_trip_*_us`` (p50, p99, max) and ``period_mean_us`` / ``period_max_us``."""
        out: dict[str, float] = {}
        if self._round_trip_ns:
            out["round_trip_p50_us"] = self._percentile(self._round_trip_ns, 0.5) / 1e3
            out["round_trip_p99_us"] = self._percentile(self._round_trip_ns, 0.99) / 1e3
            out["round_trip_max_us"] = max(self._round_trip_ns) / 1e3
        if self._period_ns:
            out["period_mean_us"] = sum(self._period_ns) / len(self._period_ns) / 1e3
            out["period_max_us"] = max(self._period_ns) / 1e3
        return out

    def round_trip_p50_ns(self) -> float | None:
        """Median round trip, ``None`` before the first reply."""
        return self._percentile(self._round_trip_ns, 0.5) if self._round_trip_ns else None


@dataclass(frozen=True)
class LinUdpLinkConfig:
    """Where the drive is and how long one cycle may wait for it.

    ``master_port`` defaults to LinUDP's fixed 41136; tests pass 0 (an ephemeral port).
    """

    drive_host: str
    drive_port: int = DRIVE_PORT
    master_host: str = "0.0.0.0"
    master_port: int = MASTER_PORT
    timeout_s: float = 0.0005

    def __post_init__(self) -> None:
        if not self.drive_host:
            raise ValueError("drive_host must not be empty")
        for name in ("drive_port", "master_port"):
            port = getattr(self, name)
            if not 0 <= port <= 65535 or (name == "drive_port" and port == 0):
                raise ValueError(f"{name}={port} is not a usable UDP port")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")


class LinUdpLink:
    """One LinUDP master socket talking to one drive: send a request, wait (bounded) for its reply.

    Counters: ``requests``, ``replies``, ``timeouts``, ``malformed``, ``foreign``, ``stale``.
    """

    def __init__(self, config: LinUdpLinkConfig) -> None:
        self.config = config
        self._sock: socket.socket | None = None
        self._drive_addr: tuple[str, int] | None = None
        self.timer = CycleTimer()
        self._counters = dict.fromkeys(
            ("requests", "replies", "timeouts", "malformed", "foreign", "stale"), 0
        )
        self.last_error: str = ""

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound master address (useful when ``master_port`` was 0)."""
        if self._sock is None:
            raise RuntimeError("link is not open")
        return self._sock.getsockname()[:2]

    def open(self) -> None:
        """Bind the master port and resolve the drive's address."""
        if self._sock is not None:
            return
        infos = socket.getaddrinfo(
            self.config.drive_host, self.config.drive_port, socket.AF_INET, socket.SOCK_DGRAM
        )
        self._drive_addr = infos[0][4][:2]
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.config.master_host, self.config.master_port))
        except OSError:
            sock.close()
            raise
        self._sock = sock

    def close(self) -> None:
        """Close the socket; idempotent."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> LinUdpLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def counters(self) -> dict[str, int]:
        """A copy of the event counters."""
        return dict(self._counters)

    def _drain(self, sock: socket.socket) -> None:
        # Replies that missed their cycle would otherwise be taken for this cycle's answer.
        sock.setblocking(False)
        try:
            while True:
                try:
                    _data, addr = sock.recvfrom(_RECV_BYTES)
                except (BlockingIOError, InterruptedError):
                    return
                except ConnectionRefusedError:
                    continue  # ICMP port unreachable from an earlier send
                self._counters["stale" if addr[:2] == self._drive_addr else "foreign"] += 1
        finally:
            sock.setblocking(True)

    def exchange(self, request: Request) -> Response | None:
        """Send ``request`` and return the drive's decoded reply, or ``None`` after ``timeout_s``.

        Datagrams from another address/port and replies that do not decode (or do not echo this
        request's definition masks) are counted and skipped while the cycle's time lasts.
        """
        sock = self._sock
        if sock is None or self._drive_addr is None:
            raise RuntimeError("link is not open: call open() first")
        self._drain(sock)
        payload = request.encode()
        t_send = time.monotonic_ns()
        self.timer.start(t_send)
        deadline = t_send + int(self.config.timeout_s * 1e9)
        self._counters["requests"] += 1
        try:
            sock.sendto(payload, self._drive_addr)
        except OSError as exc:
            self.last_error = f"send failed: {exc}"
            self._counters["timeouts"] += 1
            return None
        while True:
            remaining_ns = deadline - time.monotonic_ns()
            if remaining_ns <= 0:
                self._counters["timeouts"] += 1
                return None
            sock.settimeout(remaining_ns / 1e9)
            try:
                data, addr = sock.recvfrom(_RECV_BYTES)
            except TimeoutError:
                continue
            except ConnectionRefusedError:
                self.last_error = "drive port unreachable"
                continue
            finally:
                sock.settimeout(None)
            if addr[:2] != self._drive_addr:
                self._counters["foreign"] += 1
                continue
            try:
                response = Response.decode(data, expect=request)
            except LinUdpError as exc:
                self._counters["malformed"] += 1
                self.last_error = str(exc)
                continue
            self._counters["replies"] += 1
            self.timer.answered(time.monotonic_ns() - t_send)
            return response

    def too_slow_for(self, period_s: float) -> bool:
        """Whether the median round trip exceeds ``period_s`` (the drive cannot keep this Ts)."""
        p50 = self.timer.round_trip_p50_ns()
        return p50 is not None and p50 > period_s * 1e9


@dataclass(frozen=True)
class LinUdpEndpointConfig:
    """A LinUDP V2 drive as a :class:`DriveEndpoint`.

    Parameters
    ----------
    link : LinUdpLinkConfig
        Addresses, ports and the per-cycle timeout.
    mode : DriveControl
        Current mode sends the demand current each cycle; position-stream mode streams the demand
        position (``DriveDemand.demand_position_counts``) to the drive's own position controller.
    metres_per_count : float
        Encoder count size of ``DriveFeedback.position_counts`` (1e-6 on the paper's bench).
    current_command_id : tuple of int
        ``(master_id, sub_id)`` of the current-command motion command (see the assumption in
        :mod:`protocols.linudp`).
    demand_current_channel : int, optional
        Monitoring channel (1..4) the drive is configured to report its demand current on (mA). Without
        it the reading's demand current is the commanded one (current mode) or the actual one.
    """

    link: LinUdpLinkConfig
    mode: DriveControl = DriveControl.CURRENT
    metres_per_count: float = 1e-6
    current_command_id: tuple[int, int] = CURRENT_COMMAND_ID
    demand_current_channel: int | None = None

    def __post_init__(self) -> None:
        DriveControl(self.mode)
        EncoderScale(self.metres_per_count)
        ch = self.demand_current_channel
        if ch is not None and not 1 <= ch <= MONITORING_CHANNELS:
            raise ValueError(f"demand_current_channel must be 1..{MONITORING_CHANNELS}, got {ch}")


class LinUdpEndpoint:
    """:class:`DriveEndpoint` over LinUDP V2: control word + one motion command per cycle.

    A new demand (``DriveDemand.new``) advances the 4-bit command count; a repeat re-sends the same
    count, which the drive ignores [MC 4.1.1.3], so it holds its last set-point (zero-order hold).
    Motion commands are sent only while the drive reports operation enabled (a LinMot drive faults on a
    motion command in another state). Extra counters: ``unconfirmed`` (the state var did not echo the
    count of the last motion command), ``unmapped`` (control-word bits or a reply with no counterpart),
    ``saturated`` (a demand beyond the LinUDP field range, clamped: i16 mA, i32 0.1 um).
    """

    def __init__(self, config: LinUdpEndpointConfig) -> None:
        self.config = config
        self.link = LinUdpLink(config.link)
        self.scale = PositionScale(EncoderScale(config.metres_per_count))
        self._count = 0
        self._last_motion: MotionCommand | None = None
        self._enabled = False
        self._commanded_current_ma = 0
        self._extra = {"unconfirmed": 0, "unmapped": 0, "saturated": 0}

    def open(self) -> None:
        """Open the UDP link."""
        self.link.open()

    def close(self) -> None:
        """Close the UDP link; idempotent."""
        self.link.close()

    def counters(self) -> dict[str, int]:
        """Link counters plus ``unconfirmed`` and ``unmapped``."""
        return {**self.link.counters(), **self._extra}

    def figures(self) -> dict[str, float]:
        """Round-trip and achieved-period figures of the link."""
        return self.link.timer.figures()

    def _motion(self, demand: DriveDemand) -> MotionCommand | None:
        if not self._enabled:
            return None
        if self.config.mode is DriveControl.CURRENT:
            if demand.new or self._last_motion is None:
                self._count = next_count(self._count)
                current_ma = min(max(demand.demand_current_ma, _I16_MIN), _I16_MAX)
                if current_ma != demand.demand_current_ma:
                    self._extra["saturated"] += 1  # LinUDP carries i16 mA; the drive saturates far below
                self._commanded_current_ma = current_ma
                self._last_motion = current_command(self._count, current_ma, self.config.current_command_id)
            return self._last_motion
        if demand.demand_position_counts is None:
            return self._last_motion
        if demand.new or self._last_motion is None:
            self._count = next_count(self._count)
            try:
                units = self.scale.counts_to_linudp(demand.demand_position_counts)
            except LinUdpError:
                self._extra["saturated"] += 1
                units = _I32_MAX if demand.demand_position_counts > 0 else _I32_MIN
            self._last_motion = position_stream(self._count, units)
        return self._last_motion

    def exchange(self, demand: DriveDemand) -> DriveReading | None:
        """One LinUDP cycle: send the demand, return the mapped reply or ``None`` on timeout."""
        motion = self._motion(demand)
        control_word = demand.control_word & CONTROL_WORD_MASK
        if control_word != demand.control_word:
            self._extra["unmapped"] += 1  # bits with no LinMot meaning are dropped, never sent
        request = Request(
            response_mask=FEEDBACK_RESPONSE,
            control_word=control_word,
            motion_command=motion,
        )
        response = self.link.exchange(request)
        if response is None:
            return None
        try:
            reading = self._reading(response)
        except LinUdpError as exc:
            self._extra["unmapped"] += 1
            self.link.last_error = str(exc)
            return None
        self._enabled = bool(reading.status_word & StatusWord.OPERATION_ENABLED)
        if motion is not None and response.echoed_count not in (None, motion.header.count):
            self._extra["unconfirmed"] += 1
        if not self._enabled:
            self._last_motion = None  # re-enabling starts from a fresh command
        return reading

    def _reading(self, r: Response) -> DriveReading:
        assert r.status_word is not None and r.state_var is not None and r.monitoring is not None
        assert r.actual_position_0p1um is not None and r.current_ma is not None
        if self.config.demand_current_channel is not None:
            demand_ma = r.monitoring[self.config.demand_current_channel - 1]
        elif self.config.mode is DriveControl.CURRENT:
            demand_ma = self._commanded_current_ma if self._enabled else 0
        else:
            demand_ma = r.current_ma
        return DriveReading(
            status_word=r.status_word,
            state=int(state_from_linudp(r.state_var)),
            warn_word=int(r.warn_word or 0),
            error_code=int(r.error_code or 0),
            position_counts=self.scale.counts_from_linudp(r.actual_position_0p1um),
            current_ma=r.current_ma,
            demand_current_ma=demand_ma,
        )

    def too_slow_for(self, period_s: float) -> bool:
        """Whether the drive's median round trip is longer than ``period_s``."""
        return self.link.too_slow_for(period_s)
