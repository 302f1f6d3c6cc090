"""The :class:`protocols.bus.Bus` seam over one Zenoh session.

QoS per stream class (chosen on measurements, ``benchmarks/bench_protocols.py``)
-------------------------------------------------------------------------------
``CONTROL`` (feedback, command, set-point)
    ``express=True`` (no batching: each frame leaves at once), ``Priority.REAL_TIME`` (its own
    transmission queue, served before every other priority), ``CongestionControl.BLOCK``, reliable: a
    control frame is never silently dropped. A frame that cannot leave in time shows up as a *late* or
    *missed* command that the emulator counts, instead of a loss nobody sees.
``RECORD`` (the record copies of the control streams, ``hil/{rig}/record/**``)
    ``Priority.DATA_LOW``, ``express=True``, ``CongestionControl.DROP``. The loop thread of every control
    publisher also puts these; with BLOCK a monitor that stops reading (a stopped process, a slow disk)
    fills its link and the next record put blocks that loop thread, a drive watchdog trip away from a
    fault. With DROP the batch is lost instead and the monitor counts the gap in the frames' ``seq``.
``MONITOR`` (knot, cycle, health)
    ``Priority.DATA_LOW``, ``express=True``, ``CongestionControl.BLOCK``. Knot and cycle frames are the
    experiment record, so losing them is a wrong result; they are rare (one per knot / period, health at
    2 Hz), so batching buys nothing, and a batched frame still queued when a session closes is lost (the
    last burst of every batched run went missing, which would eat a node's final ``stopping`` frame).

Measured (2 shared CPUs, loopback, embedded router, ``python -m benchmarks.bench_protocols``: 3 interleaved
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

Receiving (``benchmarks/bench_pingpong.py``, two bare processes, 2,000 round trips, load average ~9 on 2
CPUs): a Zenoh ``FifoChannel`` read with its blocking ``recv()`` had a round trip of 51 / 2181 us p50 / p99
and 35 us of CPU per round trip in each process; a callback on the network thread feeding a
``queue.SimpleQueue`` (this module's first design) 184 / 3365 us and ~87 us; a busy ``try_recv()`` poll
94 / 4101 us and ~480 us. The callback costs because Zenoh's network thread must take the GIL for every
frame; the FIFO hands frames over in Rust and the receiving thread waits without the GIL. So each
concrete inbox key is one ``FifoChannel``; timed waits and ``close()`` end a blocked ``recv()`` with a wake
token put to the session's own subscribers only (:class:`_Waker`). Wildcard key-expressions (the
monitor's) get a ``FifoChannel`` too, a smaller one (a queued Zenoh sample pins ~8 KiB of receive buffer:
a lagging monitor on a 16,384-deep FIFO per key grew by ~1 GiB in a 30 s soak). They had a callback
before, copying each frame into a Python queue, but a callback needs the GIL on Zenoh's network thread
for every frame, and under a flood the monitor's receiving fell behind its BLOCK publishers
(``benchmarks/fuzz_load.py``, 10 s at 10,000 frames/s, ~7,000/s of them to the monitor: 19, 22, 35 and
37 lockstep timeouts of the loop with the callback, 8, 8, 8, 8, 11 and 22 with the FIFO; 0 in one run
without a monitor). An inbox over several key-expressions, or over a wildcard, polls them with a short
nap (nodes keep their hot paths on single concrete-key inboxes).
"""

from __future__ import annotations

import contextlib
import heapq
import math
import os
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from protocols.bus import BusBase, BusClosedError, Message, PublisherBase, StreamClass
from protocols.keys import DEFAULT_RIG, RigKeys, parse_key
from protocols.session import SessionSettings, limit_malloc_arenas, zenoh_config

__all__ = ["DEFAULT_QOS", "DEFAULT_RUNTIME", "RUNTIME_ENV", "QosSettings", "ZenohBus"]


@dataclass(frozen=True, slots=True)
class QosSettings:
    """Zenoh publisher QoS of one stream class."""

    priority: zenoh.Priority
    congestion_control: zenoh.CongestionControl
    express: bool


DEFAULT_QOS: Mapping[StreamClass, QosSettings] = {
    StreamClass.CONTROL: QosSettings(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK, express=True),
    StreamClass.MONITOR: QosSettings(zenoh.Priority.DATA_LOW, zenoh.CongestionControl.BLOCK, express=True),
    StreamClass.RECORD: QosSettings(zenoh.Priority.DATA_LOW, zenoh.CongestionControl.DROP, express=True),
}

RUNTIME_ENV = "ZENOH_RUNTIME"
DEFAULT_RUNTIME = (
    "(rx: (worker_threads: 1), tx: (worker_threads: 1), net: (worker_threads: 1), "
    "acc: (worker_threads: 1), app: (worker_threads: 1))"
)
"""Zenoh's runtimes with one worker thread each (set unless ``ZENOH_RUNTIME`` is already in the
environment): two Python processes ping-ponging had 49 / 174 and 51 / 1199 us round trips p50 / p99 with
27-47 us CPU per round trip, against 192 / 4178 and 63 / 1594 us and 40-90 us with Zenoh's default
threads (interleaved runs, load average ~9 on 2 CPUs): fewer threads hand a frame over fewer times."""
# Frames queued per concrete key before Zenoh's network thread waits (BLOCK): 8 s at 2 kHz, <= ~130 MiB
# of pinned receive buffers for a consumer that stopped reading.
_FIFO_CAPACITY = 1 << 14
# Per wildcard key-expression (the monitor's record/**, health/*): ~2 s of the fuzz benchmark's flood,
# ~8 s of record batches, <= ~32 MiB pinned.
_WILDCARD_FIFO_CAPACITY = 1 << 12
_MULTI_NAP_S = 0.0005  # first nap between polls of a multi-key inbox ...
_MULTI_NAP_MAX_S = 0.004  # ... doubling while nothing comes (an idle observer wakes 250, not 2000 times/s)
_QUERY_FIFO_CAPACITY = 64  # queries waiting for a service (operator commands: a few at a time)
_QUERY_NAP_S = 0.02  # poll period of a timed queryable wait


class _ZenohPublisher(PublisherBase):
    __slots__ = ("_publisher",)

    def __init__(self, bus: ZenohBus, key: str, stream: StreamClass, publisher: zenoh.Publisher) -> None:
        super().__init__(bus, key, stream)
        self._publisher = publisher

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


class _Waker:
    """Ends timed waits of the bus's inboxes: at a wait's deadline it puts the bus's wake token, on one of
    the inbox's keys, to this session's own subscribers only (``Locality.SESSION_LOCAL``).

    A Zenoh ``FifoChannel.recv`` has no timeout and an undeclare does not end it; a sample does. Each
    inbox keeps at most one deadline here: a wait that ends early leaves it in place, and when it fires
    while the inbox waits for a later deadline the inbox just waits again, so a node answering 2,000
    frames a second with 50 ms timeouts costs this thread ~20 wake-ups a second, not 2,000.
    """

    def __init__(self, session: zenoh.Session, token: bytes) -> None:
        self._session = session
        self._token = token
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, _ZenohInbox]] = []
        self._serial = 0
        self._closed = False
        self._thread: threading.Thread | None = None

    def arm(self, deadline: float, inbox: _ZenohInbox) -> None:
        """Wake ``inbox`` at ``deadline`` (``time.monotonic()`` seconds) if it is then blocked in a wait."""
        with self._cond:
            if self._closed:
                return
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="zenoh-bus-waker", daemon=True)
                self._thread.start()
            self._serial += 1
            heapq.heappush(self._heap, (deadline, self._serial, inbox))
            if self._heap[0][1] == self._serial:
                self._cond.notify()

    def wake_now(self, wake_key: str) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._session.put(wake_key, self._token, allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if not self._heap:
                    self._cond.wait()
                    continue
                delay = self._heap[0][0] - time.monotonic()
                if delay > 0:
                    self._cond.wait(delay)
                    continue
                deadline, _, inbox = heapq.heappop(self._heap)
                inbox.deadline_passed(deadline)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=1.0)


class _ZenohInbox:
    """One FIFO over several key-expressions.

    Every key-expression gets a Zenoh ``FifoChannel``: frames are handed over in Rust and the network
    thread never takes the GIL (``benchmarks/bench_pingpong.py``: 2.5x lower round trip and CPU than a
    callback; module docstring for the wildcard case). With one concrete key a wait blocks in ``recv()``;
    a timeout or a close ends it with the bus's wake token (:class:`_Waker`). An inbox over several keys,
    or over a wildcard (no concrete key to put a wake token on), polls them round robin with naps of
    ``_MULTI_NAP_S`` growing to ``_MULTI_NAP_MAX_S`` (keep hot paths on single-key inboxes).
    """

    def __init__(self, session: zenoh.Session, keys: Sequence[str], waker: _Waker, token: bytes) -> None:
        self._closed = False
        self._waker = waker
        self._token = token
        self._subscribers: list[zenoh.Subscriber[Any]] = []
        # (subscriber, its key; None for a wildcard: each sample names its own key)
        self._polls: list[tuple[zenoh.Subscriber[Any], str | None]] = []
        for key in keys:
            wildcard = "*" in key
            capacity = _WILDCARD_FIFO_CAPACITY if wildcard else _FIFO_CAPACITY
            subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
            self._subscribers.append(subscriber)
            self._polls.append((subscriber, None if wildcard else key))
        concrete = [key for _subscriber, key in self._polls if key is not None]
        self._wake_key = concrete[0] if concrete else ""
        self._blocking = len(self._polls) == 1 and bool(concrete)
        self._armed_at = math.inf  # deadline this inbox has with the waker (at most one)
        self._waiting = False  # blocked in FifoChannel.recv (or about to be)
        self._wake_lock = threading.Lock()
        self._next = 0

    def deadline_passed(self, deadline: float) -> None:
        """The waker's call at an armed deadline: wake a blocked wait; otherwise only forget the deadline.

        Skipping the wake token when no wait is blocked (the answer came in time, the usual case on the
        control path) saves a Zenoh put per sample and a stale token to read later: the emulator armed a
        deadline every sample and its waker thread cost 20 % of a core in the 2 kHz run.
        """
        with self._wake_lock:
            if self._armed_at != deadline:
                return  # superseded by a later arm
            if not self._waiting:
                self._armed_at = math.inf  # the next wait arms again
                return
        self._waker.wake_now(self._wake_key)

    def _message(self, sample: zenoh.Sample, key: str | None) -> Message | None:
        payload = sample.payload.to_bytes()
        if payload == self._token:
            return None
        return Message(str(sample.key_expr) if key is None else key, payload)

    def _poll(self) -> Message | None:
        """One message already queued on any key-expression (round robin), without blocking."""
        polls = self._polls
        n = len(polls)
        try:
            for i in range(n):
                subscriber, key = polls[(self._next + i) % n]
                while (sample := subscriber.try_recv()) is not None:
                    message = self._message(sample, key)
                    if message is not None:
                        self._next = (self._next + i + 1) % n
                        return message
        except zenoh.ZError:
            return None  # closed meanwhile in another thread (subscriber undeclared)
        except RuntimeError:
            # "Already mutably borrowed": close() in another thread is undeclaring this subscriber.
            if self._closed:
                return None
            raise
        return None

    def drain(self) -> list[Message]:
        """Every message already queued, in order, without waiting: one call per cycle instead of a
        ``recv(0)`` per message (the emulator latches both drives' commands this way every sample)."""
        if self._closed:
            return []
        out: list[Message] = []
        token = self._token
        try:
            for subscriber, key in self._polls:
                while (sample := subscriber.try_recv()) is not None:
                    payload = sample.payload.to_bytes()
                    if payload != token:
                        out.append(Message(str(sample.key_expr) if key is None else key, payload))
        except zenoh.ZError:
            pass  # closed meanwhile in another thread (subscriber undeclared): what was taken stands
        except RuntimeError:
            if not self._closed:  # else close() in another thread holds the subscriber (undeclare)
                raise
        return out

    def recv(self, timeout_s: float | None) -> Message | None:
        """Next message, or ``None`` after ``timeout_s`` (``0`` polls) or once the inbox is closed."""
        if self._closed:
            return None
        polls = timeout_s is not None and timeout_s <= 0
        if polls or not self._blocking:
            # A blocking wait needs no poll first: the FIFO's recv() returns a queued sample at once, and
            # the poll's try_recv() came back empty on almost every wait of an answering service.
            message = self._poll()
            if message is not None or polls:
                return message
        deadline = math.inf if timeout_s is None else time.monotonic() + timeout_s
        if not self._blocking:
            nap_s = _MULTI_NAP_S
            while not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                time.sleep(min(remaining, nap_s))
                message = self._poll()
                if message is not None:
                    return message
                nap_s = min(2 * nap_s, _MULTI_NAP_MAX_S)
            return None
        subscriber, key = self._polls[0]
        lock = self._wake_lock
        while not self._closed:
            if deadline < math.inf:
                now = time.monotonic()
                if now >= deadline:
                    return None
                with lock:
                    # Set under the lock, so the waker either sees this wait or this wait sees its fired
                    # deadline gone (armed_at reset) and arms again: no wake is ever lost.
                    self._waiting = True
                    arm = not now <= self._armed_at <= deadline
                    if arm:
                        self._armed_at = deadline
                if arm:
                    self._waker.arm(deadline, self)
            else:
                self._waiting = True
            try:
                sample = subscriber.recv()
            except zenoh.ZError:
                return None  # the subscriber went with its session
            finally:
                self._waiting = False
            message = self._message(sample, key)
            if message is not None:
                return message
            self._armed_at = math.inf  # a wake token: ours fired (or a close); re-arm if still waiting
        return None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._blocking:
            self._waker.wake_now(self._wake_key)  # ends a recv() blocked in another thread
        for subscriber in self._subscribers:
            # RuntimeError: a recv() in another thread still holds it; the session close ends it.
            with contextlib.suppress(zenoh.ZError, RuntimeError):
                subscriber.undeclare()


class _ZenohToken:
    def __init__(self, token: zenoh.LivelinessToken) -> None:
        self._token: zenoh.LivelinessToken | None = token

    def undeclare(self) -> None:
        token, self._token = self._token, None
        if token is not None:
            with contextlib.suppress(zenoh.ZError):  # already gone with its session
                token.undeclare()


class _ZenohQuery:
    """A received query; :meth:`reply` answers on the queryable's key and finishes it."""

    __slots__ = ("_key", "_query", "payload")

    def __init__(self, key: str, query: zenoh.Query) -> None:
        self._key = key
        self._query = query
        raw = query.payload
        self.payload = b"" if raw is None else raw.to_bytes()

    def reply(self, payload: bytes) -> None:
        query, self._query = self._query, None
        if query is None:
            raise RuntimeError(f"query on {self._key!r} already answered")
        try:
            query.reply(self._key, bytes(payload))
        except zenoh.ZError:
            pass  # the querier gave up (timeout) or its session closed: nobody to answer
        finally:
            query.drop()  # finalises it: the querier's get() ends without waiting for its timeout


class _ZenohQueryInbox:
    """Queries of one queryable key, from a Zenoh ``FifoChannel``: a wait blocks in Rust without the GIL,
    so the service's desk thread costs nothing until a query comes (a poll every 20 ms took the GIL 50
    times a second in every real-time process). ``close`` ends a blocked wait with a session-local query
    of the bus's wake token; a timed wait (not used on the hot path) polls."""

    def __init__(self, session: zenoh.Session, key: str, token: bytes) -> None:
        self._session = session
        self._key = key
        self._token = token
        self._queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(_QUERY_FIFO_CAPACITY))
        self._closed = False

    def _take(self, query: zenoh.Query) -> _ZenohQuery | None:
        raw = query.payload
        if raw is not None and raw.to_bytes() == self._token:
            query.drop()
            return None
        return _ZenohQuery(self._key, query)

    def recv(self, timeout_s: float | None) -> _ZenohQuery | None:
        if timeout_s is None:
            while not self._closed:
                try:
                    query = self._queryable.recv()
                except zenoh.ZError:
                    return None  # undeclared, or its session closed
                taken = self._take(query)
                if taken is not None:
                    return taken
            return None
        deadline = time.monotonic() + timeout_s
        while not self._closed:
            try:
                query = self._queryable.try_recv()
            except zenoh.ZError:
                return None
            if query is not None and (taken := self._take(query)) is not None:
                return taken
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            time.sleep(min(remaining, _QUERY_NAP_S))
        return None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(zenoh.ZError):  # wake a blocked recv(): a query only this session sees
            self._session.get(
                self._key, payload=self._token, allowed_destination=zenoh.Locality.SESSION_LOCAL, timeout=0.5
            )
        with contextlib.suppress(zenoh.ZError, RuntimeError):
            self._queryable.undeclare()


class ZenohBus(BusBase):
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
        super().__init__(rig)
        self._session = session
        self._qos = dict(qos)
        self._wake_token = b"rc-hil-wake:" + os.urandom(16)  # never a frame: frames are msgpack arrays
        self._waker = _Waker(session, self._wake_token)

    @classmethod
    def open(
        cls,
        settings: SessionSettings,
        rig: str = DEFAULT_RIG,
        qos: Mapping[StreamClass, QosSettings] = DEFAULT_QOS,
    ) -> ZenohBus:
        """Open a session from :class:`protocols.session.SessionSettings` and wrap it."""
        keys = RigKeys(rig)  # validate before opening anything
        os.environ.setdefault(RUNTIME_ENV, DEFAULT_RUNTIME)  # read once, when the first session opens
        limit_malloc_arenas()  # before Zenoh's threads exist: they would each take an arena
        return cls(zenoh.open(zenoh_config(settings)), keys.rig, qos)

    @property
    def session(self) -> zenoh.Session:
        """The wrapped session (for Zenoh features outside the seam)."""
        return self._session

    def publisher(self, key: str, stream: StreamClass) -> _ZenohPublisher:
        """Declare a publisher on ``key`` with the QoS of ``stream``."""
        self._check_open("publisher")
        self._check_stream(stream)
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
        inbox = _ZenohInbox(self._session, list(keys), self._waker, self._wake_token)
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

    def queryable(self, key: str) -> _ZenohQueryInbox:
        """Serve queries on concrete ``key`` (a Zenoh queryable)."""
        self._check_open("queryable")
        if "*" in key:
            raise ValueError(f"key {key!r} must be concrete (no wildcards) to serve queries on")
        inbox = _ZenohQueryInbox(self._session, key, self._wake_token)
        with self._lock:
            self._queryables.append(inbox)
        return inbox

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """A Zenoh ``get`` on ``key`` with ``payload``: the replies within ``timeout_s`` (none: nobody
        serves the key, or it did not answer in time). Error replies are left out."""
        self._check_open("query")
        replies: list[bytes] = []
        for reply in self._session.get(key, payload=bytes(payload), timeout=timeout_s):
            if reply.ok is not None:
                replies.append(reply.ok.payload.to_bytes())
        return replies

    def router_count(self) -> int:
        """Routers this session has a link to now (0 while the router is down or unreachable).

        :func:`protocols.node.run_node` polls it with every health frame to notice a lost router.
        """
        if self.closed:
            return 0
        return len(list(self._session.info.routers_zid()))

    def peer_count(self) -> int:
        """Peers this session has a direct link to now (gossip links peers behind one router)."""
        if self.closed:
            return 0
        return len(list(self._session.info.peers_zid()))

    def _release(self) -> None:
        """After the subscribers and tokens (:meth:`BusBase.close`): the waker, then the session."""
        self._waker.close()
        self._session.close()
