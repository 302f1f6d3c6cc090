"""The :class:`protocols.bus.Bus` seam over one Zenoh session.

QoS per stream class (chosen on measurements, ``benchmarks/bench_protocols.py``)
-------------------------------------------------------------------------------
``CONTROL`` (feedback, command, set-point)
    ``express=True`` (no batching: each frame leaves at once), ``Priority.REAL_TIME`` (its own
    transmission queue, served before every other priority), ``CongestionControl.BLOCK``, reliable: a
    control frame is never silently dropped. A frame that cannot leave in time shows up as a *late* or
    *missed* command that the emulator counts, instead of a loss nobody sees.
``MONITOR`` (knot, cycle, health)
    ``Priority.DATA_LOW``, ``express=True``, ``CongestionControl.BLOCK``. Knot and cycle frames are the
    experiment record, so losing them is a wrong result; they are rare (one per knot / period, health at
    2 Hz), so batching buys nothing, and a batched frame still queued when a session closes is lost (the
    last burst of every batched run went missing, which would eat a node's final ``stopping`` frame).

Measured (2 shared CPUs, loopback, embedded router, ``python benchmarks/bench_protocols.py``: 3 interleaved
rounds of 2000 command->feedback round trips per setting; median over rounds of p50 / p99; two
invocations a few minutes apart, series 1 before the monitor stream was made express):

================================================  ======================  ======================
setting                                           series 1                series 2
================================================  ======================  ======================
zenoh default (DATA, DROP, batched), peer         294 / 1602 us           162 / 543 us
REAL_TIME, BLOCK, batched, peer                   238 / 1556 us           128 / 829 us
chosen CONTROL, peer                              169 / 331 us            245 / 899 us
chosen CONTROL, client (through the router)       519 / 3278 us           213 / 1866 us
+ 20 000 knot frames/s from a 3rd process:
chosen CONTROL, monitor DROP (express)            --                      348 / 4593 us
chosen CONTROL, monitor BLOCK (chosen)            319 / 4169 us           268 / 3087 us
================================================  ======================  ======================

On this box the run-to-run spread is larger than any difference between the quiet-link settings, so the
control QoS is not chosen for speed; it is chosen for never dropping and for its own priority queue. The
flood decides the monitor setting: with DROP (express) 1/4 to 1/3 of the knot frames were lost
(19 931 of 29 680, 25 375 of 28 160, 32 660 of 34 240), with BLOCK at most 7 of ~30 000 (the end of the
run), and the control round trip under the flood was no worse with BLOCK. Peer mode stays the default:
client mode adds the router hop (higher p99 in both series).

Receiving: each inbox is one ``queue.SimpleQueue`` fed by a Zenoh callback that runs directly on the
Zenoh network thread (``Callback(indirect=False)``): it only wraps the sample and enqueues it, so it never
blocks the network thread, and ``recv(timeout_s)`` gets a real timeout (a Zenoh ``FifoChannel.recv`` has
none) which a node loop needs to notice its stop flag.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import zenoh

from protocols.bus import BusClosedError, Message, StreamClass
from protocols.keys import DEFAULT_RIG, RigKeys, parse_key
from protocols.session import SessionSettings, zenoh_config

__all__ = ["DEFAULT_QOS", "QosSettings", "ZenohBus"]


@dataclass(frozen=True, slots=True)
class QosSettings:
    """Zenoh publisher QoS of one stream class."""

    priority: zenoh.Priority
    congestion_control: zenoh.CongestionControl
    express: bool


DEFAULT_QOS: Mapping[StreamClass, QosSettings] = {
    StreamClass.CONTROL: QosSettings(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK, express=True),
    StreamClass.MONITOR: QosSettings(zenoh.Priority.DATA_LOW, zenoh.CongestionControl.BLOCK, express=True),
}

_CLOSED = object()  # sentinel put into an inbox queue to wake its readers on close


class _ZenohPublisher:
    __slots__ = ("_bus", "_key", "_publisher", "stream")

    def __init__(self, bus: ZenohBus, key: str, stream: StreamClass, publisher: zenoh.Publisher) -> None:
        self._bus = bus
        self._key = key
        self._publisher = publisher
        self.stream = stream

    @property
    def key(self) -> str:
        return self._key

    def put(self, payload: bytes) -> None:
        if self._bus.closed:
            raise BusClosedError(f"put on {self._key!r} after the bus was closed")
        self._publisher.put(payload)

    def wait_matched(self, timeout_s: float) -> bool:
        """Wait until at least one subscriber matches this key (Zenoh matching status); False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not self._publisher.matching_status:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True


class _ZenohInbox:
    def __init__(self, session: zenoh.Session, keys: Sequence[str]) -> None:
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._closed = False
        put = self._queue.put

        def on_sample(sample: zenoh.Sample) -> None:
            put(Message(str(sample.key_expr), sample.payload.to_bytes()))

        handler = zenoh.handlers.Callback(on_sample, indirect=False)
        self._subscribers = [session.declare_subscriber(key, handler) for key in keys]

    def recv(self, timeout_s: float | None) -> Message | None:
        """Next message, or ``None`` after ``timeout_s`` (``0`` polls) or once the inbox is closed."""
        try:
            if timeout_s is not None and timeout_s <= 0:
                item = self._queue.get_nowait()
            else:
                item = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None
        if item is _CLOSED:
            self._queue.put(_CLOSED)  # wake the next reader too
            return None
        return item  # type: ignore[return-value]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for subscriber in self._subscribers:
            with contextlib.suppress(zenoh.ZError):  # the session may have closed first
                subscriber.undeclare()
        self._queue.put(_CLOSED)


class _ZenohToken:
    def __init__(self, token: zenoh.LivelinessToken) -> None:
        self._token: zenoh.LivelinessToken | None = token

    def undeclare(self) -> None:
        token, self._token = self._token, None
        if token is not None:
            with contextlib.suppress(zenoh.ZError):  # already gone with its session
                token.undeclare()


class ZenohBus:
    """:class:`protocols.bus.Bus` over one ``zenoh.Session``.

    Parameters
    ----------
    session
        An open session; :meth:`close` closes it (the bus owns it).
    rig
        Rig name for health / liveliness keys.
    qos
        QoS per stream class; :data:`DEFAULT_QOS` unless a benchmark compares alternatives.
    """

    def __init__(
        self,
        session: zenoh.Session,
        rig: str = DEFAULT_RIG,
        qos: Mapping[StreamClass, QosSettings] = DEFAULT_QOS,
    ) -> None:
        self._keys = RigKeys(rig)
        self._session = session
        self._qos = dict(qos)
        self._lock = threading.Lock()
        self._inboxes: list[_ZenohInbox] = []
        self._tokens: list[_ZenohToken] = []
        self.closed = False

    @classmethod
    def open(
        cls,
        settings: SessionSettings,
        rig: str = DEFAULT_RIG,
        qos: Mapping[StreamClass, QosSettings] = DEFAULT_QOS,
    ) -> ZenohBus:
        """Open a session from :class:`protocols.session.SessionSettings` and wrap it."""
        keys = RigKeys(rig)  # validate before opening anything
        return cls(zenoh.open(zenoh_config(settings)), keys.rig, qos)

    @property
    def keys(self) -> RigKeys:
        """Key builder of this bus's rig."""
        return self._keys

    @property
    def session(self) -> zenoh.Session:
        """The wrapped session (for Zenoh features outside the seam)."""
        return self._session

    def _check_open(self, what: str) -> None:
        if self.closed:
            raise BusClosedError(f"{what} on a closed bus")

    def publisher(self, key: str, stream: StreamClass) -> _ZenohPublisher:
        """Declare a publisher on ``key`` with the QoS of ``stream``."""
        self._check_open("publisher")
        if not isinstance(stream, StreamClass):
            raise ValueError(f"stream must be a StreamClass, got {stream!r}")
        qos = self._qos[stream]
        publisher = self._session.declare_publisher(
            key,
            priority=qos.priority,
            congestion_control=qos.congestion_control,
            express=qos.express,
            reliability=zenoh.Reliability.RELIABLE,
        )
        return _ZenohPublisher(self, key, stream, publisher)

    def inbox(self, keys: Sequence[str]) -> _ZenohInbox:
        """One FIFO over the key-expressions ``keys`` (one Zenoh subscriber each)."""
        self._check_open("inbox")
        if isinstance(keys, str) or not keys:
            raise ValueError(f"keys must be a non-empty sequence of key-expressions, got {keys!r}")
        inbox = _ZenohInbox(self._session, list(keys))
        with self._lock:
            self._inboxes.append(inbox)
        return inbox

    def declare_alive(self, service: str) -> _ZenohToken:
        """Declare the liveliness token ``hil/{rig}/service/{service}/health``."""
        self._check_open("declare_alive")
        token = _ZenohToken(self._session.liveliness().declare_token(self._keys.health(service)))
        with self._lock:
            self._tokens.append(token)
        return token

    def alive_services(self, timeout_s: float = 1.0) -> set[str]:
        """Services of this rig holding a liveliness token (a liveliness query, at most ``timeout_s``)."""
        self._check_open("alive_services")
        names: set[str] = set()
        for reply in self._session.liveliness().get(self._keys.all_health(), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    service = parse_key(str(reply.ok.key_expr)).service
                except ValueError:
                    continue  # someone else's token under our prefix: not an rc-hil service
                if service is not None:
                    names.add(service)
        return names

    def router_count(self) -> int:
        """Routers this session has a link to now (0 while the router is down or unreachable).

        :func:`protocols.node.run_node` polls it with every health frame to notice a lost router.
        """
        if self.closed:
            return 0
        return len(list(self._session.info.routers_zid()))

    def close(self) -> None:
        """Undeclare tokens and subscribers and close the session; idempotent."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            inboxes, self._inboxes = self._inboxes, []
            tokens, self._tokens = self._tokens, []
        try:
            for token in tokens:
                token.undeclare()
            for inbox in inboxes:
                inbox.close()
        finally:
            self._session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
