"""The bus seam: what a node needs from the middleware, and an in-memory implementation.

A node talks to a :class:`Bus`: it declares publishers on keys (with a :class:`StreamClass` that picks the
QoS), reads one FIFO :class:`Inbox` fed by several key-expressions, declares a liveliness token for itself
and can ask which services are alive. :class:`InprocBus` implements the same semantics in memory for unit
tests and the in-process runner; :class:`protocols.zenoh_bus.ZenohBus` implements it over one Zenoh
session. This module never imports zenoh.

Semantics both implementations share
------------------------------------
* ``Publisher.put`` delivers the payload to every inbox (on this bus or a peer) with a key-expression that
  matches the key, including inboxes of the publishing bus itself.
* An inbox delivers messages of one publisher in publication order. An inbox over several key-expressions
  is one FIFO; a message whose key matches two of its expressions is delivered once per expression
  (as two Zenoh subscribers would), so give an inbox non-overlapping expressions.
* ``Inbox.recv(timeout_s)`` returns the next :class:`Message`, or ``None`` after ``timeout_s`` seconds
  (``0`` polls, ``None`` waits until a message arrives or the inbox/bus is closed).
* ``declare_alive(service)`` holds a liveliness token on ``hil/{rig}/service/{service}/health`` until
  the token is undeclared or the bus is closed; ``alive_services()`` lists the services holding one.
* ``Publisher.wait_matched(timeout_s)`` waits until some inbox matches the key (start-up ordering
  without sleeps); it returns ``False`` on timeout.
* ``queryable(key)`` serves Zenoh-style queries on concrete ``key``: its :class:`QueryInbox` hands out
  each :class:`Query` once; ``Query.reply(payload)`` answers and finishes it. ``query(key, payload,
  timeout_s)`` sends one to every queryable matching ``key`` and returns the replies that came within
  ``timeout_s`` (an empty list when nobody serves the key: a service that is not running).
* ``close()`` is idempotent and ends every inbox wait; a closed bus refuses new declarations.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from types import TracebackType
from typing import Protocol, Self

from protocols.frames import (
    MAX_BATCH_FRAMES,
    Frame,
    FrameBatch,
    ProtocolError,
    RecordColumns,
    checked_record_payload,
    decode_any,
    encode_all,
    record_payloads,
)
from protocols.keys import DEFAULT_RIG, Axis, KeyKind, RigKeys, parse_key

__all__ = [
    "Bus",
    "BusBase",
    "BusClosedError",
    "Inbox",
    "InprocBus",
    "InprocNetwork",
    "Message",
    "Publisher",
    "PublisherBase",
    "Query",
    "QueryInbox",
    "RecordingPublisher",
    "StreamClass",
    "Token",
    "key_expr_matches",
    "publisher_for",
    "record_batch_rows",
    "stream_class_of",
]


class StreamClass(Enum):
    """QoS class of a stream (the Zenoh settings behind each are in :mod:`protocols.zenoh_bus`)."""

    CONTROL = "control"
    """Feedback, command, set-point: in the loop every Ts; express, real-time priority, never dropped."""
    MONITOR = "monitor"
    """Knot, cycle, health: observed by the monitor; lower priority than the control path."""
    RECORD = "record"
    """The record copies of the control streams (``RigKeys.record``): a consumer that stops reading loses
    record batches (counted as gaps by the monitor) instead of holding back the loop that publishes them."""


_STREAM_OF_KIND = {
    KeyKind.FEEDBACK: StreamClass.CONTROL,
    KeyKind.COMMAND: StreamClass.CONTROL,
    KeyKind.SETPOINT: StreamClass.CONTROL,
    KeyKind.KNOT: StreamClass.MONITOR,
    KeyKind.CYCLE: StreamClass.MONITOR,
    KeyKind.HEALTH: StreamClass.MONITOR,
    KeyKind.TIMING: StreamClass.RECORD,
    KeyKind.CONTROL: StreamClass.MONITOR,  # a queryable: its replies travel with the query's QoS
    KeyKind.EVENT: StreamClass.MONITOR,
}


def stream_class_of(key: str) -> StreamClass:
    """The stream class of an rc-hil key (``ValueError`` if it is not one); record keys are RECORD."""
    parsed = parse_key(key)
    return StreamClass.RECORD if parsed.record else _STREAM_OF_KIND[parsed.kind]


def publisher_for(bus: Bus, key: str) -> Publisher | RecordingPublisher:
    """The publisher a service declares for rc-hil ``key``, with the key's stream class.

    A control key (feedback, command, set-point) gets a :class:`RecordingPublisher` (its frames also go,
    batched, to the key's record key, which the monitor records); a drive's timing key one whose frames
    go to the record key only (:meth:`RecordingPublisher.hold`); every other key a plain publisher.
    Call ``flush()`` on a recording publisher before a stream ends.
    """
    stream = stream_class_of(key)
    parsed = parse_key(key)
    kind = parsed.kind
    rows, age_s = RECORD_BATCHING.get(kind, RECORD_BATCHING[None])
    # Batch boundaries of the streams fall in different cycles (each costs its publisher a build and a
    # put, and the monitor a delivery): by kind, and drive B half a batch after drive A.
    phase = _RECORD_PHASE.get(kind, 0) * rows // 100 + (rows // 2 if parsed.axis is Axis.B else 0)
    if stream is not StreamClass.CONTROL and kind is not KeyKind.TIMING:
        return bus.publisher(key, stream)
    control = bus.publisher(key, stream) if stream is StreamClass.CONTROL else _RecordOnly(key)
    record = bus.publisher(bus.keys.record(key), StreamClass.RECORD)
    return RecordingPublisher(control, record, rows, age_s, phase)


#: Rows and age of a record batch, per kind of the recorded stream. The feedback records also feed the
#: trajectory service, whose set-points run ahead of the measurements by a look-ahead that must outlast
#: three batches (``services.rc_trajectory.node``): 50 ms of them at most, so the trajectory wakes 20
#: times a second at 2 kHz (25 ms batches cost it ~30 % more CPU in the loop: docs/performance.md,
#: "Seventeenth session"). Every other record is read by the monitor only, where fewer, larger batches
#: cost every process less (a put, a delivery and the columns' build and check are per batch) and give
#: the recording larger chunks.
RECORD_BATCHING: Mapping[KeyKind | None, tuple[int, float]] = {
    KeyKind.FEEDBACK: (100, 0.05),
    None: (100, 0.1),
}


def record_batch_rows(kind: KeyKind, period_s: float) -> int:
    """Most rows a record batch of ``kind`` holds when its stream flows at one frame per ``period_s``
    (the row limit, or the age limit's worth of frames when that comes first)."""
    rows, age_s = RECORD_BATCHING.get(kind, RECORD_BATCHING[None])
    if not period_s > 0:
        raise ValueError(f"period_s must be > 0, got {period_s!r}")
    return max(1, min(rows, math.ceil(age_s / period_s)))


# Percent of a batch by which a kind's first batch is short (see publisher_for).
_RECORD_PHASE = {KeyKind.FEEDBACK: 0, KeyKind.COMMAND: 10, KeyKind.TIMING: 20, KeyKind.SETPOINT: 35}


class _RecordOnly:
    """The control side of a stream that is published as its record copy only (a drive's timing)."""

    __slots__ = ("key",)

    def __init__(self, key: str) -> None:
        self.key = key

    def put(self, payload: bytes) -> None:
        raise ValueError(f"{self.key!r} is published as its record copy only: hold() its frames")

    def wait_matched(self, timeout_s: float) -> bool:
        return False


class BusClosedError(RuntimeError):
    """A declaration or put on a bus that was already closed."""


@dataclass(frozen=True, slots=True)
class Message:
    """One received payload and the concrete key it was published on."""

    key: str
    payload: bytes


class Publisher(Protocol):
    """Publishes payloads on one key."""

    @property
    def key(self) -> str: ...

    def put(self, payload: bytes) -> None: ...

    def wait_matched(self, timeout_s: float) -> bool: ...


def _recordable(payload: bytes) -> Frame | bytes:
    """What the record holds for ``payload``: its frame if it is one of a columnar type, else the bytes."""
    payload = bytes(payload)
    try:
        frame = decode_any(payload)
    except ProtocolError:
        return payload
    return frame if RecordColumns.holds(type(frame)) else payload


class RecordingPublisher:
    """A control-stream publisher that also sends what it published, batched, on the key's record key.

    The loop's frames reach the monitor as :class:`~protocols.frames.RecordColumns` frames of up to
    ``frames_per_batch`` rows (one little-endian array per field) instead of one delivery each: on these
    machines a Zenoh delivery costs ~30 us of CPU and a put ~40-60 us, and at 2 kHz the monitor's five
    per-sample subscriptions were a quarter of both cores; as columns, the monitor also accounts and
    records a batch with a few numpy calls instead of decoding every frame in Python. A batch goes out
    when full, when a put finds the oldest held frame ``max_age_s`` old, and on :meth:`flush_stale` /
    :meth:`flush` (a node calls the first every ``max_age_s`` from a thread of its own, so the end of a
    stream that paused or stopped reaches the recording within about twice that).

    What is held per sample is the frame itself (immutable), appended to a list; the columns are built
    once per batch (:func:`~protocols.frames.record_payloads`). :meth:`put_frame` holds the frame it
    encoded; :meth:`put` and :meth:`put_batch`, for callers that have only bytes, decode each payload
    once (msgspec, in C) to hold its frame, and hold a payload that is not a frame of a columnar type as
    it is: it goes to the record in a :class:`~protocols.frames.FrameBatch`, in its place in the stream,
    so the monitor refuses it on the control key as the control key's reader did.

    Parameters
    ----------
    control
        The publisher on the control key (the loop's path; put first, never delayed by the record).
    record
        The publisher on ``RigKeys.record(control.key)``.
    frames_per_batch
        Frames per batch (1..256).
    max_age_s
        Longest a frame waits for its batch while the stream flows (> 0).
    """

    def __init__(
        self,
        control: Publisher,
        record: Publisher,
        frames_per_batch: int = 20,
        max_age_s: float = 0.02,
        phase: int = 0,
    ) -> None:
        if isinstance(frames_per_batch, bool) or not 1 <= frames_per_batch <= MAX_BATCH_FRAMES:
            raise ValueError(f"frames_per_batch must be in 1..{MAX_BATCH_FRAMES}, got {frames_per_batch!r}")
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0, got {max_age_s!r}")
        self._control = control
        self._record = record
        self._frames_per_batch = frames_per_batch
        self._max_age_s = max_age_s
        self._pending: list[Frame | bytes] = []
        self._oldest_s = 0.0
        # The first batch is `phase` rows short, so that a process's record streams reach their batch
        # boundaries in different cycles instead of all in one (each boundary costs a build and a put).
        self._limit = frames_per_batch - (phase % frames_per_batch)
        # Every held item came through put_frame (checked by its encode): the fast column build applies.
        self._checked = True
        # put (loop thread) and flush_stale (the node's flush thread) both take the pending list.
        self._lock = threading.Lock()
        self.batches = 0

    @property
    def key(self) -> str:
        return self._control.key

    @property
    def record_key(self) -> str:
        return self._record.key

    def put_frame(self, frame: Frame) -> None:
        """Encode ``frame`` (:class:`~protocols.frames.ProtocolError` names a bad field), publish it on
        the control key, then hold it for the record batch."""
        self._control.put(frame.encode())
        self._hold((frame,), checked=True)

    def put_control(self, frame: Frame, checked: bool = False) -> None:
        """:meth:`put_frame` without the hold: encode and publish on the control key only. The caller
        holds it afterwards (``hold(frame, checked=True)``), so that several control frames of one sample
        all leave before any record batch is built (the emulator: feedback A and B, then their records).

        ``checked``: built within its fields' rules (:meth:`~protocols.frames.Frame.encode_checked`).
        """
        self._control.put(frame.encode_checked() if checked else frame.encode())

    def hold(self, frame: Frame, checked: bool = False) -> None:
        """Hold ``frame`` for the record batch only (a stream nobody reads in the loop: a drive's timing).

        ``checked``: the caller built it within its fields' rules (as a put_frame's encode would have
        checked); its batch then takes the fast column build. Otherwise the batch is checked as a whole.
        """
        self._hold((frame,), checked=checked)

    def put(self, payload: bytes) -> None:
        """Publish ``payload`` on the control key, then hold it (decoded once) for the record batch."""
        self._control.put(payload)
        self._hold((_recordable(payload),))

    def put_batch(self, payloads: Sequence[bytes]) -> None:
        """Publish several frames on the control key as one :class:`~protocols.frames.FrameBatch` (a
        single frame as itself), and hold each for the record like :meth:`put` (the record carries the
        frames, never nested batches)."""
        if not payloads:
            return
        if len(payloads) == 1:
            self.put(payloads[0])
            return
        frames = [bytes(p) for p in payloads]
        self._put_control_batches(frames)
        self._hold([_recordable(p) for p in frames])

    def put_frames(self, frames: Sequence[Frame]) -> None:
        """:meth:`put_batch` for frames the caller built: each is encoded once for the control key's
        FrameBatch and held as it is for the record (no decoding)."""
        if not frames:
            return
        if len(frames) == 1:
            self.put_frame(frames[0])
            return
        self._put_control_batches(encode_all(frames))
        self._hold(frames, checked=True)

    def _put_control_batches(self, encoded: Sequence[bytes]) -> None:
        """``encoded`` frames on the control key as FrameBatch frames of at most ``MAX_BATCH_FRAMES``."""
        for start in range(0, len(encoded), MAX_BATCH_FRAMES):
            self._control.put(FrameBatch(tuple(encoded[start : start + MAX_BATCH_FRAMES])).encode())

    def _hold(self, items: Sequence[Frame | bytes], checked: bool = False) -> None:
        now_s = time.monotonic()
        with self._lock:
            pending = self._pending
            if not pending:
                self._oldest_s = now_s
            pending.extend(items)
            if not checked:
                self._checked = False
            if len(pending) >= self._limit or now_s - self._oldest_s >= self._max_age_s:
                self._send_locked()

    def flush(self) -> None:
        """Send the held frames now (no-op when none are held)."""
        with self._lock:
            if self._pending:
                self._send_locked()

    def flush_stale(self) -> None:
        """Send the held frames if the oldest is ``max_age_s`` old (a stream that paused or ended)."""
        with self._lock:
            if self._pending and time.monotonic() - self._oldest_s >= self._max_age_s:
                self._send_locked()

    def _send_locked(self) -> None:
        items, self._pending = self._pending, []
        checked, self._checked = self._checked, True
        self._limit = self._frames_per_batch
        payload = checked_record_payload(items) if checked else None  # type: ignore[arg-type]
        for batch in [payload] if payload is not None else record_payloads(items):
            self._record.put(batch)
            self.batches += 1

    def wait_matched(self, timeout_s: float) -> bool:
        return self._control.wait_matched(timeout_s)


class Inbox(Protocol):
    """One FIFO of messages from one or more key-expressions."""

    def recv(self, timeout_s: float | None) -> Message | None: ...

    def drain(self) -> list[Message]:
        """Every message already received, in order, without waiting (a drive latching its inputs)."""
        ...

    def close(self) -> None: ...


class Query(Protocol):
    """A received query: its payload, and one reply that finishes it."""

    @property
    def payload(self) -> bytes: ...

    def reply(self, payload: bytes) -> None: ...


class QueryInbox(Protocol):
    """The queries sent to one queryable key, in arrival order."""

    def recv(self, timeout_s: float | None) -> Query | None: ...

    def close(self) -> None: ...


class Token(Protocol):
    """A liveliness token; alive until undeclared or its bus closes."""

    def undeclare(self) -> None: ...


class Bus(Protocol):
    """What a node needs from the middleware; see the module docstring for the shared semantics."""

    @property
    def keys(self) -> RigKeys: ...

    def publisher(self, key: str, stream: StreamClass) -> Publisher: ...

    def inbox(self, keys: Sequence[str]) -> Inbox: ...

    def declare_alive(self, service: str) -> Token: ...

    def alive_services(self) -> set[str]: ...

    def queryable(self, key: str) -> QueryInbox: ...

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]: ...

    def close(self) -> None: ...


def _check_key_expr(expr: str, parameter: str) -> list[str]:
    """Split a key-expression into chunks, accepting only ``*`` and ``**`` as wildcards."""
    if not isinstance(expr, str) or not expr:
        raise ValueError(f"{parameter} must be a non-empty key-expression string, got {expr!r}")
    chunks = expr.split("/")
    for chunk in chunks:
        if not chunk:
            raise ValueError(f"{parameter} {expr!r} has an empty chunk")
        if chunk not in ("*", "**") and set(chunk) & set("*$#?"):
            raise ValueError(f"{parameter} {expr!r}: chunk {chunk!r} has a wildcard or reserved character")
    return chunks


def key_expr_matches(expr: str, key: str) -> bool:
    """Whether concrete ``key`` matches key-expression ``expr`` (``*`` = one chunk, ``**`` = zero or more).

    This is the subset of Zenoh key-expression matching that rc-hil uses (no ``$*`` sub-chunk wildcards).
    """
    return _match(_check_key_expr(expr, "expr"), key.split("/"))


def _match(pattern: Sequence[str], chunks: Sequence[str]) -> bool:
    # Position sets of a tiny NFA: robust for any number of '**' without backtracking blow-up.
    states = {0}
    for chunk in chunks:
        expanded = _close(pattern, states)
        states = set()
        for i in expanded:
            if i < len(pattern):
                if pattern[i] == "**":
                    states.add(i)
                elif pattern[i] == "*" or pattern[i] == chunk:
                    states.add(i + 1)
        if not states:
            return False
    return len(pattern) in _close(pattern, states)


def _close(pattern: Sequence[str], states: set[int]) -> set[int]:
    """Add the positions reachable by letting each ``**`` match zero chunks."""
    out = set(states)
    stack = list(states)
    while stack:
        i = stack.pop()
        if i < len(pattern) and pattern[i] == "**" and i + 1 not in out:
            out.add(i + 1)
            stack.append(i + 1)
    return out


class _Fifo:
    """Unbounded thread-safe FIFO with a timed ``get`` that a close wakes up."""

    def __init__(self) -> None:
        self._items: collections.deque[Message] = collections.deque()
        self._cond = threading.Condition()
        self.closed = False

    def push(self, message: Message) -> None:
        with self._cond:
            if not self.closed:
                self._items.append(message)
                self._cond.notify()

    def get(self, timeout_s: float | None) -> Message | None:
        with self._cond:
            if timeout_s is None:
                while not self._items and not self.closed:
                    self._cond.wait()
            elif not self._items and timeout_s > 0:
                deadline = time.monotonic() + timeout_s
                while not self._items and not self.closed:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
            return self._items.popleft() if self._items else None

    def drain(self) -> list[Message]:
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class InprocNetwork:
    """Shared medium of several :class:`InprocBus` instances (one per node) in one process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscriptions: list[tuple[list[str], _InprocInbox]] = []
        self._tokens: collections.Counter[str] = collections.Counter()
        self._queryables: list[tuple[str, _InprocQueryInbox]] = []

    def _deliver(self, key: str, payload: bytes) -> None:
        chunks = key.split("/")
        with self._lock:
            targets = [inbox for pattern, inbox in self._subscriptions if _match(pattern, chunks)]
        message = Message(key, payload)
        for inbox in targets:
            inbox._fifo.push(message)


class BusBase:
    """What the in-memory and the Zenoh bus share: the rig's keys, open or closed, and what ``close`` ends.

    A subclass registers its inboxes, tokens and queryables in the three lists; :meth:`close` ends them,
    then what the bus runs on (:meth:`_release`: the Zenoh bus's session).
    """

    def __init__(self, rig: str) -> None:
        self._keys = RigKeys(rig)
        self.closed = False
        self._lock = threading.Lock()
        self._inboxes: list[Inbox] = []
        self._tokens: list[Token] = []
        self._queryables: list[QueryInbox] = []

    @property
    def keys(self) -> RigKeys:
        """Key builder of this bus's rig."""
        return self._keys

    def _check_open(self, what: str) -> None:
        if self.closed:
            raise BusClosedError(f"{what} on a closed bus")

    @staticmethod
    def _check_stream(stream: StreamClass) -> None:
        if not isinstance(stream, StreamClass):
            raise ValueError(f"stream must be a StreamClass, got {stream!r}")

    def close(self) -> None:
        """Close every queryable, token and inbox of this bus, then what it runs on; idempotent."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            inboxes, self._inboxes = self._inboxes, []
            tokens, self._tokens = self._tokens, []
            queryables, self._queryables = self._queryables, []
        try:
            for queryable in queryables:
                queryable.close()
            for token in tokens:
                token.undeclare()
            for inbox in inboxes:
                inbox.close()
        finally:
            self._release()

    def _release(self) -> None:
        """Close what the bus runs on, after its inboxes (the in-memory bus runs on nothing to close)."""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class PublisherBase:
    """A bus's publisher on one concrete key: the key and its stream class (``put`` is each bus's own)."""

    __slots__ = ("_bus", "_key", "stream")

    def __init__(self, bus: BusBase, key: str, stream: StreamClass) -> None:
        self._bus = bus
        self._key = key
        self.stream = stream

    @property
    def key(self) -> str:
        return self._key


class _InprocPublisher(PublisherBase):
    __slots__ = ()

    def put(self, payload: bytes) -> None:
        if self._bus.closed:
            raise BusClosedError(f"put on {self._key!r} after the bus was closed")
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
        self._bus.network._deliver(self._key, bytes(payload))

    def wait_matched(self, timeout_s: float) -> bool:
        """Whether an inbox matches this key (in memory there is nothing to wait for)."""
        chunks = self._key.split("/")
        with self._bus.network._lock:
            return any(_match(pattern, chunks) for pattern, _ in self._bus.network._subscriptions)


class _InprocInbox:
    def __init__(self, network: InprocNetwork, patterns: list[list[str]]) -> None:
        self._network = network
        self._fifo = _Fifo()
        self._entries = [(pattern, self) for pattern in patterns]
        with network._lock:
            network._subscriptions.extend(self._entries)

    def recv(self, timeout_s: float | None) -> Message | None:
        return self._fifo.get(timeout_s)

    def drain(self) -> list[Message]:
        return self._fifo.drain()

    def close(self) -> None:
        with self._network._lock:
            self._network._subscriptions = [
                entry for entry in self._network._subscriptions if entry[1] is not self
            ]
        self._fifo.close()


class _InprocQuery:
    """One query as a queryable sees it; the querier waits on ``answered``."""

    __slots__ = ("_answer", "_replies", "payload")

    def __init__(self, payload: bytes, replies: list[bytes], answer: threading.Semaphore) -> None:
        self.payload = payload
        self._replies = replies
        self._answer = answer

    def reply(self, payload: bytes) -> None:
        self._replies.append(bytes(payload))
        self._answer.release()


class _InprocQueryInbox:
    def __init__(self, network: InprocNetwork, key: str) -> None:
        self._network = network
        self._key = key
        self._queue: collections.deque[_InprocQuery] = collections.deque()
        self._cond = threading.Condition()
        self._closed = False
        with network._lock:
            network._queryables.append((key, self))

    def _push(self, query: _InprocQuery) -> None:
        with self._cond:
            self._queue.append(query)
            self._cond.notify()

    def recv(self, timeout_s: float | None) -> _InprocQuery | None:
        with self._cond:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while not self._queue and not self._closed:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._queue.popleft() if self._queue else None

    def close(self) -> None:
        with self._network._lock:
            self._network._queryables = [q for q in self._network._queryables if q[1] is not self]
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class _InprocToken:
    def __init__(self, network: InprocNetwork, key: str) -> None:
        self._network = network
        self._key = key
        self._alive = True
        with network._lock:
            network._tokens[key] += 1

    def undeclare(self) -> None:
        with self._network._lock:
            if self._alive:
                self._alive = False
                self._network._tokens[self._key] -= 1
                if self._network._tokens[self._key] <= 0:
                    del self._network._tokens[self._key]


class InprocBus(BusBase):
    """In-memory :class:`Bus`: same semantics as the Zenoh bus, no sockets, no threads of its own.

    Parameters
    ----------
    rig
        Rig name used for health / liveliness keys.
    network
        Shared medium; pass the same :class:`InprocNetwork` to the buses of several nodes so they hear
        each other. ``None`` creates a private one (available as :attr:`network`).
    """

    def __init__(self, rig: str = DEFAULT_RIG, network: InprocNetwork | None = None) -> None:
        super().__init__(rig)
        self.network = InprocNetwork() if network is None else network

    def publisher(self, key: str, stream: StreamClass) -> _InprocPublisher:
        """Declare a publisher on concrete ``key`` with QoS class ``stream``."""
        self._check_open("publisher")
        chunks = _check_key_expr(key, "key")
        if "*" in chunks or "**" in chunks:
            raise ValueError(f"key {key!r} must be concrete (no wildcards) to publish on")
        self._check_stream(stream)
        return _InprocPublisher(self, key, stream)

    def inbox(self, keys: Sequence[str]) -> _InprocInbox:
        """One FIFO over the key-expressions ``keys``."""
        self._check_open("inbox")
        if isinstance(keys, str) or not keys:
            raise ValueError(f"keys must be a non-empty sequence of key-expressions, got {keys!r}")
        inbox = _InprocInbox(self.network, [_check_key_expr(k, "keys") for k in keys])
        with self._lock:
            self._inboxes.append(inbox)
        return inbox

    def declare_alive(self, service: str) -> _InprocToken:
        """Hold a liveliness token on ``hil/{rig}/service/{service}/health``."""
        self._check_open("declare_alive")
        token = _InprocToken(self.network, self._keys.health(service))
        with self._lock:
            self._tokens.append(token)
        return token

    def alive_services(self) -> set[str]:
        """Names of the services of this rig holding a liveliness token."""
        self._check_open("alive_services")
        with self.network._lock:
            keys = list(self.network._tokens)
        pattern = _check_key_expr(self._keys.all_health(), "key")
        return {parse_key(k).service or "" for k in keys if _match(pattern, k.split("/"))}

    def queryable(self, key: str) -> _InprocQueryInbox:
        """Serve queries on concrete ``key``."""
        self._check_open("queryable")
        chunks = _check_key_expr(key, "key")
        if "*" in chunks or "**" in chunks:
            raise ValueError(f"key {key!r} must be concrete (no wildcards) to serve queries on")
        inbox = _InprocQueryInbox(self.network, key)
        with self._lock:
            self._queryables.append(inbox)
        return inbox

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """Send ``payload`` to every queryable matching ``key``; their replies within ``timeout_s``."""
        self._check_open("query")
        pattern = _check_key_expr(key, "key")
        with self.network._lock:
            targets = [
                inbox for served, inbox in self.network._queryables if _match(pattern, served.split("/"))
            ]
        replies: list[bytes] = []
        answered = threading.Semaphore(0)
        for inbox in targets:
            inbox._push(_InprocQuery(bytes(payload), replies, answered))
        deadline = time.monotonic() + timeout_s
        for _ in targets:
            if not answered.acquire(timeout=max(0.0, deadline - time.monotonic())):
                break
        return list(replies)
