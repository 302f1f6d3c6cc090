"""The emulator's LinUDP V2 face: a UDP server on loopback in front of the emulated drives.

A real LinMot drive with LinUDP answers every request at once with its current process data and takes
the request's control word and motion command; it has no clock of its own towards the master. This
face does the same for the axes it serves, so the drive bridge (``rc-hil bridge linudp``) can be tested
end to end here: emulator (LinUDP) <- bridge -> Zenoh keys <- controller.

* :class:`AxisFace` (pure) turns one request into the ``DriveCommand`` the emulator step consumes and
  builds the reply from the latest ``DriveFeedback``. A motion command is taken only when its 4-bit
  count differs from the previous one; a repeat is ignored (counted in ``repeats``) and the held
  set-point stays [MC 4.1.1.3]. The ``DriveCommand.seq`` is the seq of the feedback last sent to the
  master (the sample the master's command answers). Monitoring channel 1 reports the demand current
  (mA), as a real drive would once configured to; channels 2-4 are 0. The parameter channel is not
  emulated: its reply echoes the count with status 0 and zero arguments.
* :class:`LinUdpFace` owns one UDP socket per served axis and a thread that answers requests. One
  master per drive: the first master address heard is latched (or ``master_port`` is required) and
  datagrams from elsewhere are dropped (``foreign``). Undecodable datagrams get no reply (``malformed``).
* :class:`PositionStreamDemand` is the emulated drive's internal position controller for
  position-stream mode (a :class:`~plant_emulator.drive.DemandLaw`). ASSUMPTION: a PD law on the
  streamed position; a real LinMot drive runs a PID cascade with feed-forward.
* :func:`run_realtime` steps a :class:`~plant_emulator.emulator.PlantEmulator` on an absolute schedule
  with this face serving some axes (other axes' commands come from ``native_commands``).

Byte layouts and their sources: :mod:`protocols.linudp`.
"""

from __future__ import annotations

import argparse
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from protocols import Axis, DriveCommand, DriveFeedback, DriveState, EncoderScale, StatusWord
from protocols.linudp import (
    CURRENT_COMMAND_ID,
    DRIVE_PORT,
    NO_OPERATION_ID,
    POSITION_STREAM_ID,
    LinUdpError,
    MotionCommand,
    ParameterChannel,
    PositionScale,
    Request,
    Response,
    ResponseBlock,
    control_word_from_linudp,
    state_var_to_linudp,
)

from .config import EmulatorConfig
from .emulator import PlantEmulator

__all__ = [
    "AxisFace",
    "LinUdpFace",
    "LinUdpFaceConfig",
    "PositionStreamDemand",
    "main",
    "run_realtime",
]

_I16_MIN, _I16_MAX = -(2**15), 2**15 - 1


class _StopFlag(Protocol):
    """A ``threading.Event`` or a :class:`protocols.node.StopFlag`."""

    def is_set(self) -> bool: ...

    def wait(self, timeout: float | None = None, /) -> bool: ...


class PositionStreamDemand:
    """Position-stream mode: a PD position controller inside the emulated drive.

    .. math:: i_d = \\frac{k_p (x_d - x) - k_d \\dot x}{K_f}

    with the velocity :math:`\\dot x` from the encoder difference over one sample.

    Parameters
    ----------
    stiffness_n_per_m, damping_n_s_per_m : float
        PD gains (defaults give ~20 Hz, critically damped, on the 1 kg bench axis).
    force_constant_n_per_a : float
        Motor force constant K_f.
    metres_per_count : float
        Encoder count size.
    period_s : float
        Sample period Ts.
    """

    def __init__(
        self,
        stiffness_n_per_m: float = 15_000.0,
        damping_n_s_per_m: float = 250.0,
        force_constant_n_per_a: float = 17.0,
        metres_per_count: float = 1e-6,
        period_s: float = 0.0005,
    ) -> None:
        for name, value in (
            ("stiffness_n_per_m", stiffness_n_per_m),
            ("damping_n_s_per_m", damping_n_s_per_m),
            ("force_constant_n_per_a", force_constant_n_per_a),
            ("metres_per_count", metres_per_count),
            ("period_s", period_s),
        ):
            if not value >= 0 or (
                value == 0 and name in ("force_constant_n_per_a", "metres_per_count", "period_s")
            ):
                raise ValueError(f"{name} must be > 0 (gains >= 0), got {value!r}")
        self._kp_ma_per_count = stiffness_n_per_m * metres_per_count / force_constant_n_per_a * 1e3
        self._kd_ma_per_count_step = (
            damping_n_s_per_m * metres_per_count / period_s / force_constant_n_per_a * 1e3
        )
        self._previous_counts: int | None = None
        self._hold_counts: int | None = None

    @classmethod
    def for_bench(cls, config: EmulatorConfig, axis: Axis = Axis.A) -> PositionStreamDemand:
        """The default PD law for ``axis`` of the bench ``config`` (its force constant, encoder and Ts)."""
        motor = config.motor_a if Axis(axis) is Axis.A else config.motor_b
        return cls(
            force_constant_n_per_a=motor.force_constant_n_per_a,
            metres_per_count=config.encoder.metres_per_count,
            period_s=config.period_s,
        )

    def accepts(self, command: DriveCommand) -> bool:
        """Every command is well-formed: the control word must reach the state machine before streaming."""
        return True

    def demand_current_ma(self, command: DriveCommand, position_counts: int) -> int:
        """PD current demand towards ``command.demand_position_counts``.

        Without a streamed set-point yet (``None``), the drive holds the position at which it first
        computed a demand, as a LinMot drive holds its demand position once enabled.
        """
        previous = position_counts if self._previous_counts is None else self._previous_counts
        self._previous_counts = position_counts
        if command.demand_position_counts is not None:
            self._hold_counts = command.demand_position_counts
        elif self._hold_counts is None:
            self._hold_counts = position_counts
        error = self._hold_counts - position_counts
        return round(
            self._kp_ma_per_count * error - self._kd_ma_per_count_step * (position_counts - previous)
        )


@dataclass
class AxisFace:
    """LinUDP request -> ``DriveCommand``, ``DriveFeedback`` -> LinUDP reply, for one drive (pure).

    Parameters
    ----------
    scale : PositionScale
        Encoder counts <-> 0.1 um.
    current_command_id : tuple of int
        ``(master_id, sub_id)`` taken as the current command.
    """

    scale: PositionScale
    current_command_id: tuple[int, int] = CURRENT_COMMAND_ID
    counters: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(
            ("requests", "malformed", "repeats", "new_commands", "unknown_commands", "not_ready"), 0
        )
    )

    def __post_init__(self) -> None:
        self._count: int | None = None
        self._current_ma = 0
        self._position_counts: int | None = None

    def handle(
        self, datagram: bytes, feedback: DriveFeedback | None
    ) -> tuple[bytes | None, DriveCommand | None]:
        """Answer one request datagram with the latest ``feedback``.

        Returns
        -------
        reply, command
            The response datagram (``None``: no answer, the request was malformed or no feedback exists
            yet) and the command for the emulator (``None`` when there is nothing to apply).
        """
        try:
            request = Request.decode(datagram)
            control_word = (
                control_word_from_linudp(request.control_word) if request.control_word is not None else None
            )
        except LinUdpError:
            self.counters["malformed"] += 1
            return None, None
        self.counters["requests"] += 1
        if feedback is None:
            self.counters["not_ready"] += 1
            return None, None
        motion = request.motion_command
        if motion is not None:
            if motion.header.count == self._count:
                self.counters["repeats"] += 1  # unchanged count: the drive ignores the command
            else:
                self._count = motion.header.count
                self._take(motion.header.command_id, motion)
        command = None
        if control_word is not None:
            command = DriveCommand(
                seq=feedback.seq,
                control_word=control_word,
                demand_current_ma=self._current_ma,
                demand_position_counts=self._position_counts,
            )
        return self._reply(request, feedback), command

    def _take(self, command_id: tuple[int, int], motion: MotionCommand) -> None:
        if command_id == self.current_command_id:
            self._current_ma = motion.int16_parameter(0)
            self._position_counts = None
        elif command_id == POSITION_STREAM_ID:
            self._position_counts = self.scale.counts_from_linudp(motion.int32_parameter(0))
        elif command_id != NO_OPERATION_ID:
            self.counters["unknown_commands"] += 1
            return
        self.counters["new_commands"] += 1

    def _reply(self, request: Request, fb: DriveFeedback) -> bytes:
        mask = request.response_mask
        enabled = fb.state == DriveState.OPERATION_ENABLED
        if enabled:
            sub_state = (self._count or 0) | (0x20 if fb.status_word & StatusWord.MOTION_ACTIVE else 0)
        elif fb.state == DriveState.ERROR:
            sub_state = fb.error_code & 0xFF
        else:
            sub_state = 0
        actual = self.scale.counts_to_linudp(fb.position_counts)
        demand = (
            self.scale.counts_to_linudp(self._position_counts)
            if self._position_counts is not None and enabled
            else actual
        )
        values = {
            "status_word": fb.status_word,
            "state_var": state_var_to_linudp(fb.state, sub_state),
            "actual_position_0p1um": actual,
            "demand_position_0p1um": demand,
            "current_ma": min(max(fb.current_ma, _I16_MIN), _I16_MAX),
            "warn_word": fb.warn_word,
            "error_code": fb.error_code,
            "monitoring": (fb.demand_current_ma, 0, 0, 0),
            "parameter": (
                ParameterChannel(code=0, count=request.parameter.count)
                if request.parameter is not None
                else None
            ),
        }
        names = list(values)
        kwargs = {name: values[name] for i, name in enumerate(names) if mask & ResponseBlock(1 << i)}
        return Response(request.request_mask, mask, **kwargs).encode()


@dataclass(frozen=True)
class LinUdpFaceConfig:
    """Where the face listens.

    Parameters
    ----------
    ports : Mapping[Axis, int]
        Drive port per served axis (0: a free port, see :meth:`LinUdpFace.address`).
    host : str
        Address to bind (loopback by default).
    master_port : int, optional
        Only requests from this source port are answered; ``None`` latches the first master heard.
    metres_per_count : float
        Encoder count size of the emulated axis.
    current_command_id : tuple of int
        ``(master_id, sub_id)`` the face takes as the current command.
    """

    ports: Mapping[Axis, int]
    host: str = "127.0.0.1"
    master_port: int | None = None
    metres_per_count: float = 1e-6
    current_command_id: tuple[int, int] = CURRENT_COMMAND_ID

    def __post_init__(self) -> None:
        if not self.ports:
            raise ValueError("ports must name at least one axis")
        for axis, port in self.ports.items():
            Axis(axis)
            if not 0 <= port <= 65535:
                raise ValueError(f"ports[{axis}]={port} is not a UDP port")
        if self.master_port is not None and not 0 < self.master_port <= 65535:
            raise ValueError(f"master_port={self.master_port} is not a UDP port")


class LinUdpFace:
    """UDP sockets and an answering thread for the served axes (see the module docstring)."""

    def __init__(self, config: LinUdpFaceConfig) -> None:
        self.config = config
        scale = PositionScale(EncoderScale(config.metres_per_count))
        self.faces = {Axis(a): AxisFace(scale, config.current_command_id) for a in config.ports}
        self._socks: dict[Axis, socket.socket] = {}
        self._masters: dict[Axis, tuple[str, int]] = {}
        self._feedback: dict[Axis, DriveFeedback] = {}
        self._commands: dict[Axis, list[DriveCommand]] = {a: [] for a in self.faces}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.foreign = 0

    def open(self) -> None:
        """Bind the sockets and start answering."""
        if self._thread is not None:
            return
        try:
            for axis, port in self.config.ports.items():
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._socks[Axis(axis)] = sock
                sock.bind((self.config.host, port))
        except OSError:
            self.close()
            raise
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="linudp-face", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread and close the sockets; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for sock in self._socks.values():
            sock.close()
        self._socks.clear()

    def __enter__(self) -> LinUdpFace:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def address(self, axis: Axis) -> tuple[str, int]:
        """The bound (host, port) of ``axis``'s drive."""
        return self._socks[Axis(axis)].getsockname()[:2]

    def update(self, feedback: Mapping[Axis, DriveFeedback]) -> None:
        """The emulator's newest feedback; replies from now on carry it."""
        with self._lock:
            for axis in self.faces:
                if axis in feedback:
                    self._feedback[axis] = feedback[axis]

    def take_commands(self, axis: Axis) -> list[DriveCommand]:
        """Commands received for ``axis`` since the previous call, the newest one per ``seq``.

        Several requests within one sample carry the same ``seq``; the emulator keeps the first command
        of a ``seq``, the drive would act on the newest, so only the newest is handed on.
        """
        with self._lock:
            commands, self._commands[axis] = self._commands[axis], []
        return list({command.seq: command for command in commands}.values())

    def counters(self) -> dict[str, int]:
        """Per-axis face counters (``requests_a``, ``repeats_a``, ...) and ``foreign``."""
        out = {"foreign": self.foreign}
        for axis, face in self.faces.items():
            for name, value in face.counters.items():
                out[f"{name}_{axis.value.lower()}"] = value
        return out

    def _accept(self, axis: Axis, addr: tuple[str, int]) -> bool:
        if self.config.master_port is not None:
            return addr[1] == self.config.master_port
        master = self._masters.setdefault(axis, addr)
        return master == addr

    def _serve(self) -> None:
        with selectors.DefaultSelector() as selector:
            for axis, sock in self._socks.items():
                selector.register(sock, selectors.EVENT_READ, axis)
            while not self._stop.is_set():
                for key, _events in selector.select(timeout=0.05):
                    axis: Axis = key.data
                    sock: socket.socket = key.fileobj  # type: ignore[assignment]
                    try:
                        data, addr = sock.recvfrom(2048)
                    except OSError:
                        continue
                    if not self._accept(axis, addr[:2]):
                        self.foreign += 1
                        continue
                    with self._lock:
                        reply, command = self.faces[axis].handle(data, self._feedback.get(axis))
                        if command is not None:
                            self._commands[axis].append(command)
                    if reply is not None:
                        try:
                            sock.sendto(reply, addr)
                        except OSError:
                            continue


def run_realtime(
    emulator: PlantEmulator,
    face: LinUdpFace,
    stop: _StopFlag,
    *,
    native_commands: Callable[[], Mapping[Axis, Sequence[DriveCommand]]] | None = None,
    on_feedback: Callable[[Mapping[Axis, DriveFeedback]], None] | None = None,
    samples: int | None = None,
) -> int:
    """Step ``emulator`` at its Ts on an absolute schedule until ``stop``; returns samples produced.

    The face's axes take their commands from LinUDP; ``native_commands`` (if given) supplies the others
    and ``on_feedback`` receives every sample's feedback (e.g. to publish the native axes on Zenoh).
    ``samples`` (if given) ends the run after that many samples.
    """
    if samples is not None and (isinstance(samples, bool) or samples < 1):
        raise ValueError(f"samples must be >= 1 or None, got {samples!r}")
    period_ns = emulator.config.period_ns
    t0 = time.monotonic_ns()
    k = 0
    while not stop.is_set() and (samples is None or k < samples):
        commands: dict[Axis, Sequence[DriveCommand]] = dict(native_commands() if native_commands else {})
        for axis in face.faces:
            commands[axis] = face.take_commands(axis)
        feedback = emulator.step(commands, t_ns=k * period_ns)
        face.update(feedback)
        if on_feedback is not None:
            on_feedback(feedback)
        k += 1
        delay_ns = t0 + k * period_ns - time.monotonic_ns()
        if delay_ns > 0:
            stop.wait(delay_ns / 1e9)
    return k


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m plant_emulator.linudp_face``: the emulator behind a LinUDP face, no Zenoh.

    For trying ``rc-hil bridge linudp`` against the emulator by hand; axis B gets no commands.
    """
    parser = argparse.ArgumentParser(prog="python -m plant_emulator.linudp_face", description=main.__doc__)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=DRIVE_PORT, help="LinUDP port of drive A")
    parser.add_argument("--period-us", type=float, default=500.0)
    parser.add_argument("--position-stream", action="store_true", help="emulate the drive's position loop")
    args = parser.parse_args(argv)
    period_s = args.period_us * 1e-6
    config = EmulatorConfig(period_ns=round(period_s * 1e9))
    laws = {Axis.A: PositionStreamDemand.for_bench(config)} if args.position_stream else None
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with LinUdpFace(LinUdpFaceConfig(ports={Axis.A: args.port}, host=args.host)) as face:
            print(f"linudp face ready: {face.address(Axis.A)}", flush=True)
            samples = run_realtime(PlantEmulator(config, laws), face, stop)
            print(f"samples={samples} {face.counters()}", flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
