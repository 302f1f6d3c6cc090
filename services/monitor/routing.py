"""Routing of the monitor: one :class:`Route` per valid key (its handler, series groups and per-key state),
the series each key kind writes, and the join of a sample's set-point with its measured position."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from protocols import Frame, KeyKind, ParsedKey
from protocols.frames import RecordTable
from services.monitor.accounting import StreamStats
from services.monitor.columns import ColumnBatcher, SeriesGroup
from services.monitor.layout import (
    CYCLE_SERIES,
    DRIVE_WORDS,
    FEEDBACK_SERIES,
    KNOT_SERIES,
    SETPOINT_SERIES,
    TRACKING_ERROR,
    axis_prefix,
)

__all__ = [
    "JOIN_WINDOW",
    "RECENT_FRAMES",
    "SETPOINT_RECENT_FRAMES",
    "Join",
    "RecentFrames",
    "Route",
    "declare_groups",
]

# Ring slots (samples) of the tracking-error join: a sample's set-point and feedback come in record batches
# of different publishers, the set-point up to the trajectory's lookahead (0.15 s: 300 samples at 2 kHz)
# plus a batch age earlier; either half waits until the sample this many later takes its slot.
JOIN_WINDOW = 1024
# Accepted frames per key remembered for recognising retransmissions.
RECENT_FRAMES = 4
# ... and of the set-point key: on a repeat of the feedback it answered last (lockstep re-publishes sample
# 0 until both drives answer), the trajectory sends that answer again, its whole look-ahead (0.1 s: 200
# set-points at 2 kHz). Remembered, those are duplicates; with the last 4 only, 196 of them were
# refused as stale.
SETPOINT_RECENT_FRAMES = JOIN_WINDOW


class RecentFrames:
    """The last ``maxlen`` accepted frames of a key (bytes, or frames in process), in order, with an O(1)
    membership test (a deque's ``in`` scans it, once per frame on the row-by-row path)."""

    __slots__ = ("_count", "_order", "maxlen")

    def __init__(self, maxlen: int) -> None:
        self.maxlen = maxlen
        self._order: deque[object] = deque()
        self._count: dict[object, int] = {}

    def append(self, item: object) -> None:
        """Remember ``item`` as the newest; the oldest goes once ``maxlen`` are held."""
        self._order.append(item)
        self._count[item] = self._count.get(item, 0) + 1
        if len(self._order) > self.maxlen:
            oldest = self._order.popleft()
            left = self._count[oldest] - 1
            if left:
                self._count[oldest] = left
            else:
                del self._count[oldest]

    def extend(self, items: Iterable[object]) -> None:
        for item in items:
            self.append(item)

    def __contains__(self, item: object) -> bool:
        return item in self._count


class Route:
    """One valid key: its handler, its series groups and the per-key state, set up on its first frame."""

    __slots__ = (
        "axis",
        "columns",
        "frame_type",
        "groups",
        "handler",
        "kind",
        "last",
        "p_star",
        "parsed",
        "point_change",
        "prefix",
        "recent",
        "recent_rows",
        "recent_tables",
        "rows_handler",
        "source",
        "stats",
    )

    def __init__(
        self, parsed: ParsedKey, frame_type: type[Frame], handler: Callable[..., None], stats: StreamStats
    ) -> None:
        self.parsed = parsed
        self.stats = stats
        self.columns: dict[str, list[str]] = {}  # health: the column names of each vector entity
        # The last few accepted frames (bytes, or the frames themselves in process): an identical repeat
        # is a retransmission, not a bad frame. Lockstep re-publishes feedback k until it is answered and
        # the trajectory then answers with set-points k and k+1 again, so "the last one" is not enough.
        depth = SETPOINT_RECENT_FRAMES if parsed.kind is KeyKind.SETPOINT else RECENT_FRAMES
        self.recent = RecentFrames(depth)
        # Record batches taken at once, newest last, enough of them to hold ``recent.maxlen`` rows: their
        # rows become bytes in ``recent`` only when a frame has to be checked against them
        # (:meth:`settle_recent`), which is rare; encoding every batch's rows cost the monitor ~5 % of a core.
        self.recent_tables: deque[RecordTable] = deque()
        self.recent_rows = 0
        self.rows_handler: Callable[..., bool] | None = None  # a record batch's rows at once
        self.kind = parsed.kind
        self.axis = parsed.axis
        self.frame_type = frame_type
        self.handler = handler
        self.prefix = (
            axis_prefix(parsed.axis.value) if parsed.axis is not None else f"timing/{parsed.service}"
        )
        self.groups: dict[str, SeriesGroup] = {}
        self.last: Any = None  # last change-only value (drive words, control word, rc_active)
        self.p_star: dict[int, float] = {}  # knots: each control point before its first update seen
        self.point_change: list[float] = []  # knots: p^r_j - p*_j of every control point j so far
        self.source: str | None = None  # a record key's control key

    def hold_recent(self, table: RecordTable) -> None:
        """Hold a batch taken at once as the newest accepted frames (encoded by :meth:`settle_recent`)."""
        tables = self.recent_tables
        tables.append(table)
        self.recent_rows += table.rows
        depth = self.recent.maxlen
        while self.recent_rows - tables[0].rows >= depth:  # the newer ones alone cover the depth
            self.recent_rows -= tables.popleft().rows

    def settle_recent(self) -> None:
        """The held batches' last ``recent.maxlen`` rows, as bytes in ``recent`` (before a check)."""
        tables = self.recent_tables
        if not tables:
            return
        skip = max(0, self.recent_rows - self.recent.maxlen)
        for table in tables:
            if skip >= table.rows:
                skip -= table.rows
                continue
            self.recent.extend(frame.encode() for frame in table.frames(skip))
            skip = 0
        tables.clear()
        self.recent_rows = 0


class Join:
    """Set-point and measured position of each sample of one axis, held until both arrived.

    One ring of ``JOIN_WINDOW`` slots per side, by sample index: a sample waits for its other half
    until a sample ``JOIN_WINDOW`` later takes its slot. A sample is joined (and its slots freed) when
    the second half arrives; the tracking error is set-point minus position.
    """

    __slots__ = ("samples", "values")

    SETPOINT = 0
    POSITION = 1

    def __init__(self) -> None:
        self.samples = np.full((2, JOIN_WINDOW), -1, dtype=np.int64)
        self.values = np.zeros((2, JOIN_WINDOW))

    def one(self, side: int, sample: int, value: float) -> tuple[float, float] | None:
        """Hold ``value`` of ``sample``; ``(set-point, position)`` if the other half was already held."""
        slot = sample % JOIN_WINDOW
        other = 1 - side
        if self.samples[other, slot] == sample:
            self.samples[other, slot] = -1
            held = float(self.values[other, slot])
            return (value, held) if side == self.SETPOINT else (held, value)
        self.samples[side, slot] = sample
        self.values[side, slot] = value
        return None

    def many(
        self, side: int, samples: np.ndarray, values: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`one` for ``(n,)`` increasing samples spanning less than the window: the joined
        ``(samples, set-points, positions)``, in arrival order."""
        slots = samples % JOIN_WINDOW
        other = 1 - side
        hit = self.samples[other, slots] == samples
        joined, joined_slots = samples[hit], slots[hit]
        held = self.values[other, joined_slots]
        self.samples[other, joined_slots] = -1
        waiting = ~hit
        self.samples[side, slots[waiting]] = samples[waiting]
        self.values[side, slots[waiting]] = values[waiting]
        if side == self.SETPOINT:
            return joined, values[hit], held
        return joined, held, values[hit]


def declare_groups(route: Route, batcher: ColumnBatcher) -> SeriesGroup | None:
    """Declare the series groups of ``route``'s key kind in ``batcher`` (into ``route.groups``).

    Returns the axis's tracking-error group for a set-point key (set-point minus measured position), else
    ``None``. Health, marker and control-point groups are declared later, on first sight.
    """
    p = route.prefix
    group = batcher.group
    tracking = None
    if route.kind is KeyKind.FEEDBACK:
        route.groups["main"] = group(f"{p}/feedback", tuple(f"{p}/feedback/{f}" for f in FEEDBACK_SERIES))
        route.groups["drive"] = group(f"{p}/drive", tuple(f"{p}/drive/{f}" for f in DRIVE_WORDS))
    elif route.kind is KeyKind.COMMAND:
        route.groups["main"] = group(f"{p}/command", (f"{p}/command/demand_current_ma",))
        route.groups["control_word"] = group(f"{p}/control_word", (f"{p}/command/control_word",))
        route.groups["position"] = group(f"{p}/demand_position", (f"{p}/command/demand_position_m",))
    elif route.kind is KeyKind.SETPOINT:
        route.groups["main"] = group(f"{p}/setpoint", tuple(f"{p}/setpoint/{f}" for f in SETPOINT_SERIES))
        route.groups["rc_active"] = group(f"{p}/rc_active", (f"{p}/setpoint/rc_active",), cycle=True)
        tracking = group(f"{p}/tracking", (f"{p}/{TRACKING_ERROR}",))
    elif route.kind is KeyKind.TIMING:
        route.groups["main"] = group(f"{p}/timing", (f"{p}/timing/lateness_us",))
        # Only the samples whose slot was missed or that brought late commands: the events.
        route.groups["slots"] = group(f"{p}/timing_slots", (f"{p}/timing/missed", f"{p}/timing/late"))
    elif route.kind is KeyKind.KNOT:
        route.groups["main"] = group(f"{p}/knot", tuple(f"{p}/knot/{f}" for f in KNOT_SERIES), cycle=True)
    elif route.kind is KeyKind.CYCLE:
        route.groups["main"] = group(f"{p}/cycle", tuple(f"{p}/cycle/{f}" for f in CYCLE_SERIES), cycle=True)
    return tracking
