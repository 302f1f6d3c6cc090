"""Fault-injection harness: a whole rc-hil run as real OS processes over a real Zenoh router on loopback.

:class:`RunHarness` starts the router and the services with the launcher's own pieces
(:class:`~services.launcher.processes.ProcessGroup`, :func:`~services.launcher.up.service_arguments`,
:class:`~services.launcher.run_config.RunConfig`) on a random free port, so a test runs exactly what
``rc-hil up`` runs, and then kills, restarts or starves single processes. :class:`Observer` is one client
session on the router that decodes what the test needs (feedback, commands, knot frames, health frames) on
a background thread and lets the test wait on events (``wait_for``) with a bounded timeout, never a sleep.

Used by ``tests/test_faults_*.py``, ``tests/test_fuzz*.py``, ``tests/test_soak*.py`` and the
``benchmarks/fuzz_load.py`` / ``benchmarks/soak.py`` scripts.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from protocols.frames import (
    DriveCommand,
    DriveFeedback,
    HealthFrame,
    KnotFrame,
    ProtocolError,
    Setpoint,
    decode_frames,
)
from protocols.keys import Axis, KeyKind, parse_key
from protocols.realtime import RtPriority
from protocols.session import resolve_settings
from protocols.zenoh_bus import ZenohBus
from services.launcher.processes import ProcessGroup, ServiceProcess
from services.launcher.run_config import RunConfig, TimingMode
from services.launcher.up import service_arguments, wait_for_port, write_run_config
from services.rc_trajectory.streamer import default_via_points
from tests.helpers import free_port

T = TypeVar("T")

LOOP_SERVICES = ("disturbance", "controller", "trajectory")
"""The peers the emulator needs to run the loop (the monitor is optional for most fault tests)."""

# A bench file for fault runs: lockstep waits at most 50 ms for a missing command (default 1 s), so the
# 20-sample watchdog of a dead controller trips within ~1 s of wall time instead of 20 s.
FAULT_BENCH_TOML = """\
[timing]
lockstep_timeout_s = {lockstep_timeout_s}
"""


STROKE_M = (0.0, 0.04)
"""Stroke of the built-in via-points of fault runs: with 50 ms knots over the default 0.1 m, the cascade
saturates the current and the drive's I²t protection trips after ~3 s; 0.04 m (near the spring's rest
position) keeps the drive well inside its ratings for minutes."""

VIA_POINTS_M = default_via_points(20, STROKE_M)
"""The via-points the trajectory service of a fault run follows (n = 20)."""


class HarnessTimeoutError(AssertionError):
    """A waited-for event did not happen in time (an assertion failure, with what was seen)."""


@dataclass(frozen=True, slots=True)
class FeedbackRow:
    """One feedback frame as the observer saw it (monotonic arrival time in ns)."""

    seq: int
    state: int
    warn_word: int
    error_code: int
    position_counts: int
    current_ma: int
    demand_current_ma: int
    arrival_ns: int


@dataclass
class Observer:
    """Client session on the router that keeps what crossed the bus, for waits and assertions.

    Parameters
    ----------
    endpoint
        The router's endpoint.
    kinds
        Which kinds of key to subscribe to (feedback and command are the expensive ones: 2 kHz each).
    rig
        Rig name.
    zenoh_mode
        ``client`` (everything through the router) or ``peer`` (direct links to the services too, so it
        keeps observing while the router is down).
    history
        Feedback / command rows kept per axis (oldest dropped).
    """

    endpoint: str
    kinds: tuple[KeyKind, ...] = (KeyKind.FEEDBACK, KeyKind.COMMAND, KeyKind.KNOT, KeyKind.HEALTH)
    rig: str = "bench"
    history: int = 200_000
    zenoh_mode: str = "client"
    feedback: dict[Axis, deque[FeedbackRow]] = field(init=False)
    commands: dict[Axis, deque[tuple[int, int, int, int]]] = field(init=False)
    knots: list[KnotFrame] = field(init=False, default_factory=list)
    setpoints: deque[Setpoint] = field(init=False)
    health: dict[str, HealthFrame] = field(init=False, default_factory=dict)
    health_history: dict[str, list[HealthFrame]] = field(init=False, default_factory=dict)
    undecodable: Counter[str] = field(init=False, default_factory=Counter)

    def __post_init__(self) -> None:
        self.feedback = {axis: deque(maxlen=self.history) for axis in Axis}
        self.commands = {axis: deque(maxlen=self.history) for axis in Axis}
        self.setpoints = deque(maxlen=self.history)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        listen = ["tcp/127.0.0.1:0"] if self.zenoh_mode == "peer" else None
        settings = resolve_settings([self.endpoint], listen, self.zenoh_mode)
        self.bus = ZenohBus.open(settings, self.rig)
        keys = self.bus.keys
        exprs: list[str] = []
        for kind in self.kinds:
            if kind is KeyKind.FEEDBACK:
                exprs += [keys.feedback(axis) for axis in Axis]
            elif kind is KeyKind.COMMAND:
                exprs += [keys.command(axis) for axis in Axis]
            elif kind is KeyKind.KNOT:
                exprs.append(keys.knot(Axis.A))
            elif kind is KeyKind.SETPOINT:
                exprs.append(keys.setpoint(Axis.A))
            elif kind is KeyKind.HEALTH:
                exprs.append(keys.all_health())
        self._inbox = self.bus.inbox(exprs)
        self._thread = threading.Thread(target=self._run, name="observer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            message = self._inbox.recv(0.1)
            if message is None:
                continue
            try:
                self._take(message.key, message.payload)
            except (ProtocolError, ValueError):
                self.undecodable[message.key] += 1  # fuzz tests publish garbage on these keys too
            with self._cond:
                self._cond.notify_all()

    def _take(self, key: str, payload: bytes) -> None:
        parsed = parse_key(key)
        now_ns = time.monotonic_ns()
        if parsed.kind is KeyKind.FEEDBACK:
            fb = DriveFeedback.decode(payload)
            row = FeedbackRow(
                fb.seq,
                fb.state,
                fb.warn_word,
                fb.error_code,
                fb.position_counts,
                fb.current_ma,
                fb.demand_current_ma,
                now_ns,
            )
            with self._cond:
                self.feedback[Axis(parsed.axis)].append(row)
        elif parsed.kind is KeyKind.COMMAND:
            cmd = DriveCommand.decode(payload)
            with self._cond:
                self.commands[Axis(parsed.axis)].append(
                    (cmd.seq, cmd.control_word, cmd.demand_current_ma, now_ns)
                )
        elif parsed.kind is KeyKind.KNOT:
            knot = KnotFrame.decode(payload)
            with self._cond:
                self.knots.append(knot)
        elif parsed.kind is KeyKind.SETPOINT:
            setpoints = decode_frames(Setpoint, payload)  # the trajectory sends batches ahead
            with self._cond:
                self.setpoints.extend(setpoints)
        elif parsed.kind is KeyKind.HEALTH:
            frame = HealthFrame.decode(payload)
            with self._cond:
                self.health[frame.service] = frame
                self.health_history.setdefault(frame.service, []).append(frame)

    def wait_for(self, predicate: Callable[[], T | None], timeout_s: float, what: str) -> T:
        """Wait until ``predicate()`` (called under the observer's lock) returns a truthy value; return it."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                value = predicate()
                if value:
                    return value
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise HarnessTimeoutError(f"timed out after {timeout_s} s waiting for {what}")
                self._cond.wait(min(remaining, 0.2))

    def snapshot(self, getter: Callable[[Observer], T]) -> T:
        """``getter(self)`` under the observer's lock (copy what you need inside)."""
        with self._cond:
            return getter(self)

    def counter(self, service: str, name: str) -> int | None:
        """Latest value of health counter ``name`` of ``service`` (``None`` if not seen)."""
        with self._cond:
            frame = self.health.get(service)
            return None if frame is None else frame.counters.get(name)

    def wait_health(
        self, service: str, predicate: Callable[[HealthFrame], bool], timeout_s: float, what: str
    ) -> HealthFrame:
        """Wait for a health frame of ``service`` newer than now that satisfies ``predicate``."""
        with self._cond:
            seen = len(self.health_history.get(service, []))

        def check() -> HealthFrame | None:
            frames = self.health_history.get(service, [])
            for frame in frames[seen:]:
                if predicate(frame):
                    return frame
            return None

        return self.wait_for(check, timeout_s, f"{service} health: {what}")

    def latest_feedback(self, axis: Axis = Axis.A) -> FeedbackRow | None:
        with self._cond:
            rows = self.feedback[axis]
            return rows[-1] if rows else None

    def wait_feedback(
        self, predicate: Callable[[FeedbackRow], bool], timeout_s: float, what: str, axis: Axis = Axis.A
    ) -> FeedbackRow:
        """Wait for a feedback row of ``axis`` arriving after now that satisfies ``predicate``."""
        with self._cond:
            cursor = [self.feedback[axis][-1].seq if self.feedback[axis] else -1]

        def check() -> FeedbackRow | None:
            fresh: list[FeedbackRow] = []
            for row in reversed(self.feedback[axis]):  # rows only grow at the end
                if row.seq <= cursor[0]:
                    break
                fresh.append(row)
            if fresh:
                cursor[0] = fresh[0].seq
            for row in reversed(fresh):
                if predicate(row):
                    return row
            return None

        return self.wait_for(check, timeout_s, f"feedback {axis.value}: {what}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.close()


@dataclass
class RunHarness:
    """Router + services of one run as real processes; the test kills and restarts them.

    Parameters
    ----------
    out_dir
        Run directory (logs in ``out_dir/logs``).
    mode
        Timing mode of emulator and controller.
    duration_s
        Emulator run length in sample time (``None``: effectively unbounded, stopped by the test).
    knot_span_s, rc_start_cycle, ts_s
        Trajectory parameters (short spans keep cycles short).
    lockstep_timeout_s
        The emulator's bounded wait for a missing command in lockstep (bench ``[timing]``).
    bench_overrides
        Extra TOML text appended to the run's bench file (e.g. ``[drive_a]`` settings).
    rt_priority
        ``--rt-priority`` of every service (``auto`` as ``rc-hil up`` deploys a real-time loop).
    """

    out_dir: Path
    mode: TimingMode = TimingMode.LOCKSTEP
    duration_s: float | None = None
    knot_span_s: float = 0.05
    rc_start_cycle: int = 0
    ts_s: float = 0.0005
    lockstep_timeout_s: float = 0.05
    bench_overrides: str = ""
    rt_priority: str = "off"
    port: int = field(default_factory=free_port)
    group: ProcessGroup = field(init=False)
    config: RunConfig = field(init=False)
    arguments: dict[str, list[str]] = field(init=False)
    _observers: list[Observer] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        bench = self.out_dir / "bench.toml"
        bench.write_text(
            FAULT_BENCH_TOML.format(lockstep_timeout_s=self.lockstep_timeout_s) + self.bench_overrides
        )
        self.config = RunConfig(
            out_dir=self.out_dir,
            mode=self.mode,
            cycles=None,
            duration_s=self.duration_s if self.duration_s is not None else 3600.0,
            knot_span_s=self.knot_span_s,
            ts_s=self.ts_s,
            rc_start_cycle=self.rc_start_cycle,
            router_listen=self.endpoint,
            grpc_port=free_port(),
            config_file=bench,
            rt_priority=RtPriority.parse(self.rt_priority),
        )
        write_run_config(self.config)
        self.arguments = service_arguments(self.config)
        self.arguments["monitor"] = _with_option(self.arguments["monitor"], "--grpc-port", "0")
        low, high = STROKE_M
        self.arguments["trajectory"] += ["--stroke-min", repr(low), "--stroke-max", repr(high)]
        self.group = ProcessGroup(self.out_dir / "logs")

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def samples_per_cycle(self) -> int:
        return self.config.samples_per_cycle

    # -- processes ------------------------------------------------------------------------------------
    def start_router(self, timeout_s: float = 30.0) -> ServiceProcess:
        """Start ``rc-hil router`` on the run's port and wait until it accepts connections."""
        router = self.group.start("router", ["router", "--listen", self.endpoint])
        wait_for_port(self.endpoint, timeout_s, lambda: router.returncode() is None)
        return router

    def start(self, name: str, extra: Sequence[str] = (), *, as_name: str | None = None) -> ServiceProcess:
        """Start service ``name`` with the launcher's arguments plus ``extra`` (child name ``as_name``)."""
        return self.group.start(as_name or name, [*self.arguments[name], *extra])

    def kill(self, name: str) -> None:
        """SIGKILL one child (fault injection)."""
        self.group.kill(name)

    def observer(
        self,
        kinds: Iterable[KeyKind] = (KeyKind.FEEDBACK, KeyKind.COMMAND, KeyKind.KNOT, KeyKind.HEALTH),
        zenoh_mode: str = "client",
    ) -> Observer:
        """A new observer session on the router (closed with the harness)."""
        observer = Observer(self.endpoint, tuple(kinds), self.config.rig, zenoh_mode=zenoh_mode)
        self._observers.append(observer)
        return observer

    def wait_alive(self, observer: Observer, names: Iterable[str], timeout_s: float = 90.0) -> None:
        """Wait until every named service holds its liveliness token; fail fast if a child exits."""
        wanted = set(names)
        deadline = time.monotonic() + timeout_s
        while True:
            dead = {n: c for n, c in self.group.dead().items() if n in wanted}
            if dead:
                name, code = next(iter(dead.items()))
                raise AssertionError(f"{name} exited with {code}:\n{self.group.processes[name].tail(40)}")
            missing = wanted - observer.bus.alive_services()
            if not missing:
                return
            if time.monotonic() > deadline:
                raise HarnessTimeoutError(f"services not alive after {timeout_s} s: {sorted(missing)}")
            time.sleep(0.05)  # poll interval of the liveliness query, not a wait for discovery

    def start_loop(
        self,
        observer: Observer,
        services: Sequence[str] = LOOP_SERVICES,
        extra: dict[str, Sequence[str]] | None = None,
        timeout_s: float = 90.0,
    ) -> None:
        """Start ``services`` (launcher arguments + ``extra[name]``), wait until alive, then the emulator."""
        extra = extra or {}
        for name in services:
            self.start(name, extra.get(name, ()))
        self.wait_alive(observer, services, timeout_s)
        self.start("emulator", extra.get("emulator", ()))

    def alive(self, name: str) -> bool:
        proc = self.group.processes.get(name)
        return proc is not None and proc.returncode() is None

    def assert_running(self, names: Iterable[str]) -> None:
        """Every named child still runs (nothing crashed)."""
        for name in names:
            proc = self.group.processes[name]
            code = proc.returncode()
            assert code is None, f"{name} exited with {code}:\n{proc.tail(40)}"

    def stop(self, names: Sequence[str] | None = None, timeout_s: float = 10.0) -> dict[str, int]:
        return self.group.stop(names, timeout_s=timeout_s)

    def close(self) -> None:
        for observer in self._observers:
            with contextlib.suppress(Exception):
                observer.close()
        self._observers.clear()
        # Producers first, the monitor after them (it drains and writes summary.json), the router last.
        order = ["emulator", "trajectory", "controller", "disturbance", "monitor"]
        self.group.stop([n for n in order if n in self.group.processes], timeout_s=10.0)
        self.group.stop(timeout_s=5.0)

    def __enter__(self) -> RunHarness:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def log(self, name: str, lines: int = 40) -> str:
        proc = self.group.processes.get(name)
        return "" if proc is None else proc.tail(lines)


def _with_option(argv: list[str], option: str, value: str) -> list[str]:
    out = list(argv)
    index = out.index(option)
    out[index + 1] = value
    return out


def rss_kib(pid: int) -> int | None:
    """Resident set size of ``pid`` in KiB from ``/proc/<pid>/status`` (``None`` if it is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return None


def replace(row: Any, **changes: Any) -> Any:
    """``row`` with ``changes``: a frame (msgspec struct) or one of the harness's dataclass rows."""
    if isinstance(row, msgspec.Struct):
        return msgspec.structs.replace(row, **changes)
    return dataclasses.replace(row, **changes)
