"""Thin-shell helpers every rc-hil node uses: node options, signals, bus lifetime, health.

The command-line side of the node options is :mod:`protocols.cli_options` (this runtime imports no typer).

A node's main looks like::

    def main(config: ControllerConfig) -> int:
        with run_node("controller", config.node) as node:
            inbox = node.bus.inbox([node.keys.feedback(Axis.A), node.keys.setpoint(Axis.A)])
            command = node.control_publisher(node.keys.command(Axis.A))
            while not node.stop:
                message = inbox.recv(0.1)
                if message is None:
                    continue
                node.counters.add("frames_in")
                ...
        return 0

:func:`run_node` installs SIGINT/SIGTERM handlers that set ``node.stop`` (a second signal raises
``KeyboardInterrupt``), opens the bus (a :class:`~protocols.zenoh_bus.ZenohBus` unless one is passed in),
declares the service's liveliness token, publishes a :class:`~protocols.frames.HealthFrame` every
``health_period_s`` from a background thread, and on every exit path (normal end, signal, exception)
publishes a last ``stopping`` frame, stops the thread, restores the signal handlers and closes the bus.

On a bus that can count its router links (``router_count()``, the Zenoh bus) every health frame carries
the figure ``router_links`` and the counter ``router_losses`` (links went from some to none; logged as a
warning, the return as info): a service notices a dead router even while peer links keep the loop going,
and reports it once the router is back. Zenoh itself reconnects to the ``--connect`` endpoints. With
``peer_count()`` the figure ``peer_links`` says how many peers it reaches directly (without the router).
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from types import FrameType as PyFrame
from typing import Any

import zenoh

from protocols.bus import Bus, BusClosedError, RecordingPublisher, StreamClass, publisher_for
from protocols.control import ControlDesk
from protocols.frames import HealthFrame, HealthStatus, ProtocolError
from protocols.keys import DEFAULT_RIG, RigKeys, validate_name
from protocols.lifetime import ServiceRunningError, bound_parent
from protocols.realtime import (
    CAPABILITY_HINT,
    RealtimeRefusedError,
    RtPriority,
    make_realtime,
)
from protocols.session import (
    ENV_LISTEN,
    SessionSettings,
    limit_malloc_arenas,
    resolve_settings,
    zenoh_config,
)
from protocols.zenoh_bus import DEFAULT_RUNTIME, RUNTIME_ENV, ZenohBus

__all__ = [
    "ROUTER_LOSSES",
    "STANDARD_COUNTERS",
    "Counters",
    "Figures",
    "NodeContext",
    "NodeOptions",
    "RealtimeRefusedError",
    "ServiceRunningError",
    "StopFlag",
    "TotalsMirror",
    "apply_rt_priority",
    "refuse_if_running",
    "run_node",
    "signals_set_stop",
]

STANDARD_COUNTERS = ("frames_in", "frames_out", "rejected_frames", "late_inputs", "missing_inputs")
ROUTER_LOSSES = "router_losses"
"""Counter of the times a node's router links went from some to none (buses that count them only)."""

_log = logging.getLogger("rc_hil.node")


@dataclass(frozen=True, slots=True)
class NodeOptions:
    """The options every node shares (``--rig --connect --listen --zenoh-mode --rt-priority``).

    ``connect`` / ``listen`` / ``zenoh_mode`` left empty fall back to the environment and then the
    defaults of :func:`protocols.session.resolve_settings` when :meth:`session_settings` is called.
    """

    rig: str = DEFAULT_RIG
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_mode: str | None = None
    rt_priority: RtPriority = field(default_factory=RtPriority)
    router_loss_stop_s: float | None = None
    """Stop the node once its router has been gone this long (``None``: run on; peers may still link)."""

    def __post_init__(self) -> None:
        validate_name(self.rig, "rig")
        if self.router_loss_stop_s is not None and not 0 < self.router_loss_stop_s < float("inf"):
            raise ValueError(f"router_loss_stop_s must be > 0 s, got {self.router_loss_stop_s!r}")
        object.__setattr__(self, "rt_priority", RtPriority.parse(self.rt_priority))
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f"{name} must be a sequence of endpoints, got the string {value!r}")
            object.__setattr__(self, name, tuple(value))

    @classmethod
    def from_cli(
        cls,
        rig: str = DEFAULT_RIG,
        connect: Iterable[str] | None = None,
        listen: Iterable[str] | None = None,
        zenoh_mode: str | None = None,
        rt_priority: str = "off",
    ) -> NodeOptions:
        """Build from command-line values (``None``: not given) and validate the session part."""
        options = cls(
            rig,
            tuple(connect or ()),
            tuple(listen or ()),
            zenoh_mode,
            RtPriority.parse(rt_priority),
            _router_loss_stop_from_env(os.environ),
        )
        options.session_settings()
        return options

    @property
    def keys(self) -> RigKeys:
        """Key builder of this rig."""
        return RigKeys(self.rig)

    def session_settings(self, env: Mapping[str, str] | None = None) -> SessionSettings:
        """Resolve against the environment and defaults (``ValueError`` naming the bad option)."""
        return resolve_settings(self.connect, self.listen, self.zenoh_mode, env)

    def to_dict(self, env: Mapping[str, str] | None = None) -> dict[str, Any]:
        """Effective configuration, JSON-ready (``--check-config``)."""
        return {
            "rig": self.rig,
            "zenoh": self.session_settings(env).to_dict(),
            "rt_priority": self.rt_priority.cli_value(),
            "router_loss_stop_s": self.router_loss_stop_s,
        }


ENV_ROUTER_LOSS_STOP = "RC_HIL_ROUTER_LOSS_STOP_S"
"""Seconds without a router after which a node stops (docker compose sets it: its services are clients,
nothing reaches them without the router, and a service must not outlive the deployment it belongs to)."""


def _router_loss_stop_from_env(env: Mapping[str, str]) -> float | None:
    text = env.get(ENV_ROUTER_LOSS_STOP, "").strip()
    if not text:
        return None
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{ENV_ROUTER_LOSS_STOP} must be a number of seconds, got {text!r}") from None


class StopFlag:
    """A thread-safe stop flag that reads as a bool: ``while not stop: ...``."""

    __slots__ = ("_event", "reason")

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def set(self, reason: str = "requested") -> None:
        """Ask the node loop to end."""
        if not self._event.is_set():
            self.reason = reason
        self._event.set()

    def is_set(self) -> bool:
        """Whether a stop was requested."""
        return self._event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Sleep until stop is requested or ``timeout_s`` passes; returns whether it is set."""
        return self._event.wait(timeout_s)

    def __bool__(self) -> bool:
        return self._event.is_set()


class Counters:
    """Named non-negative event counters of a node, safe to bump from one thread and read from another.

    Parameters
    ----------
    extra
        Counter names beyond :data:`STANDARD_COUNTERS`; :meth:`add` refuses undeclared names, so a typo
        is an error instead of a silent new counter.
    """

    def __init__(self, *extra: str) -> None:
        self._values: dict[str, int] = dict.fromkeys((*STANDARD_COUNTERS, *extra), 0)
        self._lock = threading.Lock()

    def add(self, name: str, n: int = 1) -> None:
        """Add ``n`` (>= 0) to counter ``name``."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        with self._lock:
            if name not in self._values:
                raise ValueError(f"name {name!r} is not a declared counter: {sorted(self._values)}")
            self._values[name] += n

    def declare(self, name: str) -> None:
        """Add counter ``name`` (at 0) if it does not exist yet."""
        with self._lock:
            self._values.setdefault(name, 0)

    def __getitem__(self, name: str) -> int:
        return self._values[name]

    def snapshot(self) -> dict[str, int]:
        """A copy of all counters."""
        with self._lock:
            return dict(self._values)


class TotalsMirror:
    """Adds the growth of cumulative totals (a step object's own counters) to a node's :class:`Counters`,
    which take only increments.

    Each :meth:`update` adds, per name, how much the total grew since the last call (from 0 the first
    time); a total that went down (a restored state) becomes the new base without subtracting.
    """

    def __init__(self, counters: Counters) -> None:
        self._counters = counters
        self._last: dict[str, int] = {}

    def update(self, totals: Mapping[str, int]) -> dict[str, int]:
        """Add each total's growth; returns the names that grew and by how much."""
        grown: dict[str, int] = {}
        for name, value in totals.items():
            delta = value - self._last.get(name, 0)
            if delta > 0:
                self._counters.add(name, delta)
                grown[name] = delta
            self._last[name] = value
        return grown


class Figures:
    """Latest finite float figures of a node (latencies, jitter), published with its health."""

    def __init__(self) -> None:
        self._values: dict[str, float] = {}
        self._lock = threading.Lock()

    def set(self, name: str, value: float) -> None:
        """Set figure ``name`` (a unit-suffixed name such as ``latency_p99_us``)."""
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            raise ValueError(f"figure {name!r} must be finite, got {value!r}")
        with self._lock:
            self._values[name] = value

    def discard(self, *names: str) -> None:
        """Remove figures that no longer hold (a window with no values); absent names are ignored."""
        with self._lock:
            for name in names:
                self._values.pop(name, None)

    def snapshot(self) -> dict[str, float]:
        """A copy of all figures."""
        with self._lock:
            return dict(self._values)


@dataclass
class NodeContext:
    """What :func:`run_node` hands the node body."""

    service: str
    bus: Bus
    keys: RigKeys
    stop: StopFlag
    counters: Counters
    figures: Figures
    status: HealthStatus = HealthStatus.STARTING
    _health_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _health_publisher: Any = field(default=None, repr=False)
    _recorders: list[RecordingPublisher] = field(default_factory=list, repr=False)
    health_hooks: list[Callable[[], None]] = field(default_factory=list, repr=False)
    """Called by the health thread before each periodic frame: work that must stay off the loop thread
    (percentiles of a latency histogram held the GIL ~0.2-0.6 ms, the next sample's answer with it)."""
    control: ControlDesk = field(init=False, repr=False)
    """The service's live commands (:mod:`protocols.control`); :func:`run_node` serves them."""

    def __post_init__(self) -> None:
        self.control = ControlDesk(self.service, self.bus, self.keys, snapshot=self.status_snapshot)

    def status_snapshot(self) -> dict[str, Any]:
        """Status, counters and figures now (the ``counters`` live command)."""
        return {
            "status": self.status.value,
            "counters": self.counters.snapshot(),
            "figures": self.figures.snapshot(),
        }

    def control_publisher(self, key: str) -> RecordingPublisher:
        """Declare the publisher of control stream ``key`` (feedback, command or set-point), or of a
        record-only stream (a drive's timing, :meth:`~protocols.bus.RecordingPublisher.hold`).

        Its frames also go, batched, to the key's record key for the monitor
        (:class:`~protocols.bus.RecordingPublisher`); frames held longer than their age limit
        (``protocols.bus.RECORD_BATCHING``) are sent by the node's flush thread every
        ``RECORD_FLUSH_PERIOD_S``, and all held frames when the node ends.
        """
        recorder = publisher_for(self.bus, key)
        if not isinstance(recorder, RecordingPublisher):
            raise ValueError(f"key {key!r} is not a control stream key")
        self._recorders.append(recorder)
        return recorder

    def flush_records(self, stale_only: bool = False) -> None:
        """Send every control publisher's held record frames (``stale_only``: those held too long)."""
        for recorder in self._recorders:
            with suppress(BusClosedError):
                if stale_only:
                    recorder.flush_stale()
                else:
                    recorder.flush()

    def set_status(self, status: HealthStatus) -> None:
        """Change the status reported in the next health frame (published at once)."""
        self.status = HealthStatus(status)
        self.publish_health()

    def health_frame(self) -> HealthFrame:
        """The health frame describing this node now."""
        return HealthFrame(
            service=self.service,
            pid=os.getpid(),
            timestamp_ns=time.time_ns(),
            status=self.status,
            counters=self.counters.snapshot(),
            figures=self.figures.snapshot(),
        )

    def publish_health(self) -> None:
        """Publish one health frame now (no-op once the bus is closed)."""
        if self._health_publisher is None:
            return
        frame = self.health_frame().encode()
        with self._health_lock, suppress(BusClosedError):
            self._health_publisher.put(frame)


class _RouterWatch:
    """Follows a bus's router link count between health frames (``router_links`` / ``router_losses``)."""

    def __init__(
        self,
        node: NodeContext,
        count: Callable[[], int],
        peers: Callable[[], int] | None = None,
        stop_after_s: float | None = None,
    ) -> None:
        self._node = node
        self._count = count
        self._peers = peers
        self._stop_after_s = stop_after_s
        self._linked: bool | None = None
        self._lost_since: float | None = None
        node.counters.declare(ROUTER_LOSSES)
        self.check()

    def check(self) -> None:
        try:
            links = self._count()
        except Exception:  # a session closing under us: no links to report
            links = 0
        self._node.figures.set("router_links", links)
        if self._peers is not None:
            try:
                self._node.figures.set("peer_links", self._peers())
            except Exception:  # as above
                self._node.figures.set("peer_links", 0)
        linked = links > 0
        if self._linked and not linked:
            self._node.counters.add(ROUTER_LOSSES)
            _log.warning("%s: lost the link to the router", self._node.service)
        elif self._linked is False and linked and self._node.counters[ROUTER_LOSSES] > 0:
            _log.info("%s: linked to a router again", self._node.service)
        if linked:
            self._lost_since = None
        elif self._linked and self._lost_since is None:
            self._lost_since = time.monotonic()
        self._linked = linked
        lost_s = 0.0 if self._lost_since is None else time.monotonic() - self._lost_since
        if self._stop_after_s is not None and lost_s >= self._stop_after_s and not self._node.stop:
            _log.error("%s: no router for %.1f s: stopping", self._node.service, lost_s)
            self._node.stop.set("router lost")


#: How often a node sends the record batches held longer than their age limit.
RECORD_FLUSH_PERIOD_S = 0.02


def _health_loop(
    node: NodeContext, period_s: float, done: threading.Event, watch: _RouterWatch | None
) -> None:
    while not done.wait(period_s):
        if watch is not None:
            watch.check()
        for hook in node.health_hooks:
            try:
                hook()
            except Exception:  # a figure gone wrong must not end the health frames
                _log.exception("%s: health hook failed", node.service)
        node.publish_health()


def _record_flush_loop(node: NodeContext, period_s: float, done: threading.Event) -> None:
    # Wakes 50 times a second, sleeping in between: a stream that paused or ended (the last samples of a
    # run) reaches the monitor within ~2 periods instead of waiting for a batch to fill.
    while not done.wait(period_s):
        node.flush_records(stale_only=True)


#: How long a service started by hand looks for a running namesake (liveliness query, then its health).
DUPLICATE_CHECK_S = 1.0


def refuse_if_running(service: str, bus: Bus, keys: RigKeys, timeout_s: float = DUPLICATE_CHECK_S) -> None:
    """Raise :class:`ServiceRunningError` if ``service`` already runs on the rig (its liveliness token).

    Ask through a client session: a peer session just opened may not yet have the direct links to the
    other peers that answer for their tokens (a query then finds nothing). The query is bounded by the
    bus (1 s on Zenoh); the message names the pid from the running one's health frames, waited for at
    most ``timeout_s`` more.
    """
    alive = getattr(bus, "alive_services", None)
    if not callable(alive):
        return
    if service not in alive():
        return
    pid: int | None = None
    inbox = bus.inbox([keys.health(service)])
    try:
        deadline = time.monotonic() + timeout_s
        while pid is None and (remaining := deadline - time.monotonic()) > 0:
            message = inbox.recv(min(remaining, 0.2))
            if message is not None:
                with suppress(ProtocolError):
                    pid = HealthFrame.decode(message.payload).pid
    finally:
        inbox.close()
    who = f"pid {pid}" if pid is not None else "pid not reported"
    raise ServiceRunningError(
        f"{service} is already running on rig {keys.rig!r} ({who}): one rig name, one running loop. "
        f"Stop it first (kill -TERM {pid if pid is not None else '<pid>'}; SIGTERM quick-stops a drive), "
        "or choose another --rig."
    )


@contextmanager
def signals_set_stop(stop: StopFlag) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop``; a second one raises KeyboardInterrupt. Main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: PyFrame | None) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextmanager
def run_node(
    service: str,
    options: NodeOptions,
    *,
    bus: Bus | None = None,
    counters: Counters | None = None,
    health_period_s: float = 0.5,
    install_signals: bool = True,
    stop: StopFlag | None = None,
    open_bus: Callable[[NodeOptions], Bus] | None = None,
    describe: Callable[[], Mapping[str, Any]] | None = None,
) -> Iterator[NodeContext]:
    """Run the body of node ``service`` with signals, bus, liveliness and health taken care of.

    Parameters
    ----------
    service
        Service name (one key chunk), e.g. ``"controller"``.
    options
        Shared node options (rig, Zenoh endpoints and mode).
    bus
        A bus to use instead of opening one (e.g. an :class:`~protocols.bus.InprocBus`); it is *not*
        closed on exit, only this node's token and publishers end. ``None`` opens a
        :class:`~protocols.zenoh_bus.ZenohBus` (or ``open_bus(options)``), closed on every exit path.
    counters
        The node's counters (:class:`Counters` with the standard names when ``None``).
    health_period_s
        Period of the health frames (> 0).
    install_signals
        Install the SIGINT/SIGTERM handlers (only possible in the main thread; ignored elsewhere).
    stop
        A stop flag to use (so a test or a runner can stop the node); a new one when ``None``.
    describe
        The service's effective configuration, for the ``config`` live command (:mod:`protocols.control`).

    Yields
    ------
    NodeContext
        With ``status`` already ``running``.
    """
    validate_name(service, "service")
    if not health_period_s > 0:
        raise ValueError(f"health_period_s must be > 0, got {health_period_s!r}")
    stop = StopFlag() if stop is None else stop
    with signals_set_stop(stop) if install_signals else _no_signals():
        owned = bus is None
        if bus is None:
            apply_rt_priority(service, options.rt_priority)  # before the session's threads exist
            if open_bus is None and bound_parent() is None:  # rc-hil up checked its rig before its children
                _refuse_if_running_by_hand(service, options)
            bus = open_bus(options) if open_bus is not None else _open_zenoh_bus(options)
        done = threading.Event()
        thread: threading.Thread | None = None
        flusher: threading.Thread | None = None
        token = None
        node = NodeContext(
            service=service,
            bus=bus,
            keys=options.keys,
            stop=stop,
            counters=Counters() if counters is None else counters,
            figures=Figures(),
        )
        node.control.describe = describe
        try:
            token = bus.declare_alive(service)
            node._health_publisher = bus.publisher(options.keys.health(service), StreamClass.MONITOR)
            router_count = getattr(bus, "router_count", None)
            peer_count = getattr(bus, "peer_count", None)
            watch = (
                _RouterWatch(
                    node,
                    router_count,
                    peer_count if callable(peer_count) else None,
                    options.router_loss_stop_s,
                )
                if callable(router_count)
                else None
            )
            node.set_status(HealthStatus.RUNNING)
            node.control.start()
            if owned:
                # A node process: move everything imported and set up so far out of the collector's reach.
                # A full collection walks every tracked object (~70,000 once numpy, zenoh and rerun are
                # loaded: ~24 ms, ~50 samples at 2 kHz); frozen, the loop's own garbage costs microseconds.
                gc.freeze()
            thread = threading.Thread(
                target=_health_loop,
                args=(node, health_period_s, done, watch),
                name=f"{service}-health",
                daemon=True,
            )
            thread.start()
            flusher = threading.Thread(
                target=_record_flush_loop,
                args=(node, RECORD_FLUSH_PERIOD_S, done),
                name=f"{service}-records",
                daemon=True,
            )
            flusher.start()
            yield node
        finally:
            done.set()
            node.control.close()
            if thread is not None:
                thread.join(timeout=2.0)
            if flusher is not None:
                flusher.join(timeout=2.0)
            try:
                node.flush_records()
                node.status = HealthStatus.STOPPING
                node.publish_health()
                if token is not None:
                    token.undeclare()
            finally:
                node._health_publisher = None
                if owned:
                    bus.close()


#: The GIL switch interval of a process under SCHED_FIFO (the emulator's loop sets the same for itself).
REALTIME_SWITCH_INTERVAL_S = 50e-6


def apply_rt_priority(service: str, setting: RtPriority) -> int:
    """Put this process under SCHED_FIFO as ``setting`` asks for ``service``; the priority it got (0: normal).

    ``auto`` falls back to the normal policy with one warning naming the capability; an explicit
    priority that is not permitted raises :class:`RealtimeRefusedError` (the user asked for it).
    """
    priority = setting.for_service(service)
    if priority == 0:
        return 0
    if make_realtime(0, priority):  # refused where not permitted: no separate probe needed
        _log.info("%s: SCHED_FIFO priority %d", service, priority)
        # A thread of ours holding the GIL (health frame, record flush, figures) when a feedback frame
        # wakes the loop thread would keep it waiting up to the default 5 ms switch interval.
        sys.setswitchinterval(min(sys.getswitchinterval(), REALTIME_SWITCH_INTERVAL_S))
        return priority
    if setting.auto:
        _log.warning("%s: --rt-priority auto: normal priority. %s", service, CAPABILITY_HINT)
        return 0
    raise RealtimeRefusedError(f"{service}: --rt-priority {setting.base}: {CAPABILITY_HINT}")


@contextmanager
def _no_signals() -> Iterator[None]:
    yield


def _refuse_if_running_by_hand(service: str, options: NodeOptions) -> None:
    """:func:`refuse_if_running` through a short client session on the node's router (none answering
    within :data:`DUPLICATE_CHECK_S`: nobody to ask, the node starts as before)."""
    environ = {k: v for k, v in os.environ.items() if k != ENV_LISTEN}  # a client does not listen
    config = zenoh_config(resolve_settings(options.connect, None, "client", environ))
    timeout_ms = str(round(DUPLICATE_CHECK_S * 1000))
    config.insert_json5("connect/timeout_ms", timeout_ms)
    config.insert_json5("transport/unicast/open_timeout", timeout_ms)
    os.environ.setdefault(RUNTIME_ENV, DEFAULT_RUNTIME)
    limit_malloc_arenas()
    try:
        session = zenoh.open(config)
    except zenoh.ZError:
        return
    with ZenohBus(session, options.rig) as probe:
        refuse_if_running(service, probe, options.keys)


def _open_zenoh_bus(options: NodeOptions) -> Bus:
    return ZenohBus.open(options.session_settings(), options.rig)
